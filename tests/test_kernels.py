"""The compiled kernels (isptrack.kernels) against the numpy code they replace, kept as the reference."""

import subprocess
import sys
from dataclasses import fields

import numpy as np
import pytest

from isptrack import fusion, kernels
from isptrack import rotations as rot
from isptrack.body import BodyModel
from isptrack.sim.sensors import SensorParams
from tests.conftest import ROOT
from tests.test_fusion import record

pytestmark = pytest.mark.skipif(not kernels.ENABLED, reason=f"compiled kernels not in use: {kernels.REASON}")


def both(fn):
    """fn(compiled) with the compiled kernels, then with the numpy reference: each object fn makes chooses
    its path once, from its ``compiled`` argument."""
    return fn(True), fn(False)


def _rotations(rng, n):
    R = rot.rotvec_to_matrix(rng.normal(0, 1.5, (n, 3)))
    R[0] = np.eye(3)                                            # identity
    R[1] = rot.rot_axis_angle(np.array([0.0, 1.0, 0.0]), np.pi)   # half turns: Shepperd's branches
    R[2] = rot.rot_axis_angle(np.array([1.0, 0.0, 0.0]), np.pi)
    R[3] = rot.rot_axis_angle(np.array([0.0, 0.0, 1.0]), np.pi - 1e-9)
    return R


@pytest.mark.parametrize("segments,root,anchor", [(None, "lower_trunk", "fixed"), (None, "foot_l", "fixed"),
                                                  (None, "lower_trunk", "stance_foot"),
                                                  (["upper_trunk", "upper_arm_r", "lower_arm_r", "hand_r"],
                                                   "lower_trunk", "fixed")])
def test_compiled_pose_equals_the_reference(segments, root, anchor):
    rng = np.random.default_rng(4)
    kw = {} if segments is None else {"segments": segments}
    for trial in range(20):
        models = [BodyModel(root=root, anchor=anchor, compiled=c, **kw) for c in (True, False)]
        assert models[0].compiled and not models[1].compiled
        R = _rotations(rng, len(models[0].segments))
        if trial % 2:
            R[:, :, :] = R[0]                                   # every joint at zero
        a, b = models[0].pose(R), models[1].pose(R)
        for name in ("quat", "p_prox", "p_dist", "joint_angle", "joint_axis", "joint_swing", "joint_twist"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-12, err_msg=name)
        np.testing.assert_array_equal(a.joint_limit, b.joint_limit)


def test_compiled_orientation_and_transitions_equal_the_reference():
    rng = np.random.default_rng(5)
    x = rng.normal(0, 10, (8, 9))
    x[0, :3] = 0.0                                              # no gravity yet: level
    x[1, 3:6] = x[1, :3] * 2.0                                  # field along gravity: any heading
    x[:, 6:] = rng.normal(0, 0.01, (8, 3))                      # a bias
    last = rng.normal(0, 2, (8, 3))
    filters = {}
    for c in (True, False):
        filters[c] = fusion.make_filter("zhu2004_robust", 8, compiled=c)
        filters[c].x[:] = x
        filters[c].last_gyr[:] = last
    assert filters[True].compiled and not filters[False].compiled
    pre = rot.rotvec_to_matrix(rng.normal(0, 0.2, (8, 3)))
    ahead = rng.uniform(0, 0.02, 8)
    gyr = rng.normal(0, 3, (8, 6, 3))
    new = rng.normal(0, 3, (8, 3))
    for args in ((ahead, pre, new), (ahead, None, None), (0.005, pre, None), ()):   # (): the state's own
        a, b = both(lambda c: filters[c].matrix(*args))         # noqa: B023
        np.testing.assert_allclose(a, b, atol=1e-12)
        assert np.allclose(a @ np.swapaxes(a, 1, 2), np.eye(3), atol=1e-12)
    counts = np.array([0, 1, 2, 3, 4, 5, 6, 6])
    dt = rng.uniform(0.001, 0.01, (8, 6))
    a, b = both(lambda c: filters[c].transition(gyr, dt, counts))
    np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_array_equal(a[0], np.eye(3))


