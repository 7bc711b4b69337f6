"""Orientation accuracy on real data: the BROAD benchmark's 14 trials in ../shared/data/broad/.

For each trial and method: RMS of total, heading and inclination error over the scored (``movement``)
samples, with the benchmark's error measure (q_err = q_est * conj(q_opt), earth frame). VQF (pip
``vqf``, default parameters, online, 9D) runs on the same trials in the same run. One parameter set for
all trials. Usage: python bench/broad.py [--methods a,b] [--trials N] [--data DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from isptrack import fusion
from isptrack import rotations as rot

HERE = Path(__file__).resolve().parent
DEFAULT_DATA = HERE.parent.parent / "shared" / "data" / "broad"


def errors(q_est, q_opt, movement):
    qe = rot.quat_mul(q_est, rot.quat_conj(q_opt))
    w, z = np.abs(qe[:, 0]), qe[:, 3]
    tot = 2 * np.arccos(np.clip(w, 0, 1))
    head = 2 * np.arctan(np.abs(z / np.maximum(w, 1e-12)))
    inc = 2 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0, 1))
    sel = movement & np.isfinite(q_opt).all(axis=1)
    rms = lambda e: float(np.degrees(np.sqrt(np.mean(e[sel] ** 2))))  # noqa: E731
    return rms(tot), rms(head), rms(inc)


def run_vqf(gyr, acc, mag, rate):
    from vqf import VQF
    v = VQF(1.0 / rate)
    out = v.updateBatch(np.ascontiguousarray(gyr, dtype=float), np.ascontiguousarray(acc, dtype=float),
                        np.ascontiguousarray(mag, dtype=float))
    return out["quat9D"]


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=str(DEFAULT_DATA))
    ap.add_argument("--methods", default="zhu2004,zhu2004_fading,zhu2004_bias,zhu2004_robust,vqf")
    ap.add_argument("--trials", type=int, default=0, help="only the first N trials")
    ap.add_argument("--json", default=None, help="also write the table here")
    a = ap.parse_args(argv)
    data = Path(a.data)
    files = sorted(data.glob("*.npz"))
    if a.trials:
        files = files[:a.trials]
    if not files:
        print(f"no BROAD trials in {data}", file=sys.stderr)
        return 1
    methods = a.methods.split(",")
    res = {m: [] for m in methods}
    secs = {m: 0.0 for m in methods}
    trials = []
    for f in files:
        d = np.load(f)
        trials.append((f.stem, float(d["sampling_rate"]),
                       tuple(d[k].astype(float) for k in ("imu_gyr", "imu_acc", "imu_mag")),
                       d["opt_quat"].astype(float), d["movement"].astype(bool)))
    rates = {t[1] for t in trials}
    estimates = {}
    for m in methods:
        t0 = time.perf_counter()
        if m == "vqf":
            try:
                estimates[m] = [run_vqf(*t[2], t[1]) for t in trials]
            except ImportError:
                print("vqf is not installed (pip install '.[bench]')", file=sys.stderr)
                return 1
        elif len(rates) == 1:   # every trial at once, one filter lane each
            estimates[m] = fusion.estimate_many([t[2] for t in trials], trials[0][1], m)
        else:
            estimates[m] = [fusion.estimate(*t[2], t[1], m) for t in trials]
        secs[m] = time.perf_counter() - t0
    print(f"{'trial':<44}" + "".join(f"{m:>16}" for m in methods) + "   (total RMSE, deg)")
    for i, (name, _, _, q_opt, mov) in enumerate(trials):
        row = []
        for m in methods:
            e = errors(estimates[m][i], q_opt, mov)
            res[m].append(e)
            row.append(e[0])
        print(f"{name:<44}" + "".join(f"{x:16.2f}" for x in row), flush=True)
    print()
    print(f"{'mean over trials':<24}{'total':>10}{'heading':>10}{'inclination':>13}{'worst dist./VQF':>17}"
          f"{'cpu s':>8}")
    table = {}
    for m in methods:
        e = np.array(res[m])
        worst = ""
        if "vqf" in res and m != "vqf":
            dist = np.array(["_disturbed_" in t[0] for t in trials])
            ratio = e[:, 0] / np.array(res["vqf"])[:, 0]
            worst = f"{ratio[dist].max():.2f}" if dist.any() else ""
        table[m] = {"total": float(e[:, 0].mean()), "heading": float(e[:, 1].mean()),
                    "inclination": float(e[:, 2].mean()), "per_trial": e.tolist()}
        print(f"{m:<24}{e[:, 0].mean():10.3f}{e[:, 1].mean():10.3f}{e[:, 2].mean():13.3f}{worst:>17}"
              f"{secs[m]:8.1f}")
    if "vqf" in table and fusion.DEFAULT in table:
        d, v = table[fusion.DEFAULT], table["vqf"]
        w = max(float(x) for x in [0.0] + [a[0] / b[0] for a, b, t in zip(d["per_trial"], v["per_trial"], trials)
                                          if "_disturbed_" in t[0]])
        print(f"default ({fusion.DEFAULT}) against VQF in this run: total {d['total']:.3f} vs {v['total']:.3f} "
              f"({'PASS' if d['total'] < v['total'] else 'FAIL'}), inclination {d['inclination']:.3f} vs "
              f"{v['inclination']:.3f} ({'PASS' if d['inclination'] <= v['inclination'] else 'FAIL'}), worst "
              f"disturbed trial {w:.2f}x VQF ({'PASS' if w <= 1.2 else 'FAIL'})")
    print("published: VQF 2.44 / 2.29 / 0.72 deg; Madgwick (beta 0.12) 5.38 / 4.42 / 2.70 deg")
    if a.json:
        Path(a.json).write_text(json.dumps(table, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
