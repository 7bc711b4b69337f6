"""The body through the room against the simulator's truth (isptrack/locomotion.py, isptrack/sim/gait.py):
every pack askew (the lower trunk's too), the subject facing anywhere, a body of its own dimensions,
realistic sensor errors. The figures are `python bench/bench_locomotion.py`'s; these bounds hold them
with a margin, and each fails when the feature is missing (a fixed root, no contacts, no floors)."""

import numpy as np
import pytest

from isptrack.body import BodyModel, Geometry
from isptrack.locomotion import Locomotion, centre_of_mass, com_points
from isptrack.sim.gait import Course, ForwardJumps, bspline
from isptrack.sim.locoscore import score
from isptrack.sim.motion import derivatives
from isptrack.sim.sensors import SensorParams, mounts
from isptrack.sim.session import run_body

GEOM = Geometry.from_dimensions(1.68, {"hip_height": 0.87, "knee_height": 0.47, "shoulder_width": 0.37,
                                       "foot_length": 0.25})


def run(motion, seed=2):
    # packs askew by 10-30 deg (not at any angle, run_body's default): these scores count every frame from
    # the N-pose on, and at any mounting the legs are turned about their long axes until the heading is
    # known (frames flagged 64, 2-3 s of motion), stepping where no foot stepped; the path from the
    # instant the heading is known, at any mounting, is bench/bench_mocap.py's
    return run_body(motion, motion.end_s, seed=seed, sensors=SensorParams(), mounts=mounts("askew", seed))


def test_the_simulated_feet_stand_still_in_stance_and_the_paths_are_smooth():
    m = Course(hold_s=2.0, heading_deg=200.0, geometry=GEOM,
               legs=(("straight", 2.0), ("turn", 90.0, 1.5), ("stairs", 3, 0.15, 0.3)))
    t = np.arange(0.0, m.end_s, 0.002)
    R, P = m.frames(t)
    c = m.contacts(t)
    for j, i in enumerate((11, 14)):
        toe = P[:, i] + R[:, i] @ GEOM.distal["foot_r"]
        v = np.linalg.norm(np.diff(toe, axis=0), axis=1) / 0.002
        assert v[c[1:, j] & c[:-1, j]].max() < 1e-3               # still on the floor
        assert v[~c[1:, j]].max() > 1.0                           # and swinging between
    assert m.floors(t[-1:])[0].tolist() == pytest.approx([0.45, 0.45])
    _, w, _, a = derivatives(m, t[::10], np.zeros((15, 3)))
    assert np.abs(a).max() < 100 and np.abs(w).max() < 15           # no impulses anywhere
    x = bspline(np.array([0.0, 1.0, 2.0]), 0.0, 1.0, np.array([1.0, 1.0, 1.0]))
    assert x == pytest.approx([1.0, 1.0, 1.0])


def test_a_walk_with_turns_ends_where_the_subject_is_with_the_feet_on_the_floor():
    m = Course(hold_s=2.0, heading_deg=137.0, geometry=GEOM, seed=2,
               legs=(("straight", 3.0), ("turn", 90.0, 1.5), ("straight", 3.0), ("turn", -120.0, 2.0),
                     ("straight", 2.0)))          # the bench walks the 21 m course
    r = run(m)
    s = score(r, m)
    assert s["path_m"] > 10
    assert s["final_horizontal_pct"] < 3.0          # measured 0.9-2.5 % (bench); a fixed root: ~100 %
    assert s["vertical_rms_m"] < 0.02
    assert s["contact_agreement"] > 0.975
    assert s["skating_max_m"] < 0.01               # the foot lock: 0.1 cm in the bench; 2-2.5 cm without it
    assert s["floors_learned"] == [0.0] and s["flights_detected"] == 0
    assert s["com_rel_rms_m"] < 0.01
    # the frame's contact flags alternate with the steps: each foot lifts and lands about 12 times
    lands = (np.diff(r.contact.astype(int), axis=0) == 1).sum(0)
    assert (lands >= 10).all(), lands
    assert ((r.contact_conf > 0) == r.contact).all()


def test_stairs_keep_each_floor():
    m = Course(hold_s=2.0, heading_deg=20.0, geometry=GEOM, seed=3,
               legs=(("straight", 2.0), ("stairs", 6, 0.15, 0.3), ("straight", 1.5)))
    s = score(run(m, 3), m)
    assert len(s["floors_learned"]) == 7 and s["floor_error_max_m"] < 0.025, s["floors_learned"]
    assert s["vertical_rms_m"] < 0.03