@pytest.mark.parametrize("method", ["zhu2004", "zhu2004_fading", "zhu2004_bias", "zhu2004_robust"])
def test_compiled_kalman_step_follows_the_reference_over_a_walk(method):
    # 20 s of walking, three lanes (one of them masked now and then), steps of one to five samples: the
    # compiled step and gathering and the numpy reference stay within 1e-9 in state and covariance
    t, gyr, acc, mag, _ = record("walk", SensorParams(), rate=100, dur=20)

    def run(compiled):
        f = fusion.make_filter(method, 3, compiled=compiled)
        rng = np.random.default_rng(0)
        k = 0
        flags = []
        while k < len(t) - 8:
            n = int(rng.integers(1, 6))
            G, A, M = (np.stack([v[k:k + n]] * 3) for v in (gyr, acc, mag))
            counts = np.array([n, max(n - 1, 0), n])
            if n == 1:
                f.update(G[:, 0], A[:, 0], M[:, 0], np.full(3, 0.01), counts > 0)
            else:
                f.update_many(G, A, M, np.full((3, n), 0.01), counts)
            flags.append(f.flags.copy())
            k += n
        return f, np.array(flags)
    (fa, fl_a), (fb, fl_b) = both(run)
    np.testing.assert_allclose(fa.x, fb.x, atol=1e-9)
    np.testing.assert_allclose(fa.P, fb.P, atol=1e-9)
    for name in ("acc_lpf", "lever", "rest_time", "field_norm", "r_acc", "r_mag", "lam"):
        np.testing.assert_allclose(getattr(fa, name), getattr(fb, name), atol=1e-9, err_msg=name)
    np.testing.assert_array_equal(fl_a, fl_b)


@pytest.mark.parametrize("aot", [True, False])
def test_without_executable_memory_the_ahead_of_time_kernels_or_the_numpy_reference_run(aot):
    # systemd's MemoryDenyWriteExecute, as the kernel's PR_SET_MDWE: the ahead-of-time module needs no
    # executable memory and runs; numba's JIT cannot, and the tracker falls back to numpy by itself
    if aot and kernels.BACKEND != "aot":
        pytest.skip(f"no ahead-of-time module: {kernels.REASON}")
    code = (
        "import ctypes, numpy as np\n"
        "libc = ctypes.CDLL(None, use_errno=True)\n"
        "if libc.prctl(65, 1, 0, 0, 0) != 0: raise SystemExit('no PR_SET_MDWE: ' + str(ctypes.get_errno()))\n"
        "from isptrack import kernels\n"
        "from isptrack.tracker import Tracker\n"
        "tr = Tracker(['upper_trunk', 'head'], loop_hz=1000, correct_hz=100)\n"
        "rows = np.zeros((3, 10)); rows[:, 0] = [1e7, 1.5e7, 2e7]; rows[:, 6] = 9.8; rows[:, 8:] = [21, -45]\n"
        "tr.push(0, rows); tr.push(1, rows)\n"
        "valid = [tr.tick(int(2.5e7) + k * 1000000).valid.all() for k in range(10)][-1]\n"
        "print(kernels.status()['backend'], valid, kernels.status()['reason'])\n")
    import os
    env = dict(os.environ, ISPTRACK_AOT="1" if aot else "0")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60, env=env)
    if "no PR_SET_MDWE" in r.stderr:
        pytest.skip(r.stderr.strip())
    assert r.returncode == 0, r.stderr
    backend, valid, reason = r.stdout.split(" ", 2)
    assert valid == "True"
    if aot:
        assert backend == "aot"
    else:
        assert backend == "None" and "executable memory" in reason


