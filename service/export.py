"""``isptrack export``: frames (a frames file from ``isptrackd --frames-out`` or ``isptrack record``) to
the formats motion tools read: BVH (Blender, MotionBuilder), CSV (spreadsheets), OpenSim ``.sto``
orientations (OpenSense), C3D virtual markers (biomechanics labs, through ezc3d). See docs/recording.md."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from isptrack import recording
from isptrack import rotations as rot

# ours (x right, y forward, z up) -> BVH (X right, Y up, Z backward): v_bvh = C v
C = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
OPENSIM = {"lower_trunk": "pelvis", "upper_trunk": "torso", "head": "head", "upper_arm_r": "humerus_r",
           "lower_arm_r": "radius_r", "hand_r": "hand_r", "upper_arm_l": "humerus_l", "lower_arm_l": "radius_l",
           "hand_l": "hand_l", "thigh_r": "femur_r", "shank_r": "tibia_r", "foot_r": "calcn_r",
           "thigh_l": "femur_l", "shank_l": "tibia_l", "foot_l": "calcn_l"}


def read_frames(path: str) -> list[dict]:
    with open(path, "rb") as f:
        frames = [r for r in recording.read(f) if isinstance(r, dict) and "segments" in r and "q" in r]
    if not frames:
        raise ValueError(f"{path} holds no frames (a raw recording? replay it first: "
                         "isptrackd --replay FILE --fast --frames-out FRAMES)")
    return frames


def _arrays(frames):
    q = np.array([f["q"] for f in frames])                  # (N, S, 4)
    prox = np.array([f["p_prox"] for f in frames])          # (N, S, 3)
    dist = np.array([f["p_dist"] for f in frames])
    t = (np.array([f["t_ns"] for f in frames]) - frames[0]["t_ns"]) * 1e-9
    return t, q, prox, dist


def to_csv(frames, out: str) -> None:
    f0 = frames[0]
    head = ["time_s", "tick"]
    for j in f0["joints"]:
        head += [f"{j}_angle_deg", f"{j}_axis_x", f"{j}_axis_y", f"{j}_axis_z", f"{j}_limit"]
    for s in f0["segments"]:
        head += [f"{s}_q{c}" for c in "wxyz"] + [f"{s}_prox_{c}" for c in "xyz"] + [f"{s}_dist_{c}" for c in "xyz"]
        head += [f"{s}_valid"]
    t0 = f0["t_ns"]
    with open(out, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(head)
        for f in frames:
            row = [f"{(f['t_ns'] - t0) * 1e-9:.6f}", f["tick"]]
            for j in range(len(f["joints"])):
                row += [f"{np.degrees(f['angle'][j]):.4f}", *(f"{a:.6f}" for a in f["axis"][j]), int(f["limit"][j])]
            for i in range(len(f["segments"])):
                row += [f"{v:.6f}" for v in f["q"][i]] + [f"{v:.5f}" for v in f["p_prox"][i]]
                row += [f"{v:.5f}" for v in f["p_dist"][i]] + [int(f["valid"][i])]
            w.writerow(row)


def euler_zxy(R: np.ndarray) -> np.ndarray:
    """(Z, X, Y) angles, degrees, with R = Rz(a) Rx(b) Ry(c): BVH's channel order."""
    b = np.arcsin(np.clip(R[..., 2, 1], -1, 1))
    a = np.arctan2(-R[..., 0, 1], R[..., 1, 1])
    c = np.arctan2(-R[..., 2, 0], R[..., 2, 2])
    return np.degrees(np.stack([a, b, c], axis=-1))


def to_bvh(frames, out: str, scale: float = 100.0) -> None:
    """BVH in centimetres: hierarchy and offsets from the body model (read off the first frame, rigid),
    the root's translation and rotation, each segment's rotation relative to its parent (ZXY)."""
    f0 = frames[0]
    segs = f0["segments"]
    parent = {c: p for p, c in zip(f0["parent"], f0["child"])}
    t, q, prox, dist = _arrays(frames)
    R = rot.matrix_from_quat(q)                              # (N, S, 3, 3) world <- segment
    idx = {s: i for i, s in enumerate(segs)}
    root = [s for s in segs if s not in parent][0]
    R0, p0, d0 = R[0], prox[0], dist[0]
    children = {s: [c for c in segs if parent.get(c) == s] for s in segs}
    lines = ["HIERARCHY"]

    def node(s, depth):
        i = idx[s]
        pad = "  " * depth
        if s == root:
            lines.append(f"ROOT {s}")
            off = np.zeros(3)
        else:
            lines.append(f"{pad}JOINT {s}")
            pi = idx[parent[s]]
            off = C @ (R0[pi].T @ (p0[i] - p0[pi])) * scale
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {off[0]:.4f} {off[1]:.4f} {off[2]:.4f}")
        if s == root:
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
        else:
            lines.append(f"{pad}  CHANNELS 3 Zrotation Xrotation Yrotation")
        for c in children[s]:
            node(c, depth + 1)
        if not children[s]:
            end = C @ (R0[i].T @ (d0[i] - p0[i])) * scale
            lines.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET {end[0]:.4f} {end[1]:.4f} {end[2]:.4f}",
                          f"{pad}  }}"])
        lines.append(f"{pad}}}")
    node(root, 0)
    order = []

    def walk(s):
        order.append(s)
        for c in children[s]:
            walk(c)
    walk(root)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.01
    lines += ["MOTION", f"Frames: {len(frames)}", f"Frame Time: {dt:.6f}"]
    for k in range(len(frames)):
        vals = list(C @ prox[k, idx[root]] * scale)
        for s in order:
            i = idx[s]
            local = R[k, i] if s == root else R[k, idx[parent[s]]].T @ R[k, i]
            vals += list(euler_zxy(C @ local @ C.T))
        lines.append(" ".join(f"{v:.4f}" for v in vals))
    Path(out).write_text("\n".join(lines) + "\n")