JUMPS = {4: 290.0, 6: 170.0}     # seed: facing


@pytest.fixture(scope="module", params=sorted(JUMPS))
def jumps(request):
    seed = request.param
    m = ForwardJumps(hold_s=2.0, heading_deg=JUMPS[seed], geometry=GEOM, seed=seed)
    return m, run(m, seed)


def test_every_jump_is_a_flight_and_the_landings_stay_on_the_floor(jumps):
    m, r = jumps
    s = score(r, m)
    assert s["flights_detected"] == s["flights_true"] == 6
    air = ~m.contacts(r.t).any(1)
    assert r.contact[air].any(1).mean() < 0.2                  # in the air, no foot down (but the edges)
    assert s["final_horizontal_pct"] < 8.0 and s["floors_learned"] == [0.0]   # 6.0 and 1.2 %; a fixed root 100
    assert s["vertical_rms_m"] < 0.03
    # the feet stay where they land: 0.4 and 0.2 cm. Seed 6 slid 7.4 cm when a landing waited for the
    # height gate (a too-high ballistic path: the still foot seen 7 cm above the floor)
    assert s["skating_max_m"] < 0.01


def test_the_flights_first_tick_moves_on_the_take_off_velocity():
    # the tick a foot lifts is the flight's first: the root moves on (it stood still for that tick, and
    # each landing came a tick's travel short: 1 cm a jump at 1 m/s)
    from isptrack.body import SEGMENTS, pose_orientations
    b = BodyModel(list(SEGMENTS), GEOM)
    pose = b.pose(pose_orientations(list(SEGMENTS)))
    lo = Locomotion(b)
    still, moving = np.array([0.1, 0.1]), np.array([0.2, 0.2])
    for _ in range(20):              # standing still on both feet
        lo.update(pose.R_world_seg, pose.p_prox, still, moving, 0.01)
    assert lo.state.contact.all()
    lo.state.vel[:] = (0.0, 1.0, 1.5)   # as the push off the pinned feet left it
    lo.state.n_hist = 0
    y0 = float(lo.state.root[1])
    lift = np.array([9.0, 9.0])      # both feet turning fast: lifted
    lo.update(pose.R_world_seg, pose.p_prox, lift, np.array([9.8, 9.8]), 0.01)
    assert not lo.state.contact.any() and lo.state.flights == 1
    assert lo.state.root[1] - y0 == pytest.approx(0.01)


def test_fixed_root_mode_reports_contacts_and_keeps_the_root():
    m = Course(hold_s=2.0, heading_deg=0.0, legs=(("straight", 3.0),))
    r = run_body(m, m.end_s, seed=1, tracker_kw=dict(locomotion="fixed"))
    assert np.allclose(r.P_est[:, 0], r.P_est[0, 0])
    assert (np.diff(r.contact.astype(int), axis=0) == 1).sum() >= 4


def test_centre_of_mass_of_the_npose_and_a_partial_body():
    body = BodyModel(geometry=GEOM)
    mass, c = com_points(body.segments, body.distal)
    assert mass.sum() == pytest.approx(1.0)
    R = np.repeat(np.eye(3)[None], 15, axis=0)
    pose = body.pose(R)
    com = centre_of_mass(R, pose.p_prox, mass, c)
    # standing: over the midline, a little above the hips (de Leva: about 0.55-0.57 of body height)
    assert abs(com[0]) < 1e-9 and 0.54 * 1.68 < com[2] < 0.60 * 1.68, com
    arm = BodyModel(["upper_trunk", "upper_arm_r", "lower_arm_r", "hand_r"], geometry=GEOM)
    lo = Locomotion(arm)
    assert not lo.has_feet and lo.mass.sum() == pytest.approx(1.0)