@pytest.mark.parametrize("correct_hz", [None, 100.0])
def test_compiled_tracker_equals_the_reference_tick_by_tick(correct_hz):
    # 15 segments, samples arriving up to 20 ms ahead of the tick's instant in uneven batches (and one
    # burst that makes the queue grow), one segment silent for a while; half the segments still for a
    # while (two of them at the edge of the stillness test), one saturating its gyro meanwhile (the
    # lost-track watch restarts it): frame by frame
    # the same, the feet's energy, the flags and the watch's counters too
    from isptrack.body import SEGMENTS
    from isptrack.tracker import Tracker
    rng = np.random.default_rng(6)
    trackers = {}
    for compiled in (True, False):
        trackers[compiled] = Tracker(list(SEGMENTS), "zhu2004_robust", loop_hz=1000.0, correct_hz=correct_hz,
                                     compiled=compiled)
    assert trackers[True].filter.compiled and not trackers[False].body.compiled
    next_t = np.full(15, 1_000_000.0)
    thigh = list(SEGMENTS).index("thigh_r")
    for k in range(700):
        t_tick = (k + 1) * 1_000_000
        n = rng.integers(0, 4, 15)
        n[3] = 0 if 200 <= k < 500 else n[3]                 # segment 3 falls silent, then comes back
        if k == 300:
            n[5] = 400                                        # a burst: the queue must grow
        K = int(n.max())
        rows = np.zeros((15, K, 10))
        for i in range(15):
            next_t[i] = max(next_t[i], t_tick - 10e6)        # a silent ISP resumes in the present
            ts = next_t[i] + np.arange(n[i]) * 1e6 / 1.5
            next_t[i] = ts[-1] + 1e6 / 1.5 if n[i] else next_t[i]
            rows[i, :n[i], 0] = ts
            rows[i, :n[i], 1:4] = rng.normal(0, 1.0, (n[i], 3))
            rows[i, :n[i], 4:7] = [0.0, 0.0, 9.81] + rng.normal(0, 0.3, (n[i], 3))
            rows[i, :n[i], 7:10] = [0.0, 21.0, -45.0] + rng.normal(0, 0.5, (n[i], 3))
            if 100 <= k < 450 and i < 8:                      # still: near 1 g, turning slowly
                rows[i, :n[i], 1:4] = rng.normal(0, 0.05, (n[i], 3))
                rows[i, :n[i], 4:7] = [0.0, 0.0, 9.80665] + rng.normal(0, 0.12 if i >= 6 else 0.02, (n[i], 3))
            if k in (150, 151) and i == 2 and n[i]:
                rows[i, 0, 2] = 40.0                          # beyond the gyro's range: saturated
            if 520 <= k < 620 and i == thigh:                 # a magnet by one thigh: its heading is held
                rows[i, :n[i], 7:10] += [12.0, 0.0, 0.0]
        res = {}
        for compiled in (True, False):
            trackers[compiled].push_many(rows, n)
            res[compiled] = trackers[compiled].tick(t_tick - 20_000_000)
        a, b = res[True], res[False]
        np.testing.assert_array_equal(a.flags, b.flags)
        np.testing.assert_array_equal(trackers[True]._foot_gyr, trackers[False]._foot_gyr)
        np.testing.assert_array_equal(trackers[True]._foot_acc, trackers[False]._foot_acc)
        np.testing.assert_array_equal(trackers[True]._quiet, trackers[False]._quiet)   # still or not, alike
        for name in ("_field", "_mag_dist"):          # the field watch's state (numpy's arcsin: within ulps)
            np.testing.assert_allclose(getattr(trackers[True], name), getattr(trackers[False], name), rtol=1e-12,
                                       atol=1e-12, err_msg=name)
        np.testing.assert_array_equal(a.valid, b.valid)
        np.testing.assert_array_equal(a.consumed, b.consumed)
        np.testing.assert_array_equal(a.last_ns, b.last_ns)
        np.testing.assert_allclose(a.pose.quat, b.pose.quat, atol=1e-9)
        np.testing.assert_allclose(a.pose.p_dist, b.pose.p_dist, atol=1e-9)
    assert a.valid.all() and trackers[True].pending() == trackers[False].pending() > 0
    for name in ("saturated", "recoveries"):
        np.testing.assert_array_equal(getattr(trackers[True], name), getattr(trackers[False], name), err_msg=name)
    assert trackers[True].saturated[2] > 0 and trackers[True].recoveries[2] > 0
    assert trackers[True]._mag_dist[thigh] > 0.05 or trackers[True].heading_held[thigh] > 0   # it was disturbed
    # ... and its heading held, as long in both (kernels.heading_turns and zhu_turn_heading)
    np.testing.assert_allclose(trackers[True].heading_held, trackers[False].heading_held, atol=1e-12)
    assert trackers[True].heading_held[thigh] > 0