def to_sto(frames, out: str) -> None:
    """OpenSim orientations (OpenSense): one quaternion w,x,y,z per segment, segment to world
    (east-north-up; in OpenSense use sensor_to_opensim_rotations = -1.5707963 0 0 to turn Z-up into Y-up)."""
    f0 = frames[0]
    t, q, _, _ = _arrays(frames)
    rate = 1.0 / float(np.median(np.diff(t))) if len(t) > 1 else 100.0
    names = [f"{OPENSIM.get(s, s)}_imu" for s in f0["segments"]]
    lines = [f"DataRate={rate:.6f}", "DataType=Quaternion", "version=3", "OpenSimVersion=4.1", "endheader",
             "\t".join(["time"] + names)]
    for k in range(len(frames)):
        lines.append("\t".join([f"{t[k]:.6f}"] + [",".join(f"{v:.7f}" for v in q[k, i]) for i in range(len(names))]))
    Path(out).write_text("\n".join(lines) + "\n")


# the virtual markers of a C3D export: each segment's proximal end is named after its joint
C3D_PROXIMAL = {"lower_trunk": "HIP_CENTRE", "upper_trunk": "LUMBAR", "head": "NECK",
                "upper_arm_r": "R_SHOULDER", "lower_arm_r": "R_ELBOW", "hand_r": "R_WRIST",
                "upper_arm_l": "L_SHOULDER", "lower_arm_l": "L_ELBOW", "hand_l": "L_WRIST",
                "thigh_r": "R_HIP", "shank_r": "R_KNEE", "foot_r": "R_ANKLE",
                "thigh_l": "L_HIP", "shank_l": "L_KNEE", "foot_l": "L_ANKLE"}
C3D_DISTAL = {"head": "HEAD_TOP", "hand_r": "R_FINGERTIP", "hand_l": "L_FINGERTIP", "foot_r": "R_TOE",
              "foot_l": "L_TOE"}


def _chain_ends(segs: list[str]) -> list[int]:
    """The indices of the segments whose distal end is a C3D marker (head, hands, feet)."""
    return [i for i, s in enumerate(segs) if s in C3D_DISTAL]


def c3d_markers(frames) -> tuple[list[str], np.ndarray, float]:
    """(labels, positions (N, M, 3) m, frame rate Hz): every segment's proximal end (its joint), the distal
    ends of the chains (head top, fingertips, toes), and the centre of mass where the frames carry it."""
    f0 = frames[0]
    segs = f0["segments"]
    t, _, prox, dist = _arrays(frames)
    ends = _chain_ends(segs)
    labels = [C3D_PROXIMAL[s] for s in segs] + [C3D_DISTAL[segs[i]] for i in ends]
    pts = [prox] + [dist[:, ends]]
    if all(f.get("com") is not None for f in frames):
        labels.append("COM")
        pts.append(np.array([f["com"] for f in frames])[:, None, :])
    rate = 1.0 / float(np.median(np.diff(t))) if len(t) > 1 else 100.0
    return labels, np.concatenate(pts, axis=1), rate


def to_c3d(frames, out: str) -> None:
    """C3D (millimetres, z up) through ezc3d: the virtual markers of :func:`c3d_markers`, with their labels
    and the frame rate; invalid segments' markers are written as missing (residual -1); the feet's
    contacts as gait events (:func:`gait_events`)."""
    try:
        import ezc3d
    except ImportError:
        raise RuntimeError("C3D export needs ezc3d: pip install 'isptrack[c3d]'") from None
    labels, P, rate = c3d_markers(frames)
    segs = frames[0]["segments"]
    valid = np.array([f["valid"] for f in frames], dtype=bool)                      # (N, S)
    vm = np.concatenate([valid, valid[:, _chain_ends(segs)]], axis=1)
    if len(labels) > vm.shape[1]:
        vm = np.concatenate([vm, valid.all(1, keepdims=True)], axis=1)
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    pts = np.ones((4, len(labels), len(frames)))
    pts[:3] = np.transpose(P * 1000.0, (2, 1, 0))
    pts[:3, ~vm.T] = np.nan                                   # ezc3d writes NaN as a missing marker
    c["data"]["points"] = pts
    t0 = frames[0]["t_ns"]
    for t_ns, side, label in gait_events(frames):
        t = (t_ns - t0) * 1e-9
        c.add_event([int(t // 60), float(t % 60)], context=side, label=label, icon_id=1 if "Strike" in label else 2)
    c.write(str(out))


def gait_events(frames) -> list[tuple[int, str, str]]:
    """(t_ns, "Right" or "Left", "Foot Strike" or "Foot Off") where a frame's ``contact`` flag turns on or
    off (foot_r, foot_l), in time order: the gait events labs expect in a C3D file."""
    ev = []
    prev = None
    for f in frames:
        c = f.get("contact")
        if c is None:
            continue
        if prev is not None:
            for j, side in enumerate(("Right", "Left")):
                if c[j] != prev[j]:
                    ev.append((f["t_ns"], side, "Foot Strike" if c[j] else "Foot Off"))
        prev = c
    return ev


WRITERS = {"csv": to_csv, "bvh": to_bvh, "sto": to_sto, "c3d": to_c3d}
