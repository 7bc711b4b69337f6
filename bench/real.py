"""Real packs on real people: the Kiel recordings of ../shared/data/real-imu/ (16 Noraxon packs, Qualisys
markers), read, turned into the tracker's sample rows, and scored against the optical truth.

- :func:`load_trial` reads one trial's ``imu_<trial>.mat`` and ``omc_<trial>.mat`` (scipy).
- :func:`rows_with_hold` makes each used pack's sample rows ([t_ns, gyr, acc, mag], isptrack.rows) at the
  recording's 200 Hz, the acceleration in m/s^2, the normalised magnetometer scaled to a 50 uT field, every
  value quantised to PROTOCOL.md's counts (what the ISP wire would carry), with a standing hold of
  ``hold_s`` before the recording's first still moment: the mean of each pack's samples over that moment,
  plus noise of its sample-to-sample spread (most trials start moving; the hold is what a subject's
  N-pose would give, taken from the standing posture the recording has), and the recording from there.
- :func:`optical_frames` fits each segment's marker cluster to its shape at a reference frame (Kabsch);
  the frame is the cluster's, not anatomical. :func:`joint_angles_from_reference` turns any segment
  orientations into each joint's angle from its reference instant, angle(R_rel(t0)^T R_rel(t)), which a
  constant mounting or cluster frame does not change: the score compares those angles.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from isptrack import rotations as rot
from isptrack.protocol import REFERENCE_LSB

HERE = Path(__file__).resolve().parent
DEFAULT_DATA = HERE.parent.parent / "shared" / "data" / "real-imu" / "kiel_pp002"
G = 9.80665
FIELD_UT = 50.0
RATE = 200.0
TRIALS = ("backwards", "obstacle_high", "obstacle_low", "sideways", "slalom", "walk_fast", "walk_preferred",
          "walk_slow")
# the body model's segments <- the Kiel packs (the ankle and pocket packs unused; no hands)
PACKS = {"head": "head", "upper_trunk": "sternum", "lower_trunk": "pelvis",
         "upper_arm_l": "left_upper_arm", "lower_arm_l": "left_fore_arm",
         "upper_arm_r": "right_upper_arm", "lower_arm_r": "right_fore_arm",
         "thigh_l": "left_thigh", "shank_l": "left_shank", "foot_l": "left_foot",
         "thigh_r": "right_thigh", "shank_r": "right_shank", "foot_r": "right_foot"}
# each segment's marker cluster
CLUSTERS = {"head": ("lf_hd", "rf_hd", "lb_hd", "rb_hd"), "upper_trunk": ("m_ster1", "m_ster2", "m_ster3"),
            "lower_trunk": ("l_asis", "r_asis", "l_psis", "r_psis"),
            **{f"thigh_{s}": tuple(f"{s}_th{k}" for k in range(1, 5)) for s in "lr"},
            **{f"shank_{s}": tuple(f"{s}_sk{k}" for k in range(1, 5)) for s in "lr"},
            **{f"foot_{s}": (f"{s}_toe", f"{s}_heel", f"{s}_ank") for s in "lr"},
            **{f"upper_arm_{s}": (f"{s}_sho", f"{s}_ua", f"{s}_elbl") for s in "lr"},
            **{f"lower_arm_{s}": (f"{s}_elbl", f"{s}_frm", f"{s}_wrr", f"{s}_wru") for s in "lr"}}
# the scored joints: name -> (parent, child); grouped by kind for the pooled figures
JOINTS = {f"{k}_{s}": pc for s in "rl" for k, pc in (
    ("knee", (f"thigh_{s}", f"shank_{s}")), ("hip", ("lower_trunk", f"thigh_{s}")),
    ("ankle", (f"shank_{s}", f"foot_{s}")), ("elbow", (f"upper_arm_{s}", f"lower_arm_{s}")),
    ("shoulder", ("upper_trunk", f"upper_arm_{s}")))}
JOINTS.update({"lumbar": ("lower_trunk", "upper_trunk"), "neck": ("upper_trunk", "head")})
KINDS = ("knee", "hip", "ankle", "elbow", "shoulder", "lumbar", "neck")


@dataclass
class Trial:
    name: str
    acc: np.ndarray      # (N, 3, 16) m/s^2
    gyr: np.ndarray      # (N, 3, 16) rad/s
    mag: np.ndarray      # (N, 3, 16) uT (scaled)
    packs: list[str]
    markers: dict[str, np.ndarray]   # name -> (M, 3) m, NaN where unseen


def load_trial(name: str, data: Path = DEFAULT_DATA) -> Trial:
    import scipy.io as sio
    d = sio.loadmat(data / f"imu_{name}.mat", squeeze_me=True, struct_as_record=False)["data"]
    o = sio.loadmat(data / f"omc_{name}.mat", squeeze_me=True, struct_as_record=False)["data"]
    pos = np.asarray(o.pos, dtype=float)                          # (M, 4, K) mm + residual
    xyz = pos[:, :3] * 1e-3
    xyz[~np.isfinite(xyz).all(1)[:, None, :].repeat(3, 1)] = np.nan
    markers = {str(n): xyz[:, :, k] for k, n in enumerate(o.marker_location)}
    return Trial(name, np.asarray(d.acc, float) * G, np.asarray(d.gyro, float),
                 np.asarray(d.magn, float) * FIELD_UT, [str(x) for x in d.imu_location], markers)


def _counts(x: np.ndarray, lsb: float) -> np.ndarray:
    """Values in SI units as PROTOCOL.md's 16-bit counts of ``lsb`` each (rounded, saturated)."""
    return np.clip(np.round(x / lsb), -32768, 32767)