def _variants():
    """Every field of the default filter's tunables changed in turn (flags flipped, numbers moved, zeros
    switched on), so that no parameter's compiled handling goes unchecked."""
    import dataclasses

    from isptrack.fusion.zhu2004 import RobustParams
    base = RobustParams()
    out = []
    for f in dataclasses.fields(base):
        v = getattr(base, f.name)
        if isinstance(v, bool):
            new = not v
        elif v == 0:
            new = {"acc_lpf_s": 1.0}.get(f.name, 0.5)        # gyr_prev_weight 0.5: the trapezoid
        else:
            new = v * 1.7
        out.append(pytest.param(dataclasses.replace(base, **{f.name: new}), id=f"{f.name}={new:g}"))
    return out


@pytest.mark.parametrize("params", _variants())
def test_compiled_filter_equals_the_reference_for_every_parameter(params):
    t, gyr, acc, mag, _ = record("walk", SensorParams(), rate=100, dur=6)
    cls = fusion.Zhu2004Robust if params.estimate_bias else fusion.Zhu2004

    def run(compiled):
        f = cls(2, params, 100.0, compiled)
        k = 0
        while k < len(t) - 4:
            n = 1 + k % 3
            G, A, M = (np.stack([v[k:k + n]] * 2) for v in (gyr, acc, mag))
            counts = np.array([n, max(n - 1, 0)])
            if n == 1:
                f.update(G[:, 0], A[:, 0], M[:, 0], np.full(2, 0.01), counts > 0)
            else:
                f.update_many(G, A, M, np.full((2, n), 0.01), counts)
            k += n
        return f
    fa, fb = both(run)
    np.testing.assert_allclose(fa.x, fb.x, atol=1e-9)
    np.testing.assert_allclose(fa.P, fb.P, atol=1e-9)
    np.testing.assert_array_equal(fa.flags, fb.flags)


def test_the_filter_state_is_the_compiled_steps_arguments():
    # the state dataclass's fields, in order, are what the compiled step takes after its inputs; the
    # coefficients are one object both steps read by name, made from the tunables in one place
    import dataclasses
    import inspect

    from isptrack.fusion.zhu2004 import RobustParams, Zhu2004Coefficients, Zhu2004State
    from isptrack.kernels.zhu2004 import zhu_step
    names = list(inspect.signature(getattr(zhu_step, "py_func", zhu_step)).parameters)
    assert names[names.index("ridge") + 1:] == [f.name for f in dataclasses.fields(Zhu2004State)]
    f = fusion.make_filter("zhu2004_robust", 3)
    assert f.coef == Zhu2004Coefficients.from_params(RobustParams())
    assert f.x is f.state.x and f.coef.lpf and f.coef.rest_bias


def test_the_clamped_pose_is_the_reference_on_both_paths():
    # clamping runs the numpy code whatever ENABLED says (the compiled pose has no clamp): both agree
    rng = np.random.default_rng(9)
    R = _rotations(rng, 15)
    a, b = both(lambda c: BodyModel(clamp=True, compiled=c).pose(R))
    for name in ("quat", "p_prox", "p_dist", "joint_angle", "joint_axis"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=1e-12, err_msg=name)
    assert a.joint_limit.any()


@pytest.mark.parametrize("method", ["zhu2004", "zhu2004_fading", "zhu2004_bias", "zhu2004_robust"])
def test_the_compiled_batch_run_equals_the_reference_sample_by_sample(method):
    # fusion.estimate's one compiled call over a whole recording (Zhu2004.run) against the numpy filter
    # updated sample by sample: the same orientations and flags
    t, gyr, acc, mag, _ = record("walk", SensorParams(), rate=100, dur=8)
    G, A, M = (np.stack([v, v[::-1]], axis=1) for v in (gyr, acc, mag))     # two lanes
    dt = np.full(G.shape[:2], 0.01)
    (qa, fa), (qb, fb) = both(lambda c: fusion.make_filter(method, 2, compiled=c).run(G, A, M, dt))
    np.testing.assert_allclose(np.abs((qa * qb).sum(-1)), 1.0, atol=1e-9)
    np.testing.assert_array_equal(fa, fb)
    q = fusion.estimate(gyr, acc, mag, 100.0, method)
    np.testing.assert_allclose(np.abs((q * qa[:, 0]).sum(-1)), 1.0, atol=1e-9)


