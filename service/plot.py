"""``isptrack plot``: a frames file as a picture: joint angles over time, and the paths of chosen segment
ends seen from above and from the side. matplotlib is an optional extra (``pip install isptrack[plot]``).
"""

from __future__ import annotations

import numpy as np

DEFAULT_JOINTS = ("knee_r", "knee_l", "hip_r", "hip_l", "elbow_r", "elbow_l")
DEFAULT_ENDS = ("hand_r", "hand_l", "foot_r", "foot_l")


def series(frames: list[dict], joints=None, ends=None) -> dict:
    """What the picture shows, as arrays: ``t`` (N,) s from the first frame; ``angle_deg`` {joint: (N,)}
    (NaN where the joint was invalid); ``path`` {segment: (N, 3)} distal end positions, m (NaN where
    invalid). Unknown names raise ValueError."""
    f0 = frames[0]
    joints = [j for j in (joints or DEFAULT_JOINTS) if joints or j in f0["joints"]]
    ends = [e for e in (ends or DEFAULT_ENDS) if ends or e in f0["segments"]]
    bad = [j for j in joints if j not in f0["joints"]] + [e for e in ends if e not in f0["segments"]]
    if bad:
        raise ValueError(f"not in these frames: {bad}; joints are {f0['joints']}, segments {f0['segments']}")
    t = (np.array([f["t_ns"] for f in frames], dtype=np.int64) - f0["t_ns"]) * 1e-9
    ang = np.degrees(np.array([f["angle"] for f in frames], dtype=float))
    jv = np.array([f["joint_valid"] for f in frames], dtype=bool)
    ang[~jv] = np.nan
    dist = np.array([f["p_dist"] for f in frames], dtype=float)
    sv = np.array([f["valid"] for f in frames], dtype=bool)
    dist[~sv] = np.nan
    return {"t": t,
            "angle_deg": {j: ang[:, f0["joints"].index(j)] for j in joints},
            "path": {e: dist[:, f0["segments"].index(e)] for e in ends}}


def figure(frames: list[dict], joints=None, ends=None, title: str = ""):
    """The matplotlib figure (Agg backend: no screen needed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = series(frames, joints, ends)
    fig = plt.figure(figsize=(12, 7), dpi=100)
    gs = fig.add_gridspec(2, 2, height_ratios=(1.2, 1))
    ax = fig.add_subplot(gs[0, :])
    for j, a in d["angle_deg"].items():
        ax.plot(d["t"], a, label=j, lw=1.2)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("joint angle (deg)")
    ax.grid(alpha=0.3)
    if d["angle_deg"]:
        ax.legend(loc="upper right", ncol=min(6, len(d["angle_deg"])), fontsize=8)
    top, side = fig.add_subplot(gs[1, 0]), fig.add_subplot(gs[1, 1])
    for e, p in d["path"].items():
        top.plot(p[:, 0], p[:, 1], label=e, lw=1)
        side.plot(p[:, 0], p[:, 2], label=e, lw=1)
    for a, (xl, yl, name) in ((top, ("east (m)", "north (m)", "from above")),
                              (side, ("east (m)", "up (m)", "from the south"))):
        a.set_xlabel(xl)
        a.set_ylabel(yl)
        a.set_title(f"segment ends, {name}", fontsize=9)
        a.set_aspect("equal", adjustable="datalim")
        a.grid(alpha=0.3)
    if d["path"]:
        top.legend(fontsize=8)
    fig.suptitle(title or f"{frames[0].get('subject', '')}: {len(frames)} frames, {d['t'][-1]:.1f} s")
    fig.tight_layout()
    return fig


def plot(frames: list[dict], out: str, joints=None, ends=None, title: str = "") -> None:
    fig = figure(frames, joints, ends, title)
    fig.savefig(out)
    import matplotlib.pyplot as plt
    plt.close(fig)