def _quantise(x: np.ndarray, lsb: float) -> np.ndarray:
    return _counts(x, lsb) * lsb


def wire_counts(rows: np.ndarray) -> np.ndarray:
    """Sample rows (n, 10) as a SAMPLE frame's counts (n, 9): acc, gyr, mag at the reference sensitivities."""
    from isptrack.rows import ACC, GYR, MAG
    return np.concatenate([_counts(rows[:, ACC], REFERENCE_LSB[0]), _counts(rows[:, GYR], REFERENCE_LSB[1]),
                           _counts(rows[:, MAG], REFERENCE_LSB[2])], axis=1).astype(np.int64)


def still_window(trial: Trial, segments: list[str], win_s: float = 0.5) -> tuple[int, int]:
    """The recording's first still moment: the first ``win_s`` window in which every used pack turns
    slower than 0.3 rad/s (else the stillest window), as sample indices [a, b)."""
    cols = [trial.packs.index(PACKS[s]) for s in segments]
    w = np.linalg.norm(trial.gyr[:, :, cols], axis=1).max(1)         # (N,) the fastest pack
    n = int(win_s * RATE)
    m = np.lib.stride_tricks.sliding_window_view(w, n).max(1)
    ok = np.nonzero(m < 0.3)[0]
    a = int(ok[0]) if len(ok) else int(np.argmin(m))
    return a, a + n


def rows_with_hold(trial: Trial, segments: list[str], hold_s: float = 3.0, seed: int = 0):
    """Per segment the sample rows (n, 10): the hold, then the recording from its first still moment on
    (what comes before it, a subject already moving, is left out: a hold put before the recording's first
    sample would jump to another posture where the recording starts, a jump no gyro saw); times from 0 ns.
    Returns the rows, the time (ns) the recording's part starts at, and the sample it starts from."""
    from isptrack.rows import make
    a, b = still_window(trial, segments)
    cols = [trial.packs.index(PACKS[s]) for s in segments]
    still = np.linalg.norm(trial.gyr[a:b][:, :, cols], axis=1).max() < 0.3
    rng = np.random.default_rng(seed)
    nh = int(hold_s * RATE)
    n = len(trial.acc) - a
    t = np.arange(nh + n) / RATE * 1e9
    out = []
    for s in segments:
        c = trial.packs.index(PACKS[s])
        parts = []
        for x, lsb, gyro in ((trial.gyr, REFERENCE_LSB[1], True), (trial.acc, REFERENCE_LSB[0], False),
                             (trial.mag, REFERENCE_LSB[2], False)):
            x = x[:, :, c]
            w = x[a:b]
            sd = np.maximum(np.diff(w, axis=0).std(0) / np.sqrt(2.0), lsb)     # the noise, not the motion
            # the posture's mean; the gyro's (its bias) only where the moment was still and it is a bias's
            # size (under 0.1 rad/s), else none
            mean = w.mean(0)
            if gyro and not (still and np.linalg.norm(mean) < 0.1):
                mean = np.zeros(3)
            hold = mean + rng.normal(0, 1, (nh, 3)) * sd
            parts.append(_quantise(np.concatenate([hold, x[a:]]), lsb))
        out.append(make(t, *parts))
    return out, int(round(nh / RATE * 1e9)), a