_RUN_BOTH = '''
import sys
import numpy as np
from isptrack import fusion, kernels
from isptrack.body import SEGMENTS
from isptrack.rows import ACC, GYR, MAG, T, WIDTH
from isptrack.tracker import Tracker
rng = np.random.default_rng(3)
out = {}
for method, loop_hz, correct_hz in (("zhu2004_robust", 1000.0, 100.0), ("zhu2004_fading", 100.0, None)):
    tr = Tracker(list(SEGMENTS), method=method, loop_hz=loop_hz, correct_hz=correct_hz)
    S = tr.S
    rows = np.zeros((S, 6, WIDTH))
    t, poses = 1_000_000, []
    for k in range(300):
        n = rng.integers(0, 6, S)
        rows[:, :, T] = t + np.arange(1, 7) * 1_000_000
        rows[:, :, GYR] = rng.normal(0, 0.5, (S, 6, 3))
        rows[:, :, ACC] = [0.3, -0.2, 9.81] + rng.normal(0, 0.3, (S, 6, 3))
        rows[:, :, MAG] = [1.0, 21.0, -45.0] + rng.normal(0, 0.5, (S, 6, 3))
        tr.push_many(rows, n)
        t += 3_000_000
        r = tr.tick(t - 2_000_000)
        poses.append(np.concatenate([r.pose.quat.ravel(), r.pose.p_dist.ravel(), r.pose.joint_angle,
                                     r.pose.joint_axis.ravel(), r.flags.astype(float)]))
    out[method] = np.array(poses)
g = rng.normal(0, 1, (2000, 3)); a = [0, 0, 9.81] + rng.normal(0, 1, (2000, 3))
m = [20, 0, -40] + rng.normal(0, 1, (2000, 3))
out["estimate"] = fusion.estimate(g, a, m, 100.0)
f = fusion.make_filter("zhu2004", 3)
out["transition"] = f.transition(rng.normal(0, 1, (3, 4, 3)), np.full((3, 4), 0.01), np.array([4, 2, 0]))
from isptrack.align import ClockAligner
c = ClockAligner()
out["align"] = np.concatenate([c.update(np.arange(k * 8, k * 8 + 8, dtype=np.int64) * 1000,
                                        1e9 + k * 8e6 + rng.exponential(3e5)) for k in range(2000)])
np.savez(sys.argv[1], backend=np.array(kernels.BACKEND or "numpy"), **out)
'''


@pytest.mark.parametrize("method", ["zhu2004", "zhu2004_fading", "zhu2004_bias", "zhu2004_robust"])
def test_a_kalman_step_from_the_trackers_rows_is_the_gathered_step_bit_for_bit(method):
    # Zhu2004.update_rows (kernels.zhu_update: the gathering and the step in one call, from the rows) against
    # update_many with the sensors' columns split out (zhu_gather, then zhu_step), compiled both: 20 s of
    # walking, uneven counts (a lane without samples now and then), every state array equal to the bit
    from isptrack.rows import ACC, GYR, MAG, WIDTH
    if not kernels.ENABLED:
        pytest.skip(f"no compiled kernels: {kernels.REASON}")
    t, gyr, acc, mag, _ = record("walk", SensorParams(), rate=100, dur=20)
    fa, fb = (fusion.make_filter(method, 3, compiled=True) for _ in range(2))
    rng = np.random.default_rng(3)
    k = 0
    while k < len(t) - 8:
        n = int(rng.integers(2, 7))
        rows = np.zeros((3, n, WIDTH))
        for lane in range(3):
            rows[lane, :, GYR], rows[lane, :, ACC], rows[lane, :, MAG] = gyr[k:k + n], acc[k:k + n], mag[k:k + n]
        counts = np.array([n, int(rng.integers(0, n + 1)), n])
        dt = rng.uniform(0.008, 0.012, (3, n))
        fa.update_rows(rows, dt, counts)
        fb.update_many(rows[:, :, GYR], rows[:, :, ACC], rows[:, :, MAG], dt, counts)
        k += n
    for a, b, name in zip(fa.state.arrays(), fb.state.arrays(), [f.name for f in fields(fa.state)]):
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert np.isfinite(fa.x).all() and fa.initialised.all()