def test_feet_that_never_stand_still_keep_the_body_on_the_floor():
    # the old sinusoidal walk skates its feet (never still): no contact, so the root glides; it must not
    # fall through the floor or fly away
    from isptrack.sim.motion import make_motion
    m = make_motion("walk", hold_s=2.0, heading_deg=30.0, seed=1)
    r = run_body(m, 10.0, seed=1, sensors=SensorParams())
    z = r.P_est[:, 0, 2]
    assert 0.8 < z.min() and z.max() < 1.1, (z.min(), z.max())
    assert np.linalg.norm(r.P_est[-1, 0, :2] - r.P_est[0, 0, :2]) < 15.0
    assert r.tracker.locomotion_errors == 0


def test_c3d_carries_the_markers_through_the_room_and_the_gait_events(tmp_path):
    ezc3d = pytest.importorskip("ezc3d")
    from isptrack import messages as msg
    from service import export
    m = Course(hold_s=2.0, heading_deg=10.0, legs=(("straight", 3.0),))
    r = run_body(m, m.end_s, seed=1, record_every=2)
    b = r.body
    frames = []
    for k in range(len(r.t)):
        q = np.array([[1.0, 0, 0, 0]] * 15)
        frames.append(msg.frame_dict("s1", k, int(r.t[k] * 1e9), 0, list(b.segments), b.joints,
                                     [b.segments[i] for i in b.joint_parent], [b.segments[i] for i in b.joint_child],
                                     q, r.P_est[k], r.P_est[k], np.ones(15, bool), np.zeros(15, int),
                                     np.zeros(14), np.zeros((14, 3)), np.ones(14, bool), np.zeros(14, bool),
                                     r.contact[k], r.contact_conf[k], r.com[k]))
    export.to_c3d(frames, str(tmp_path / "walk.c3d"))
    c = ezc3d.c3d(str(tmp_path / "walk.c3d"))
    pts = c["data"]["points"]
    hip = c["parameters"]["POINT"]["LABELS"]["value"].index("HIP_CENTRE")
    assert np.linalg.norm(pts[:2, hip, -1] - pts[:2, hip, 0]) > 2500          # walked 3 m (mm)
    ev = c["parameters"]["EVENT"]
    labels, contexts = ev["LABELS"]["value"], ev["CONTEXTS"]["value"]
    want = export.gait_events(frames)
    assert len(labels) == len(want) >= 8
    assert sorted(zip(contexts, labels)) == sorted((s, lab) for _, s, lab in want)
    times = np.array(ev["TIMES"]["value"])                                    # (2, n): minutes, seconds
    got = np.sort(times[0] * 60 + times[1])
    np.testing.assert_allclose(got, np.sort([(t - frames[0]["t_ns"]) * 1e-9 for t, _, _ in want]), atol=1e-4)


def test_the_foot_lock_puts_each_foot_down_on_its_pin_and_keeps_the_legs_rigid():
    # both feet down, their pins 1-2 cm from where the kinematics put them (the drift of double stance):
    # the legs' IK puts each sole's centre on its pin, keeps the foot's orientation and every length
    from isptrack.body import SEGMENTS, pose_orientations
    b = BodyModel(list(SEGMENTS), GEOM)
    R = pose_orientations(list(SEGMENTS))
    rng = np.random.default_rng(5)
    for i in (b.index["shank_r"], b.index["shank_l"]):     # knees bent a little
        c, s_ = np.cos(0.3), np.sin(0.3)
        R[i] = R[i] @ np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]])
    pose = b.pose(R)
    lo = Locomotion(b)
    lo.state.contact[:] = True
    sole = lambda P, Rs, j, f: P[b.index[f]] + Rs[b.index[f]] @ np.array(lo._sole_l[j])   # noqa: E731
    for j, f in enumerate(("foot_r", "foot_l")):
        lo.state.pin[j] = sole(pose.p_prox, R, j, f) + rng.uniform(-0.02, 0.02, 3)
    R2, shift = lo.lock(pose.R_world_seg, pose.p_prox)
    assert shift == [0.0, 0.0, 0.0]                         # bent knees reach
    p2 = b.pose(R2)
    for j, f in enumerate(("foot_r", "foot_l")):
        assert np.linalg.norm(sole(p2.p_prox, R2, j, f) - lo.state.pin[j]) < 1e-6
        assert np.allclose(R2[b.index[f]], R[b.index[f]])
    legs = [b.index[s_] for s_ in ("thigh_r", "shank_r", "thigh_l", "shank_l")]
    for i in legs:
        assert np.allclose(R2[i].T @ R2[i], np.eye(3))
    for s_ in ("thigh_r", "thigh_l"):                      # the hips stay
        assert np.allclose(p2.p_prox[b.index[s_]], pose.p_prox[b.index[s_]])
    assert np.allclose(np.delete(R2, legs, 0), np.delete(R, legs, 0))             # nothing else turns
    lo.state.pin[0] += 0.5                                 # beyond lock_max_m: that foot is left alone
    R3, _ = lo.lock(pose.R_world_seg, pose.p_prox)
    assert np.allclose(R3[b.index["thigh_r"]], R[b.index["thigh_r"]])
    lo.state.contact[:] = False                          # lifted: the left foot's correction fades out
    moved = []                                           # over lock_release_s (0.1 s: ten 10 ms ticks)
    for _ in range(12):
        out = lo.lock(pose.R_world_seg, pose.p_prox)
        if out is None:
            break
        p3 = b.pose(out[0])
        moved.append(np.linalg.norm(sole(p3.p_prox, out[0], 1, "foot_l") - sole(pose.p_prox, R, 1, "foot_l")))
    assert out is None and 8 <= len(moved) <= 10
    assert np.all(np.diff(moved) < 0) and moved[0] < np.linalg.norm(lo.state.pin[1] - sole(pose.p_prox, R, 1, "foot_l"))