def kabsch(ref: np.ndarray, cur: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotation R (3, 3) with cur - mean ~ R (ref - mean) over the markers seen in both, and the fit's RMS
    residual, m."""
    rc, cc = ref - ref.mean(0), cur - cur.mean(0)
    U, _, Vt = np.linalg.svd(cc.T @ rc)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return R, float(np.sqrt(((cc - rc @ R.T) ** 2).sum(1).mean()))


def optical_frames(trial: Trial, segment: str, max_residual_m: float = 0.01) -> np.ndarray:
    """R_world_cluster (M, 3, 3) of one segment from its markers (NaN where fewer than three are seen or
    the fit's residual exceeds ``max_residual_m``: a marker swapped or lost)."""
    P = np.stack([trial.markers[m] for m in CLUSTERS[segment]], 1)    # (M, k, 3)
    seen = np.isfinite(P).all(-1)
    full = np.nonzero(seen.all(1))[0]
    out = np.full((len(P), 3, 3), np.nan)
    if not len(full):
        return out
    # the reference shape: the cluster as seen at its first complete frames, each in its own fit
    ref = P[full[0]]
    for k in np.nonzero(seen.sum(1) >= 3)[0]:
        m = seen[k]
        R, res = kabsch(ref[m], P[k, m])
        if res <= max_residual_m:
            out[k] = R
    return out


def relative(R: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Each joint's R_rel = R_parent^T R_child (N, 3, 3) from segment orientations (NaN where missing)."""
    return {j: np.swapaxes(R[p], -1, -2) @ R[c] for j, (p, c) in JOINTS.items() if p in R and c in R}


def reference_instants(rel: dict[str, np.ndarray]) -> dict[str, int]:
    """Each joint's reference instant t0: the first sample where its R_rel exists."""
    out = {}
    for j, r in rel.items():
        ok = np.isfinite(r).all((-1, -2))
        if ok.any():
            out[j] = int(np.argmax(ok))
    return out


def angles_from(rel: np.ndarray, k0: int) -> np.ndarray:
    """angle(R_rel(t0)^T R_rel(t)) (N,) rad, NaN where R_rel is missing."""
    ang = np.full(len(rel), np.nan)
    ok = np.isfinite(rel).all((-1, -2))
    if ok.any() and np.isfinite(rel[k0]).all():
        _, th = rot.axis_angle_from_matrix(np.swapaxes(rel[k0], -1, -2) @ rel[ok])
        ang[ok] = th
    return ang


def lag_ms(a: np.ndarray, b: np.ndarray, rate_hz: float, max_ms: float = 40.0) -> float:
    """How much later series ``a`` shows the motion than ``b`` (both (N,) on the same instants at
    ``rate_hz``, NaN where missing), ms: the peak of the cross-correlation of their rates of change over
    lags of +-max_ms in 0.25 ms steps (``b`` interpolated linearly between its samples), refined by a
    parabola through the peak."""
    t = np.arange(len(a)) / rate_hz
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 20:
        return float("nan")
    da = np.gradient(np.where(ok, a, 0.0))
    db = np.gradient(np.where(ok, b, 0.0))
    lags = np.arange(-max_ms, max_ms + 1e-9, 0.25) * 1e-3
    inner = ok & (t > max_ms * 1e-3) & (t < t[-1] - max_ms * 1e-3)
    c = np.array([np.dot(da[inner], np.interp(t[inner] - L, t, db)) for L in lags])
    k = int(np.argmax(c))
    if 0 < k < len(c) - 1:
        den = c[k - 1] - 2 * c[k] + c[k + 1]
        off = 0.5 * (c[k - 1] - c[k + 1]) / den if den != 0 else 0.0
    else:
        off = 0.0
    return float((lags[k] + off * 0.25e-3) * 1e3)


def write_recording(path: Path, rows: list[np.ndarray], segments: list[str], config: dict,
                    burst_ms: float = 2.0, latency_ms: float = 0.5, t0_ns: int = 10**12) -> int:
    """The rows as the raw recording ``isptrackd`` writes (isptrack.recording): each pack's samples in
    reads every ``burst_ms`` (what a USB adapter delivers), received ``latency_ms`` after the read's
    window closes, ideal device clocks (device time = the sample's instant, from an origin of its own per
    pack). Returns the host monotonic instant (ns) of the rows' t = 0."""
    import msgpack

    from isptrack import recording
    from isptrack.rows import ACC, GYR, MAG
    burst = int(burst_ms * 1e6)
    recs = []
    for i, (seg, r) in enumerate(zip(segments, rows)):
        t = r[:, 0].astype(np.int64)
        k = t // burst                                   # the read each sample goes out in
        for kk in np.unique(k):
            sel = k == kk
            t_us = (t[sel] // 1000 + 1_000_000 * (i + 1)) % 2**32
            rx = t0_ns + int((kk + 1) * burst + latency_ms * 1e6)
            recs.append((rx, i, recording.samples(seg, 0, rx, t_us, None, r[sel, GYR], r[sel, ACC], r[sel, MAG])))
    recs.sort(key=lambda x: (x[0], x[1]))
    with open(path, "wb") as fh:
        fh.write(msgpack.packb(recording.header(config, None, {}, 0, t0_ns), use_bin_type=True))
        for _, _, rec in recs:
            fh.write(msgpack.packb(rec, use_bin_type=True))
    return t0_ns


def vqf_orientations(rows: list[np.ndarray]) -> np.ndarray:
    """VQF (9D, default parameters, online) on each pack's rows: R_world_sensor (n, S, 3, 3)."""
    from vqf import VQF

    from isptrack.rows import ACC, GYR, MAG
    out = []
    for r in rows:
        v = VQF(1.0 / RATE)
        q = v.updateBatch(np.ascontiguousarray(r[:, GYR]), np.ascontiguousarray(r[:, ACC]),
                          np.ascontiguousarray(r[:, MAG]))["quat9D"]
        out.append(rot.matrix_from_quat(q))
    return np.stack(out, 1)