def test_the_ahead_of_time_kernels_are_the_jit_kernels_bit_for_bit(tmp_path):
    # the module `isptrack kernels --build` makes runs the same machine code's arithmetic as numba's JIT:
    # trackers of two filter variants (one and several samples a tick, uneven arrivals), the batch API and
    # the gyro prediction, each in a fresh process, compared exactly
    import os
    if kernels.BACKEND != "aot":
        pytest.skip(f"no ahead-of-time module: {kernels.REASON}")
    res = {}
    for aot in ("1", "0"):
        path = tmp_path / f"aot{aot}.npz"
        r = subprocess.run([sys.executable, "-c", _RUN_BOTH, str(path)], capture_output=True, text=True, cwd=ROOT,
                           timeout=300, env=dict(os.environ, ISPTRACK_AOT=aot))
        assert r.returncode == 0, r.stderr
        res[aot] = np.load(path)
    assert str(res["1"]["backend"]) == "aot" and str(res["0"]["backend"]) == "jit"
    for key in ("zhu2004_robust", "zhu2004_fading", "estimate", "transition", "align"):
        assert np.isfinite(res["1"][key]).all(), key
        np.testing.assert_array_equal(res["1"][key], res["0"][key], err_msg=key)


def test_a_module_built_from_other_sources_is_never_loaded(tmp_path):
    # the module's name is a hash of the kernels' sources and numpy's version: a copy of the package whose
    # kernel source changed finds no module of its own, says so, and runs the JIT (or numpy)
    import os
    import shutil
    if kernels.BACKEND != "aot":
        pytest.skip(f"no ahead-of-time module: {kernels.REASON}")
    pkg = tmp_path / "isptrack"
    shutil.copytree(ROOT / "isptrack", pkg, ignore=shutil.ignore_patterns("__pycache__"))
    code = "from isptrack import kernels; print(kernels.BACKEND, kernels.aot_module_name(), kernels.REASON, sep='|')"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120,
                       env=dict(os.environ, PYTHONPATH=str(tmp_path)))
    assert r.stdout.split("|")[0] == "aot", r.stdout + r.stderr          # the copy as it is: its module loads
    with open(pkg / "kernels" / "zhu2004.py", "a") as f:
        f.write("\n# changed\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, timeout=120,
                       env=dict(os.environ, PYTHONPATH=str(tmp_path)))
    backend, name, reason = r.stdout.strip().split("|")
    assert backend != "aot" and name != kernels.aot_module_name()
    assert "other sources" in reason and "isptrack kernels --build" in reason