def test_the_smoother_flies_each_jump_on_its_ballistic_path_to_the_landing(jumps):
    # a recording's fixed-lag smoother (isptrack/smoothing.py): every flight revised, the root comes down
    # on the floor instead of stepping to it (vertical RMS 1.1 -> 0.3 and 0.2 cm), the landings no worse,
    # the feet still still; nothing moves before the first take-off
    from isptrack.sim.locoscore import smoothed
    m, r = jumps
    live = score(r, m)
    r2, sm = smoothed(r)
    s = score(r2, m)
    assert sm.revised == 6 and sm.unrevised == 0
    assert s["vertical_rms_m"] < 0.006 and s["vertical_rms_m"] < 0.5 * live["vertical_rms_m"]
    assert s["horizontal_rms_m"] < live["horizontal_rms_m"] + 0.005
    assert s["final_horizontal_pct"] < live["final_horizontal_pct"] + 0.2
    assert s["skating_max_m"] < 0.01
    first = np.argmax(~r.contact.any(1))
    assert np.array_equal(r2.P_est[:first], r.P_est[:first])
    d = r2.P_est - r.P_est                                   # one translation per frame, the same for all
    assert np.abs(d - d[:, :1]).max() < 1e-12 and np.abs(r2.com - r.com - d[:, 0]).max() < 1e-12


def test_the_smoother_holds_each_frame_its_lag_and_passes_long_flights_through():
    from isptrack.smoothing import RootSmoother, SmootherParams
    sm = RootSmoother(SmootherParams(lag_s=0.8))
    out = []
    # 1 s standing, 1 s "in the air" (longer than any jump: a glide, not ballistic), 1 s standing
    for k in range(300):
        t = k * 0.01
        down = not 1.0 <= t < 2.0
        o = sm.push(t, [0.0, t, 1.0], down, k)
        out.append(o)
    assert all(o is None for o in out[:80]) and out[80][0] == 0     # 0.8 s late, in order
    rest = sm.flush()
    got = [o for o in out if o is not None] + rest
    assert [k for k, _ in got] == list(range(300))
    assert sm.revised == 0 and sm.unrevised == 1
    assert all(c == [0.0, 0.0, 0.0] for _, c in got)


