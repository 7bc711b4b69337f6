"""Real packs on real people, scored against optical truth: the Kiel recordings (../shared/data/real-imu/,
bench/real.py) through the daemon's own tracker (``Tracker.from_config`` on the shipped defaults, 13
segments, the loop at its configured rate), offline, beside VQF (9D, default parameters) on each pack's
same samples in the same run.

Each recording gets a standing hold before it (the mean of its first still moment plus that moment's
noise: most trials start moving), the N-pose calibration at the hold's end. Scored: each joint's angle
from its reference instant (the first where its optical truth exists), angle(R_rel(t0)^T R_rel(t)),
against the optical one, over every later sample the markers give, per trial and pooled over all samples
of all trials, by joint kind (knee, hip, ankle, elbow, shoulder, lumbar, neck) and all together.

Each body-level feature is also run switched off (``--variants``): a feature is on by default only where
the body is better with it. Usage: python bench/bench_real.py [--trials a,b] [--variants default,...]
[--data DIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real  # noqa: E402

from isptrack import config as cfgmod  # noqa: E402
from isptrack.tracker import FLAG_HEADING_UNKNOWN, Tracker  # noqa: E402

# name -> configuration overrides (dotted keys)
VARIANTS = {
    "default": {},
    "no-refine": {"calibration.functional": "off"},
    "no-footlock": {"body.foot_lock": False},
    "no-accel-aid": {"body.accel_aid": False},
    "no-heading-hold": {"body.heading_hold": False},
    "fixed-root": {"body.anchor": "fixed"},
    "no-disagree-restart": {"fusion.recover_disagree_deg": 180.0},
    "only-refine": {"body.foot_lock": False, "body.accel_aid": False, "body.heading_hold": False},
    "only-footlock": {"calibration.functional": "off", "body.accel_aid": False, "body.heading_hold": False},
    "only-accel-aid": {"calibration.functional": "off", "body.foot_lock": False, "body.heading_hold": False},
    "only-heading-hold": {"calibration.functional": "off", "body.foot_lock": False, "body.accel_aid": False},
    "all-off": {"calibration.functional": "off", "body.foot_lock": False, "body.accel_aid": False,
                "body.heading_hold": False},
}


def config_for(segments: list[str], overrides: dict) -> cfgmod.Config:
    d = cfgmod.Config().model_dump()
    d["isp"] = [{"segment": s, "port": f"sim://{s}"} for s in segments]
    for k, v in overrides.items():
        a, b = k.split(".")
        d[a][b] = v
    return cfgmod.Config.model_validate(d)


def run_tracker(cfg: cfgmod.Config, rows: list[np.ndarray], hold_ns: int, n_opt: int) -> dict[str, np.ndarray]:
    """The tracker over the rows (the hold first), N-pose calibration at the hold's end; each segment's
    R_world_seg at every optical sample instant (200 Hz, NaN where no tick lands: the loop's own rate), and
    whether that frame was flagged "heading not yet known" (n_opt,) bool."""
    tr = Tracker.from_config(cfg)
    period_ns = int(round(1e9 / cfg.loop.rate_hz))
    S = len(rows)
    end_ns = hold_ns + int(n_opt / real.RATE * 1e9)
    out = np.full((n_opt, S, 3, 3), np.nan)
    unknown = np.zeros(n_opt, dtype=bool)
    pos = np.zeros(S, dtype=np.int64)
    times = [r[:, 0] for r in rows]
    calibrated = False
    t = 0
    while t < end_ns:
        t += period_ns
        for i in range(S):
            j = int(np.searchsorted(times[i], t, side="right"))
            if j > pos[i]:
                tr.push(i, rows[i][pos[i]:j])
                pos[i] = j
        res = tr.tick(t)
        if not calibrated and t >= hold_ns - 100_000_000:
            tr.calibrate()
            calibrated = True
        k = (t - hold_ns) * real.RATE / 1e9
        if calibrated and k >= 0 and abs(k - round(k)) < 1e-6 and int(round(k)) < n_opt:
            out[int(round(k))] = res.pose.R_world_seg
            unknown[int(round(k))] = bool((res.flags & FLAG_HEADING_UNKNOWN).any())
    return {s: out[:, i] for i, s in enumerate(cfg.segments())}, unknown


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _frames(path: Path, segs: list[str], t0_ns: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A frames file's instants (s from the recording's start ``t0_ns``: the frames' ``t_ns``, the instant
    each describes) and each segment's R_world_seg (N, 3, 3)."""
    from isptrack import rotations as rot
    from service.export import read_frames
    fr = read_frames(str(path))
    order = [fr[0]["segments"].index(s) for s in segs]
    R = rot.matrix_from_quat(np.array([f["q"] for f in fr])[:, order])
    t = (np.array([f["t_ns"] for f in fr]) - t0_ns) * 1e-9
    return t, {s: R[:, i] for i, s in enumerate(segs)}


def run_daemon(cfg: cfgmod.Config, rows: list[np.ndarray], hold_ns: int, n_opt: int, tmp: Path):
    """The same rows through the daemon's own path: written as a raw recording (2 ms reads, ideal device
    clocks), replayed by ``isptrackd --replay --fast --frames-out`` (clock alignment, the automatic delay
    and prediction, the loop's ticks). Each frame is put at the instant its ``t_ns`` names: R_world_seg at
    every optical sample instant it lands on (within 0.1 ms), NaN elsewhere."""
    import os
    import subprocess
    d = cfg.model_dump()
    d["zenoh"]["listen"] = [f"tcp/127.0.0.1:{_free_port()}"]
    d["calibration"]["file"] = str(tmp / "calibration.json")
    rec, frames = tmp / "trial.isprec", tmp / "trial.frames"
    t0 = real.write_recording(rec, rows, cfg.segments(), d)
    subprocess.run([str(Path(sys.executable).parent / "isptrackd"), "--replay", str(rec), "--fast",
                    "--frames-out", str(frames)], check=True, env=dict(os.environ, STATE_DIRECTORY=str(tmp)),
                   stderr=subprocess.DEVNULL)
    t, R = _frames(frames, cfg.segments(), t0 + hold_ns)
    k = np.round(t * real.RATE).astype(np.int64)
    ok = (np.abs(t * real.RATE - k) < real.RATE * 1e-4) & (k >= 0) & (k < n_opt)
    out = {}
    for s, r in R.items():
        out[s] = np.full((n_opt, 3, 3), np.nan)
        out[s][k[ok]] = r[ok]
    return out


def run_live(cfg: cfgmod.Config, rows: list[np.ndarray], hold_ns: int, n_opt: int, tmp: Path):
    """The same rows live: each pack's samples encoded as SAMPLE frames (PROTOCOL.md, ideal device clocks)
    on a pseudo-terminal of its own, streamed in real time in 2 ms reads (bench/ptystream.py), read by a
    running ``isptrackd`` (its serial ports, clock alignment, automatic delay and prediction, loop), its
    frames recorded over zenoh by ``isptrack record`` in another process. Returns the frames' instants
    (s from the recording's start, as their ``t_ns`` name them) and each segment's R_world_seg."""
    import os
    import subprocess

    from isptrack import protocol as P
    bindir = Path(sys.executable).parent
    ptys = tmp / "pty"
    ptys.mkdir()
    segs = cfg.segments()
    for i, (seg, r) in enumerate(zip(segs, rows)):
        t_us = (r[:, 0].astype(np.int64) // 1000 + 1_000_000 * (i + 1)) % 2**32
        (ptys / f"{seg}.isp").write_bytes(P.encode_samples(0, np.arange(len(r)), t_us, real.wire_counts(r)))
        np.save(ptys / f"{seg}.t.npy", r[:, 0].astype(np.int64))
    port = _free_port()
    lines = ['subject = "s1"', "[zenoh]", 'mode = "router"', f'listen = ["tcp/127.0.0.1:{port}"]',
             "[calibration]", f'file = "{tmp / "calibration.json"}"']
    for seg in segs:
        lines += ["[[isp]]", f'segment = "{seg}"', f'port = "{ptys / seg}"']
    conf = tmp / "live.toml"
    conf.write_text("\n".join(lines) + "\n")
    env = dict(os.environ, STATE_DIRECTORY=str(tmp))
    stream = subprocess.Popen([sys.executable, str(Path(__file__).parent / "ptystream.py"), str(ptys)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert stream.stdout.readline().strip() == "ready"
    daemon = subprocess.Popen([str(bindir / "isptrackd"), "--config", str(conf)], env=env,
                              stderr=subprocess.DEVNULL)
    frames = tmp / "live.frames"
    try:
        time.sleep(2.0)
        dur = max(r[-1, 0] for r in rows) * 1e-9 + 3.0
        rec = subprocess.Popen([str(bindir / "isptrack"), "record", str(frames), "--duration", f"{dur:.1f}",
                                "-e", f"tcp/127.0.0.1:{port}"], stdout=subprocess.DEVNULL, env=env)
        time.sleep(1.0)
        stream.stdin.write("go\n")
        stream.stdin.flush()
        t0 = int(stream.stdout.readline().split()[1])
        rec.wait(dur + 30)
    finally:
        daemon.terminate()
        daemon.wait(20)
        stream.kill()
    t, R = _frames(frames, segs, t0 + hold_ns)
    keep = (t >= 0) & (t < n_opt / real.RATE)
    return t[keep], {s: r[keep] for s, r in R.items()}


def live_lags(t: np.ndarray, R: dict, R_vqf_full: dict, k0: dict, step: int, t_from_s: float) -> list[float]:
    """The live frames' knee angles (at the instants their t_ns name, ``t`` s) against VQF's on the same
    samples interpolated to those instants, ms (positive: the frames show the motion later than they say),
    from ``t_from_s`` on, each knee from its reference instant (k0 on the loop's grid of ``step`` samples)."""
    out = []
    rel_l, rel_v = real.relative(R), real.relative(R_vqf_full)
    tv = np.arange(len(next(iter(R_vqf_full.values())))) / real.RATE
    for j in ("knee_r", "knee_l"):
        if j not in k0:
            continue
        t_ref = k0[j] * step / real.RATE
        i_l, i_v = int(np.argmin(np.abs(t - t_ref))), int(round(t_ref * real.RATE))
        a = real.angles_from(rel_l[j], i_l)
        b = np.interp(t, tv, real.angles_from(rel_v[j], i_v))
        sel = t >= max(t_from_s, t_ref)
        rate = 1.0 / float(np.median(np.diff(t)))
        out.append(real.lag_ms(a[sel], b[sel], rate))
    return out


def score(rel_est: dict, rel_opt: dict, k0: dict) -> dict[str, np.ndarray]:
    """Per joint, the errors (n,) deg of the from-reference angle over the samples both give."""
    out = {}
    for j, k in k0.items():
        a = real.angles_from(rel_opt[j], k)
        b = real.angles_from(rel_est[j], k)
        ok = np.isfinite(a) & np.isfinite(b)
        ok[:k + 1] = False
        out[j] = np.degrees(b[ok] - a[ok])
    return out


def pooled(errs: list[dict[str, np.ndarray]]) -> dict[str, float]:
    out = {}
    for kind in (*real.KINDS, "joints"):
        e = [x for d in errs for j, x in d.items() if kind == "joints" or j.split("_")[0] == kind]
        e = np.concatenate(e) if e else np.zeros(0)
        out[kind] = float(np.sqrt(np.mean(e ** 2))) if len(e) else float("nan")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", default=",".join(real.TRIALS))
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--data", default=str(real.DEFAULT_DATA))
    ap.add_argument("--hold", type=float, default=3.0, help="the standing hold before each recording, s")
    ap.add_argument("--live", action="store_true", help="also stream each trial live: its samples as ISP frames "
                    "on pseudo-terminals in real time (2 ms reads) to a running isptrackd, its frames recorded "
                    "over zenoh (about the trials' length in real time)")
    ap.add_argument("--daemon", action="store_true", help="also replay each trial through isptrackd (a raw "
                    "recording of 2 ms reads, --replay --fast --frames-out): the daemon's own path, and its "
                    "frames' instants")
    a = ap.parse_args(argv)
    data = Path(a.data)
    if not data.exists():
        print(f"bench_real: no recordings at {data}; skipped")
        return 0
    segments = [s for s in cfgmod.SEGMENTS if s in real.PACKS]
    variants = a.variants.split(",")
    allerr = {v: [] for v in ["vqf", *variants, *(["daemon"] if a.daemon else [])]}
    known = {v: [] for v in allerr}
    lags: dict[str, list[float]] = {}
    cols = (*real.KINDS, "joints")
    print(f"{'trial':16s} {'method':16s} " + " ".join(f"{c:>8s}" for c in cols) + "   (RMS deg, from-reference angles)")
    t_start = time.perf_counter()
    for name in a.trials.split(","):
        tri = real.load_trial(name, data)
        rows, hold_ns, start = real.rows_with_hold(tri, segments, a.hold)
        R_opt = {s: real.optical_frames(tri, s)[start:] for s in segments}
        n_opt = len(next(iter(R_opt.values())))
        # every method on the loop's ticks (every step-th optical sample), each joint from the same t0
        step = max(1, int(round(real.RATE / cfgmod.Config().loop.rate_hz)))
        grid = slice(0, None, step)
        rel_opt = {j: r[grid] for j, r in real.relative(R_opt).items()}
        k0 = real.reference_instants(rel_opt)
        nh = int(round(hold_ns * real.RATE / 1e9))
        Rv = real.vqf_orientations(rows)[nh:nh + n_opt]
        R_vqf = {s: Rv[grid, i] for i, s in enumerate(segments)}
        rel = {"vqf": real.relative(R_vqf)}
        t_known = None
        if a.daemon:
            import tempfile
            with tempfile.TemporaryDirectory() as tmp:
                R_d = run_daemon(config_for(segments, {}), rows, hold_ns, n_opt, Path(tmp))
            rel["daemon"] = real.relative({s: r[grid] for s, r in R_d.items()})
        live = None
        if a.live:
            import tempfile
            with tempfile.TemporaryDirectory() as tmp:
                live = run_live(config_for(segments, {}), rows, hold_ns, n_opt, Path(tmp))
        for v in variants:
            R_est, unknown = run_tracker(config_for(segments, VARIANTS[v]), rows, hold_ns, n_opt)
            rel[v] = real.relative({s: r[grid] for s, r in R_est.items()})
            if t_known is None and VARIANTS[v].get("calibration.functional", "online") == "online":
                u = unknown[grid]
                t_known = int(np.argmax(~u)) if (~u).any() else len(u)
        t_known = t_known or 0
        if live is not None:
            ls = live_lags(*live, {s: Rv[:, i] for i, s in enumerate(segments)}, k0, step,
                           t_known * step / real.RATE)
            lags.setdefault("live", []).extend(ls)
        # every method from the reference instant the first refining variant's heading became known on (frames
        # before it are flagged: a consumer is told they may turn), on the same samples
        k0_known = {j: max(k, t_known) for j, k in k0.items() if max(k, t_known) < len(rel_opt[j])}
        # frame instants: each method's knee angles against VQF's on the same samples (cross-correlation)
        for m, r in rel.items():
            if m == "vqf":
                continue
            # from the instant the heading is known (its landing turns every joint's axes)
            ls = [real.lag_ms(real.angles_from(r[j], k0[j])[t_known:],
                              real.angles_from(rel["vqf"][j], k0[j])[t_known:], real.RATE / step)
                  for j in ("knee_r", "knee_l") if j in k0]
            lags.setdefault(m, []).extend(ls)
        for m, r in rel.items():
            e, ek = score(r, rel_opt, k0), score(r, rel_opt, k0_known)
            allerr[m].append(e)
            known[m].append(ek)
            p, pk = pooled([e]), pooled([ek])
            print(f"{name:16s} {m:16s} " + " ".join(f"{p[c]:8.2f}" for c in cols)
                  + f"   known after {t_known * step / real.RATE:4.1f} s: joints {pk['joints']:6.2f}")
    print()
    for title, table in (("POOLED", allerr), ("POOLED KNOWN", known)):
        base = pooled(table["vqf"])
        for m, errs in table.items():
            p = pooled(errs)
            print(f"{title:16s} {m:16s} " + " ".join(f"{p[c]:8.2f}" for c in cols)
                  + ("" if m == "vqf" else f"   joints {p['joints'] / base['joints']:.2f} x VQF"))
    for m, ls in lags.items():
        print(f"{'KNEE LAG':16s} {m:16s} median {np.nanmedian(ls):+6.2f} ms against VQF on the same samples "
              f"(range {np.nanmin(ls):+.2f} to {np.nanmax(ls):+.2f}; positive: later)")
    print("POOLED: from each joint's first optical instant; POOLED KNOWN: from the instant the heading became "
          "known in the first variant that refines it (its earlier frames flagged), every method on the same samples")
    print(f"({time.perf_counter() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