def _deliveries(rng, drift_ppm, rate_hz, burst_ms, per_sample, n_reads=6000):
    """Reads of one pack: (t_us (n,), receive time(s), restart marks or None), through a 32-bit wrap of its
    clock 20 s in, with a restart (a new epoch) two thirds of the way; bursts of ``burst_ms`` and jitter."""
    period_us = 1e6 / rate_hz
    t0 = (1 << 32) - 20_000_000
    k, t_host, reads = 0, 5e12, []
    for j in range(n_reads):
        n = int(rng.integers(1, max(2, int(burst_ms * 1e3 / period_us)) + 2))
        idx = np.arange(k, k + n)
        tus = ((t0 + np.floor(idx * period_us)).astype(np.int64)) % (1 << 32)
        s = t_host + idx * period_us * 1e3 * (1 + drift_ppm * 1e-6)
        r = s + rng.exponential(2e5, n) if per_sample else float(s[-1] + rng.exponential(2e5))
        rs = None
        if j == 2 * n_reads // 3:
            rs = np.zeros(n, bool)
            rs[n // 2] = True
        reads.append((tus, r, rs))
        k += n
    return reads


@pytest.mark.parametrize("drift_ppm,rate_hz,burst_ms,per_sample", [(80.0, 1000.0, 8.0, False),
                                                                   (-100.0, 100.0, 16.0, False),
                                                                   (30.0, 200.0, 2.0, True)])
def test_compiled_clock_alignment_equals_the_reference_bit_for_bit(drift_ppm, rate_hz, burst_ms, per_sample):
    # the I/O process maps every read through kernels.align_feed/align_map/envelope_line; the reference is
    # ClockAligner's Python loops. Same reads (wrap, restart, one receive time a read or one a sample), the
    # same instants, fits and arrival delays, exactly: a replay gives the same frames on either path
    from isptrack.align import ClockAligner
    reads = _deliveries(np.random.default_rng(7), drift_ppm, rate_hz, burst_ms, per_sample)
    out = {}
    for compiled in (True, False):
        c = ClockAligner(compiled=compiled)
        assert c.compiled is compiled
        h = np.concatenate([c.update(t, r, rs) for t, r, rs in reads])
        out[compiled] = (h, c.drift_ppm, c.points, c.span_s, c.offset_ns, c.epochs, c.arrival_ms(99.9))
    np.testing.assert_array_equal(out[True][0], out[False][0])
    assert out[True][1:] == out[False][1:]
    assert out[True][5] == 1 and out[True][2] > 20       # the restart was seen; the new epoch fitted a line
    assert abs(out[True][1] + drift_ppm) < 5    # and found the drift (a pack whose seconds last longer runs slow)


def test_compiled_envelope_line_equals_the_reference():
    from isptrack.align import lower_envelope_line
    rng = np.random.default_rng(2)
    for n in (1, 2, 3, 10, 120):
        for _ in range(50):
            t = np.sort(rng.uniform(0, 60e9, n))
            y = 3e5 * t * 1e-9 * rng.choice([-1e-4, 0.0, 1e-4]) + rng.exponential(1e5, n)
            assert lower_envelope_line(t, y, kernels.envelope_line) == lower_envelope_line(t, y)


@pytest.mark.parametrize("case", ["stairs", "jumps"])
def test_the_compiled_locomotion_equals_the_reference_over_a_walk_on_stairs_and_jumps(case):
    # a simulated course (walking, stairs) with every pack askew, the lower trunk's too, facing anywhere, a
    # tall body of its own dimensions and realistic sensor errors, tracked at 100 Hz: at every tick the foot
    # locomotion's inputs and state are copied (its update's and its foot lock's), and the compiled calls
    # and their Python references are run from them side by side
    import copy

    from isptrack.body import SEGMENTS, Geometry
    from isptrack.locomotion import Locomotion
    from isptrack.sim.gait import Course
    from isptrack.sim.sensors import BodySim, DeviceParams, EmulatedIsp, random_mounts
    from isptrack.tracker import Tracker
    geom = Geometry.from_dimensions(1.91, {"hip_height": 1.0, "knee_height": 0.53, "foot_length": 0.29})
    from isptrack.sim.gait import ForwardJumps
    motion = (Course(hold_s=2.0, heading_deg=-70.0, geometry=geom, seed=3,
                     legs=(("straight", 2.0), ("stairs", 4, 0.15, 0.3), ("straight", 1.5))) if case == "stairs"
              else ForwardJumps(hold_s=2.0, heading_deg=115.0, geometry=geom, seed=4))
    mounts = random_mounts(3, 30.0, root="any")
    isps = [EmulatedIsp(motion, s, DeviceParams(dev=i, rate_hz=200.0), SensorParams(), seed=3, mounts=mounts)
            for i, s in enumerate(SEGMENTS)]
    sim = BodySim(isps)
    tr = Tracker(list(SEGMENTS), "zhu2004_robust", body=BodyModel(list(SEGMENTS), motion.geometry), rate_hz=200.0,
                 loop_hz=100.0, still_s=0.5, compiled=True)
    lo = tr.locomotion
    calls, updates = [], []
    real, real_update = lo.lock, lo.update

    def spy(R, p):
        calls.append((R.copy(), p.copy(), copy.deepcopy(lo.state)))
        return real(R, p)

    def spy_update(R, p, g, a, dt):
        updates.append((R.copy(), p.copy(), g.copy(), a.copy(), dt, copy.deepcopy(lo.state)))
        return real_update(R, p, g, a, dt)
    lo.lock, lo.update = spy, spy_update
    for k in range(1, int(motion.end_s * 100)):
        sim.step(k / 100.0)
        for i, e in enumerate(isps):
            if e.last_rows is not None and len(e.last_rows):
                tr.push(i, e.last_rows)
        tr.tick(int(round(k / 100.0 * 1e9)))
        if k == 190:
            tr.calibrate(None)
    pair = {c: Locomotion(tr.body, compiled=c) for c in (True, False)}
    assert pair[True].compiled and not pair[False].compiled
    downs = set()
    for R, p, g, acc, dt, state in updates:
        out = {}
        for c, loc in pair.items():
            loc.state = copy.deepcopy(state)
            out[c] = loc.update(R, p, g, acc, dt)
        a, b = pair[True].state, pair[False].state
        np.testing.assert_array_equal(out[True][1], out[False][1])             # contacts
        np.testing.assert_allclose(out[True][0], out[False][0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(out[True][2], out[False][2], rtol=0, atol=1e-12)
        for name in ("vel", "down_s", "still_s", "pin", "floor", "w", "corr", "sole_w", "hist"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(a.floors, b.floors, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(a.sc[[0, 1, 2, 6, 7]], b.sc[[0, 1, 2, 6, 7]])   # counts and flags
        np.testing.assert_allclose(a.sc, b.sc, rtol=0, atol=1e-12)
        downs.add(tuple(out[True][1].tolist()))
    if case == "stairs":                                # the stairs' floors learned, each foot down alone
        assert len(updates[-1][5].floors) >= 4 and {(True, False), (False, True), (True, True)} <= downs
    else:                                               # the flights: no foot down
        assert (False, False) in downs and updates[-1][5].flights >= 4
    locked = shifted = faded = 0
    for R, p, state in calls:
        out = {}
        for c, loc in pair.items():
            loc.state = copy.deepcopy(state)
            out[c] = loc.lock(R, p)
        a, b = out[True], out[False]
        assert (a is None) == (b is None)
        for name in ("lock_w", "lock_e"):
            np.testing.assert_array_equal(getattr(pair[True].state, name), getattr(pair[False].state, name))
        if a is None:
            continue
        locked += 1
        shifted += any(a[1])
        faded += bool(((state.lock_w > 0) & ~state.contact).any())
        np.testing.assert_allclose(a[0], b[0], rtol=0, atol=1e-12)   # numpy's 3x3 product: within ulps
        assert a[1] == b[1]
    assert locked > 300 and faded > 10, (locked, faded)
    if case == "stairs":
        assert shifted > 5, shifted            # straight legs short of their pins: the hips moved


def test_the_compiled_joint_statistics_equal_the_reference():
    # the functional calibration's online statistics (isptrack.functional.AxisStats), fed as the tracker
    # feeds them: the packs' orientations and their mounting rotations, some segments invalid at times
    from isptrack.body import SEGMENTS
    from isptrack.functional import AxisStats
    rng = np.random.default_rng(8)
    stats = {c: AxisStats(list(SEGMENTS), compiled=c) for c in (True, False)}
    assert stats[True].compiled and not stats[False].compiled
    mount = _rotations(rng, 15)
    for _ in range(300):
        R = rot.rotvec_to_matrix(rng.normal(0, 1.0, (15, 3)))
        valid = rng.random(15) > 0.1
        for s in stats.values():
            s.add_sensor(R, mount, 0.02, valid)
    a, b = stats[True], stats[False]
    for name in ("S", "m", "wj"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-12, err_msg=name)
    assert a.weight == b.weight and a.seconds == b.seconds and (a.wj < b.weight).any()   # some joint missed
    np.testing.assert_allclose([f.axis for f in a.fits()], [f.axis for f in b.fits()], atol=1e-9)


def test_the_compiled_centre_of_mass_equals_the_reference():
    from isptrack import rotations as rot
    from isptrack.body import SEGMENTS, BodyModel
    from isptrack.locomotion import Locomotion, centre_of_mass
    rng = np.random.default_rng(11)
    b = BodyModel(list(SEGMENTS), compiled=True)
    lo = Locomotion(b, compiled=True)
    assert lo.compiled
    for _ in range(20):
        R = rot.rotvec_to_matrix(rng.normal(0, 1.5, (len(SEGMENTS), 3)))
        p = rng.normal(0, 1.0, (len(SEGMENTS), 3))
        np.testing.assert_allclose(lo.com(R, p), centre_of_mass(R, p, lo.mass, lo.c_seg), atol=1e-12, rtol=0)