def test_the_smoother_revises_a_bounce_and_the_flight_after_it_without_a_step():
    # two hops with a 20 ms touch between them (too short to fit the landing's velocity: that flight passes
    # through), then a proper landing. Every frame comes out in order; the revised flight comes down on
    # the floor (the live path stepped to it at touch-down), and the corrected path never jumps
    from isptrack.smoothing import RootSmoother
    sm = RootSmoother()
    dt, out, live, flags = 0.01, [], [], []
    t, y, z, vz = 0.0, 0.0, 1.0, 0.0
    for down, dur in [(True, 0.5), (False, 0.3), (True, 0.02), (False, 0.3), (True, 1.5)]:
        if not down:
            vz = 0.5 * 9.80665 * dur * 0.9          # a take-off 10 % slow: the path stays low, then steps up
        for _ in range(int(round(dur / dt))):
            t += dt
            y += 1.0 * dt
            if down:
                z = 1.0
            else:
                vz -= 9.80665 * dt
                z += vz * dt                       # below the landing height by touch-down
            o = sm.push(t, [0.0, y, z], down, len(live))
            live.append((y, z))
            flags.append(down)
            if o:
                out.append(o)
    out += sm.flush()
    assert [key for key, _ in out] == list(range(len(live)))
    assert sm.revised == 1 and sm.unrevised == 1
    p = np.array(live) + np.array([c[1:] for _, c in out])           # (y, z) as published
    step = np.abs(np.diff(p, axis=0))
    lands = np.flatnonzero(~np.array(flags[:-1]) & np.array(flags[1:]))     # the frame before each touch-down
    live_step = np.diff(np.array(live)[:, 1])
    assert live_step[lands[-1]] > 0.03                       # live: the revised flight's landing steps up
    assert step[lands[-1], 1] < 0.015                        # published: it comes down onto the floor
    assert step[:, 0].max() < 0.0101 and step[lands[-1] - 5:, 1].max() < 0.02


def test_the_acceleration_aid_levels_the_segments_in_a_walk_and_stays_out_when_the_feet_slide():
    # body.accel_aid: the body's horizontal acceleration from the root's path (turns, speeding up), which
    # the accelerometers' low-pass takes for tilt, is taken out of every accelerometer. On a walk with turns
    # (sensor errors, magnetometers calibrated as a user does) the segments' orientations come out better;
    # where the feet are seldom still (the old sinusoidal walk slides them) the path is no measurement and
    # the aid stays out
    from isptrack.sim.motion import make_motion
    m = Course(hold_s=2.0, heading_deg=75.0, geometry=GEOM, seed=5,
               legs=(("straight", 2.0), ("turn", 90.0, 1.5), ("straight", 2.0), ("turn", -90.0, 1.5)))
    runs = [run_body(m, m.end_s, seed=5, sensors=SensorParams(), mag_calibrated=True,
                     tracker_kw={"accel_aid": aid}) for aid in (False, True)]
    off, on = (r.summary(4.0) for r in runs)
    assert on["orientation_rms_deg"] < 0.8 * off["orientation_rms_deg"], (off, on)
    assert on["joint_rms_deg"] < off["joint_rms_deg"] + 0.05
    assert runs[1].tracker.accel_aid_status()["weight"] == 1.0 and runs[0].tracker.accel_aid_status() is None
    slide = make_motion("walk", hold_s=2.0, heading_deg=30.0, seed=1)
    r = run_body(slide, 10.0, seed=1, tracker_kw={"accel_aid": True})
    assert r.tracker.accel_aid_status()["weight"] == 0.0


def test_a_foot_still_away_from_every_floor_lands_only_if_the_kinematics_see_it_stopped():
    # a stair: a foot whose pack is still 15 cm above every known floor is down after new_floor_s, but only
    # when its sole is as still in the kinematics (a swing foot, whose pack may read still for a moment,
    # moves at metres a second)
    from isptrack.body import SEGMENTS, pose_orientations
    b = BodyModel(list(SEGMENTS), GEOM)
    R = pose_orientations(list(SEGMENTS))
    pose = b.pose(R)
    still, acc0 = np.array([0.1, 0.1]), np.array([0.2, 0.2])
    for moving in (True, False):
        lo = Locomotion(b)
        for _ in range(10):
            lo.update(pose.R_world_seg, pose.p_prox, still, acc0, 0.01)   # both feet down on floor 0
        lift = np.array([0.1, 9.0])                                       # the left foot swings up...
        P = pose.p_prox.copy()
        fi = [b.index[s] for s in ("thigh_l", "shank_l", "foot_l")]
        for k in range(12):
            if k:               # lifted where it stood, then up a step
                P[fi] = pose.p_prox[fi] + [0.0, 0.0, 0.15]
            if moving:          # ... and its sole moves on at 1 m/s while its pack reads still
                P[fi] += [0.0, 0.01 * k, 0.0]
            g = lift if k < 3 else still
            lo.update(pose.R_world_seg, P, g, acc0, 0.01)
        assert lo.state.contact[1] == (not moving)
        if not moving:
            assert lo.state.floors[-1] == pytest.approx(0.15, abs=1e-6)
