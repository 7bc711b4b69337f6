"""isptrackd: serial ports -> fusion loop -> zenoh.

Threads: the I/O thread (service.ports) reads and timestamps; the main thread runs the fixed-rate loop
(absolute deadlines) and publishes; zenoh's own threads answer queries from snapshots the loop keeps.
The loop never waits on I/O: it drains what the I/O thread buffered and moves on.
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import os
import queue
import signal
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import zenoh

import isptrack
from isptrack import config as cfgmod
from isptrack import kernels, recording
from isptrack import messages as msg
from isptrack.align import AutoDelay, AutoDelayParams
from isptrack.body import CalibrationError, MountCalibration
from isptrack.functional import ADVICE, HINGES, JOINTS
from isptrack.protocol import REFERENCE_LSB
from isptrack.smoothing import FrameSmoother, SmootherParams, lag_problem
from isptrack.tracker import Tracker
from service import realtime, sensorcal, systemd
from service.fsutil import atomic_write_text
from service.health import LoopStats, StealMeter
from service.health import health as health_report
from service.ioproc import IoProcess
from service.ports import PortManager
from service.recorder import Recorder
from service.replay import ReplayError, ReplayFeeder
from service.zapi import ZenohApi
from service.zsession import listen_endpoints, make_config

log = logging.getLogger("isptrackd")
READER_STALL_S = 5.0      # a reader that shows no progress this long has stalled (health; the watchdog)


def state_dir() -> Path:
    return Path(os.environ.get("STATE_DIRECTORY", ".").split(":")[0])


CLOCKS_FILE = "clocks.json"    # the packs' clock drifts, kept for the next start (docs/daemon.md)
CLOCKS_MAX_AGE_S = 86400.0     # older than this, a crystal's drift (temperature) is not trusted
CLOCKS_EVERY_S = 30.0


class Daemon:
    def __init__(self, cfg: cfgmod.Config, source: str = "", replay: str | None = None, fast: bool = False,
                 frames_out: str | None = None, smooth_s: float | None = None, reader=None):
        self.cfg = cfg
        self.source = source
        self.subject = cfg.subject
        self.stop_event = threading.Event()
        self.stop_requested = False       # request_stop: a flag, so that a signal handler takes no lock
        self.stop_signal: int | None = None
        self.state = "starting"
        self.t_start = time.monotonic()
        segs = cfg.segments()
        self.segments = segs
        self.seg_index = {s: i for i, s in enumerate(segs)}
        self.cal_path = Path(cfg.calibration.file)
        if not self.cal_path.is_absolute():
            self.cal_path = state_dir() / self.cal_path
        self.replay_path = replay
        self._refuse_plain_network(source)
        self.realtime, self.realtime_reason = False, "not started"     # the loop's scheduling (health)
        cal = self._load_calibration() if replay is None else None
        self.tracker = Tracker.from_config(cfg, calibration=cal, gyr_range_rps=self._gyr_ranges())
        # contacts and the centre of mass always; the root moves with the contacts unless it is held (or
        # pinned at a foot: body.root)
        anchor = cfg.body.anchor
        self.root_mode = anchor if anchor != "contacts" or self.tracker.body.pin is None else "fixed"
        self.functional_proc: dict | None = None     # procedure=functional while it runs
        self._fn_saved = time.monotonic()
        self.calstore = sensorcal.Store(state_dir() / "sensors")
        if cfg.loop.io_in_process and replay is None:
            self.ports = IoProcess(cfg.isp, segs, cfg.loop.io_period_s, calstore=self.calstore,
                                   spare=cfg.loop.io_spare)
        else:
            self.ports = PortManager(cfg.isp, io_period_s=cfg.loop.io_period_s, calstore=self.calstore,
                                     segments=segs)
        self.ports.rt_priority = cfg.loop.realtime_priority if replay is None else 0
        self.procedure: sensorcal.Procedure | None = None
        self.replay = ReplayFeeder(replay, self.ports, fast, reader=reader) if replay else None
        if self.replay is not None and self.replay.header.get("mount_calibration"):
            self.tracker.set_calibration(MountCalibration.from_dict(self.replay.header["mount_calibration"]))
        self.frames_out = open(frames_out, "wb", buffering=1 << 20) if frames_out else None   # many small writes
        # a replay's fixed-lag smoother of the root's flights (isptrack.smoothing): frames lag_s late
        if smooth_s is not None and replay is None:
            raise ValueError("the smoother is for recordings: --smooth needs --replay")
        self.smoother = FrameSmoother(SmootherParams(lag_s=smooth_s)) if smooth_s is not None else None
        self.recorder_lock = threading.Lock()
        if cfg.record.enabled and replay is None:
            rec = self.new_recorder()
            try:
                rec.open()
                self.ports.set_recorder(rec)
            except OSError as e:          # the service runs on; recording can be started later
                log.error("cannot record: %s", e)
        if cfg.publish.raw and replay is None:
            self.ports.set_raw_tap(deque(maxlen=200_000))
        self.clocks_path = state_dir() / CLOCKS_FILE
        if replay is None:
            self.ports.carry_in(self._load_clocks())
        self._clocks_saved = time.monotonic()
        self.loop_stats = LoopStats()
        self.steal = StealMeter()                      # the hypervisor's share of this machine (health)
        self.auto_delay: AutoDelay | None = None       # loop.delay_ms = "auto" (set by run_loop)
        self.delay_ns = int(self._fixed_delay_ms() * 1e6)
        self.calib_requests: queue.Queue = queue.Queue()   # of zapi.CalibrationRequest, run by the loop
        self._procedure_lock = threading.Lock()
        self.last_calibration: dict = ({"state": "loaded", "file": str(self.cal_path)} if cal else
                                       {"state": "none"})
        self.health_snapshot: dict = {}
        self.gc_frozen = 0                  # objects frozen out of the collector once the loop starts
        self.health_file = os.environ.get("ISPTRACK_HEALTH_FILE") or None
        body = self.tracker.body
        self.frame_static = dict(segments=segs, joints=body.joints,
                                 parent=[segs[i] for i in body.joint_parent],
                                 child=[segs[i] for i in body.joint_child])
        self.session: zenoh.Session | None = None
        self.api: ZenohApi | None = None
        self.last_sensor_calibration: dict | None = None

    def _gyr_ranges(self) -> np.ndarray:
        """Each segment's gyro range, rad/s: 32767 counts of its configured (or the reference) sensitivity."""
        lsb = {i.segment: (i.gyr_lsb or REFERENCE_LSB[1]) for i in self.cfg.isp}
        return np.array([32767 * lsb[s] for s in self.segments])

    def new_recorder(self) -> Recorder:
        rec_dir = Path(self.cfg.record.dir)
        if not rec_dir.is_absolute():
            rec_dir = state_dir() / rec_dir
        r = self.cfg.record
        return Recorder(rec_dir, self.record_header, int(r.max_mb * 1e6), r.max_s,
                        min_free_bytes=int(r.min_free_mb * 1e6), fsync_s=r.fsync_s)

    def record_header(self) -> dict:
        tr = self.tracker
        sensors = {d.segment: d.cal.to_dict() for d in self.ports.status() if d.cal is not None}
        return recording.header(self.cfg.model_dump(), tr.calibration.to_dict() if tr.calibrated else None,
                                sensors, time.time_ns() - time.monotonic_ns(), time.monotonic_ns())

    # --- calibration persistence
    def _load_calibration(self) -> MountCalibration | None:
        try:
            data = json.loads(self.cal_path.read_text())
            cal = MountCalibration.from_dict(data)
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError) as e:
            log.warning("ignoring the calibration file %s: %s", self.cal_path, e)
            return None
        if cal.segments != self.segments:
            log.warning("calibration %s is for segments %s, not the configured ones: ignored", self.cal_path,
                        cal.segments)
            return None
        log.info("loaded calibration from %s", self.cal_path)
        return cal

    def _load_clocks(self) -> dict:
        """The drifts the last run fitted, by segment (serial, (slope, span s)), when they are fresh; a pack
        whose INFO names another serial drops its entry (PortManager.carry_in)."""
        try:
            data = json.loads(self.clocks_path.read_text())
            if time.time() - float(data["saved_wall"]) > CLOCKS_MAX_AGE_S:
                log.info("clock drifts in %s are over %.0f h old: not used", self.clocks_path,
                         CLOCKS_MAX_AGE_S / 3600)
                return {}
            out = {str(seg): (str(v["serial"]), (float(v["slope"]), float(v["span_s"])))
                   for seg, v in data["packs"].items() if seg in self.seg_index}
        except FileNotFoundError:
            return {}
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            log.warning("ignoring %s: %s", self.clocks_path, e)
            return {}
        log.info("clock drifts of %d packs carried from the last run (%s)", len(out), self.clocks_path)
        return out

    def _clocks_snapshot(self) -> dict:
        packs = {d.segment: {"serial": d.serial, "slope": d.clock_carry[0], "span_s": d.clock_carry[1]}
                 for d in self.ports.status() if d.clock_carry is not None and d.serial}
        return {"saved_wall": time.time(), "packs": packs}

    def _save_clocks(self, snap: dict) -> None:
        """Write the drifts (a :meth:`_clocks_snapshot`); never raises (a full disk loses only this)."""
        if not snap["packs"]:
            return
        try:
            atomic_write_text(self.clocks_path, json.dumps(snap, indent=1))
        except OSError as e:
            log.warning("cannot keep the clock drifts in %s: %s", self.clocks_path, e)

    def _save_calibration(self, cal: MountCalibration) -> str | None:
        if self.replay is not None:
            return "not saved: replaying a recording"
        try:
            self.cal_path.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.cal_path, json.dumps(cal.to_dict(), indent=1))
            return None
        except OSError as e:
            log.error("cannot save calibration to %s: %s", self.cal_path, e)
            return str(e)

    # --- zenoh
    def _refuse_plain_network(self, source: str) -> None:
        """The endpoints of ``zenoh.config_file`` that listen on plain TCP/UDP beyond this machine, unless
        ``zenoh.allow_plain_network``: a ConfigError naming the key (``zenoh.listen``'s own are the
        configuration's validation's)."""
        z = self.cfg.zenoh
        if not z.config_file or z.allow_plain_network:
            return
        try:
            bad = cfgmod.plain_network_endpoints(listen_endpoints(self._zenoh_config()))
        except zenoh.ZError:
            return                      # a file zenoh cannot read: its own error when the session opens
        if bad:
            raise cfgmod.ConfigError([("zenoh.config_file", f"{z.config_file} listens on {', '.join(bad)}: plain "
                                       "TCP/UDP beyond this machine (anyone on the network reads and publishes "
                                       "body/**); use TLS, or set zenoh.allow_plain_network = true on a "
                                       "trusted network")], source)

    def _zenoh_config(self) -> zenoh.Config:
        z = self.cfg.zenoh
        return make_config(z.mode, z.listen, z.connect, z.config_file, z.multicast_scouting, z.shared_memory,
                           listen_exact=True)

    def start_procedure(self, proc: str, isp: str) -> dict:
        """Start a sensor calibration procedure (raises ValueError with the reason). Zenoh's threads call
        this: the check that none runs and the start are one step under a lock."""
        with self._procedure_lock:
            return self._start_procedure(proc, isp)

    def _start_procedure(self, proc: str, isp: str) -> dict:
        if self.state == "stopping":
            raise ValueError("the daemon is stopping")
        if self.procedure is not None and self.procedure.is_alive():
            raise ValueError(f"a {self.procedure.procedure} calibration is running: wait for it to finish")
        devs = {d.segment: d for d in self.ports.status()}
        names = list(devs) if isp in ("", "all") else isp.split(",")
        unknown = [n for n in names if n not in devs]
        if unknown:
            raise ValueError(f"no ISP on segment(s) {unknown}; configured: {', '.join(devs)}")
        silent = [n for n in names if not devs[n].samples]
        if silent:
            raise ValueError(f"ISP missing: {', '.join(silent)} sent no samples yet")

        def publish(obj):
            try:
                self.api.progress(obj)
            except Exception as e:  # a lost progress message must not stop the procedure
                log.warning("progress publish failed: %s", e)
            if obj.get("state") in ("done", "failed"):
                self.last_sensor_calibration = obj
        self.procedure = sensorcal.Procedure(proc, self.ports, names, self.calstore, publish,
                                             {n: devs[n].rate_hz or 100.0 for n in names})
        self.procedure.start()
        log.info("%s calibration started for %s", proc, ", ".join(names))
        return {"ok": True, "started": proc, "isp": names,
                "progress": msg.key(self.subject, "calibration", "progress")}

    # --- calibration in the loop thread
    def _calibrate(self, heading_rad=None, pose: str = "npose") -> dict:
        try:
            cal = self.tracker.calibrate(heading_rad, pose)
        except CalibrationError as e:
            return {"ok": False, "error": str(e)}
        err = self._save_calibration(cal)
        res = {"ok": True, "heading_deg": float(np.degrees(cal.heading_rad)),
               "spread_deg": cal.residual_deg, "file": str(self.cal_path), "saved": err is None,
               "t_wall_ns": time.time_ns()}
        if err:
            res["save_error"] = err
        self.last_calibration = {"state": "calibrated", **res}
        res["pose"] = pose
        log.info("%s calibration done (heading %.1f deg)", pose, res["heading_deg"])
        return res

    # --- functional calibration (procedure=functional), in the loop thread
    def _start_functional(self, heading_rad=None) -> dict:
        """The N-pose now, then movement until every hinge present (knees, elbows) has flexed enough or the
        timeout; progress on calibration/progress twice a second."""
        present = [j for j in HINGES if j in self.tracker.hinges.joints]
        if not present:
            return {"ok": False, "error": "no hinge joint (knee or elbow) has ISPs on both its segments"}
        res = self._calibrate(heading_rad, "npose")
        if not res.get("ok"):
            return res
        self.functional_proc = {"t0": time.monotonic(), "next": 0.0, "hinges": present}
        log.info("functional calibration started: %s", ", ".join(present))
        return {"ok": True, "started": "functional", "npose": res, "hinges": present,
                "steps": ["walk a few steps", "squat once", "bend both elbows a few times"],
                "timeout_s": self.cfg.calibration.functional_timeout_s,
                "progress": msg.key(self.subject, "calibration", "progress")}

    def _functional_step(self) -> None:
        fp = self.functional_proc
        el = time.monotonic() - fp["t0"]
        if el < fp["next"] and self.state != "stopping":
            return
        fp["next"] = el + 0.5
        tr = self.tracker
        full = tr.hinges.params.full_excitation
        fits = {(f.joint, f.segment): f for f in tr.hinges.fits()}
        joints = {}
        for j in fp["hinges"]:
            f = fits.get((j, JOINTS[j][0]))
            p = 0.0 if f is None or not f.usable else min(1.0, f.excitation / full)
            joints[j] = {"progress": round(p, 3), "hint": "ok" if p >= 1 else ADVICE[j]}
        done = all(x["progress"] >= 1.0 for x in joints.values())
        timeout = el >= self.cfg.calibration.functional_timeout_s
        if not (done or timeout):
            self.api.progress({"v": 1, "procedure": "functional", "state": "running", "elapsed_s": round(el, 1),
                            "joints": joints})
            return
        self.functional_proc = None
        result = tr.refine(accept=done)
        if done and result is not None and result.ok:
            err = self._save_calibration(tr.calibration)
            self._fn_saved = time.monotonic()
            out = {"v": 1, "procedure": "functional", "state": "done", "ok": True, "joints": joints,
                   "saved": err is None, "file": str(self.cal_path), **self.functional_summary()}
            self.last_calibration = {**self.last_calibration, "state": "calibrated", "procedure": "functional",
                                     "functional": self.functional_summary()}
        else:
            missing = [f"{j}: {ADVICE[j]}" for j, x in joints.items() if x["progress"] < 1.0]
            out = {"v": 1, "procedure": "functional", "state": "failed", "ok": False, "joints": joints,
                   "error": "the movement did not excite every joint axis within "
                            f"{self.cfg.calibration.functional_timeout_s:g} s: " + "; ".join(missing)}
        log.info("functional calibration %s", out["state"] if out["ok"] else out["error"])
        self.api.progress(out)

    def functional_summary(self) -> dict:
        tr = self.tracker
        cal = tr.calibration
        r = tr.functional_result
        return {"mode": tr.functional, "heading": tr.heading_state(),
                "heading_deg": round(float(np.degrees(cal.heading_rad)), 3),
                "heading_correction_deg": (round(float(np.degrees(cal.npose_heading_rad - cal.heading_rad)), 3)
                                           if cal.npose_heading_rad is not None else 0.0),
                "confidence": {s: round(float(c), 3) for s, c in zip(tr.segments, cal.confidence)},
                "missing": r.missing if r is not None else []}

    def _write_health_file(self, health: dict) -> None:
        """The state for a container's HEALTHCHECK, whatever the network configuration (TLS, loopback):
        ``ISPTRACK_HEALTH_FILE``, replaced atomically every status period (deploy/docker/healthcheck.sh)."""
        try:
            tmp = f"{self.health_file}.tmp"
            with open(tmp, "w") as f:
                json.dump({"state": health["state"], "reasons": health.get("reasons", []),
                           "t_wall_ns": time.time_ns()}, f)
            os.replace(tmp, self.health_file)
        except OSError as e:
            log.debug("health file: %s", e)

    def _fixed_delay_ms(self) -> float:
        """The delay when it is not automatic; replay runs an automatic one at its start value, so that
        it stays exact whatever the machine measures."""
        d = self.cfg.loop.delay_ms
        return self.cfg.loop.delay_max_ms if d == "auto" else float(d)

    def health(self, res=None) -> dict:
        return health_report(self, res)

    def _set_realtime(self) -> None:
        """The loop's thread under SCHED_FIFO at ``loop.realtime_priority`` (service/realtime.py; the
        reading and publishing threads set themselves); where not permitted, health says why."""
        prio = self.cfg.loop.realtime_priority
        self.realtime_reason = realtime.set_fifo(prio)
        self.realtime = self.realtime_reason is None
        if self.realtime:
            log.info("the loop runs under SCHED_FIFO at priority %d", prio)
        elif prio > 0:
            log.info("real-time priority %d for the loop %s", prio, self.realtime_reason)

    def run_loop(self) -> None:
        cfg = self.cfg
        if self.replay is None:
            self._set_realtime()
        period = int(round(1e9 / cfg.loop.rate_hz))
        mx = cfg.loop.delay_max_ms
        auto = self.auto_delay = (AutoDelay(period, AutoDelayParams(max_ms=mx, start_ms=mx))
                                  if cfg.loop.delay_ms == "auto" and self.replay is None else None)
        delay = self.delay_ns = auto.delay_ns if auto is not None else int(self._fixed_delay_ms() * 1e6)
        # the reader's hand-over on top of the arrival delays its aligners measure: the I/O process sends
        # a cycle's samples once it has read them all
        extra_ms = 1.0 if isinstance(self.ports, IoProcess) else 0.0
        status_every = max(1, int(round(cfg.loop.rate_hz / cfg.publish.status_hz)))
        raw_every = max(1, int(round(cfg.loop.rate_hz / cfg.publish.raw_hz))) if self.api.pub_raw else 0
        wd = systemd.watchdog_interval_s()
        next_wd = 0.0
        auto_cal = cfg.calibration.on_start and not self.tracker.calibrated
        auto_every = max(1, int(round(cfg.loop.rate_hz / 2)))      # try twice a second (in ticks: replayable)
        ls = self.loop_stats
        rp = self.replay
        store = self.ports.store                        # its segments in the tracker's order
        # monotonic -> wall clock, fixed at start (the frame's wall time is that of its sample instant)
        if rp is None:
            t0 = time.monotonic_ns()
            wall_off = time.time_ns() - time.monotonic_ns()
        else:
            t0, wall_off = rp.t0 + period, rp.wall_off
        real0 = time.monotonic_ns()
        next_status = 0.0
        k = 0
        while not self.stop_requested and not self.stop_event.is_set():
            deadline = t0 + k * period
            if rp is not None:
                if not rp.fast:
                    wait = (real0 + (deadline - t0) - time.monotonic_ns()) / 1e9
                    if wait > 0 and self.stop_event.wait(wait):
                        break
                rp.feed(deadline, self.tracker.push_many)     # the batch path: into the tracker, as drained
                if rp.done and len(store) == 0 and self.tracker.pending() == 0:
                    break
            else:
                wait = (deadline - time.monotonic_ns()) / 1e9
                if wait > 0 and self.stop_event.wait(wait):
                    break
            start = time.monotonic_ns()
            if rp is None:                              # (a replay has no reading thread to hold back)
                self.ports.tick_begins()
            if rp is None or not rp.batch:              # (a batch replay fed the tracker itself, above)
                store.drain_into(self.tracker.push_many)
            if auto is not None:
                delay = self.delay_ns = auto.step()
            t_inst = deadline - delay
            res = self.tracker.tick(t_inst)
            try:
                data = self.api.publish(res, t_inst + wall_off)
                if self.frames_out is not None:
                    self.frames_out.write(data)
            except Exception as e:  # zenoh refusing a put must not stop the loop
                log.warning("publish failed: %s", e)
            if self.state == "starting" and res.valid.all():
                self.state = "running"
                log.info("all %d ISPs streaming: running", len(self.segments))
            try_auto = auto_cal and k >= 2 * auto_every and k % auto_every == 0
            self._handle_calibration(res, try_auto)
            if try_auto:
                auto_cal = not self.tracker.calibrated
            if raw_every and k % raw_every == 0:
                try:
                    self.api.publish_raw()
                except Exception as e:
                    log.warning("raw publish failed: %s", e)
            # a fast replay reports at the status rate of the wall clock, not of the recording (a report
            # costs about 0.8 ms: a second of recording is a fortieth of a second there)
            if k % status_every == 0 and (rp is None or not rp.fast or time.monotonic() >= next_status):
                next_status = time.monotonic() + 1.0 / cfg.publish.status_hz
                health = self.health(res)
                if auto is not None:       # from the arrivals this report shows (read once: they move)
                    auto.set_target([x["arrival_ms_p999"] for x in health["isp"]], extra_ms)
                    health["loop"]["delay_target_ms"] = round(auto.target_ns / 1e6, 3)
                self.health_snapshot = health
                if self.health_file:
                    self._write_health_file(health)
                try:
                    self.api.status(health, time.time_ns())
                except Exception as e:
                    log.warning("status publish failed: %s", e)
                systemd.notify(f"STATUS={health['state']}: {sum(x['valid'] for x in health['isp'])}/"
                               f"{len(health['isp'])} ISPs, loop {health['loop']['measured_hz']:.0f} Hz")
            if rp is None and time.monotonic() - self._clocks_saved > CLOCKS_EVERY_S:
                self._clocks_saved = time.monotonic()   # written by a thread: the loop never waits for a disk
                threading.Thread(target=self._save_clocks, args=(self._clocks_snapshot(),), name="isptrack-clocks",
                                 daemon=True).start()
            end = time.monotonic_ns()
            if rp is None:
                self.ports.tick_ends()
            ls.late_us.append((start - deadline) / 1e3)
            ls.work_us.append((end - start) / 1e3)
            ls.ticks += 1
            ls.t_first = ls.t_first or start
            ls.t_last = start
            # the watchdog proves that the loop and the reader run: a stalled reader gets no ping, and
            # systemd restarts the service (health says "degraded: reader stalled" meanwhile)
            if wd and time.monotonic() >= next_wd and (rp is not None or self.ports.progress_age_s() < READER_STALL_S):
                systemd.notify("WATCHDOG=1")
                next_wd = time.monotonic() + wd
            k += 1
            if rp is None and end > t0 + k * period:      # overrun: stay on the grid, skip the missed slots
                ls.overruns += 1
                k_new = (end - t0) // period + 1
                ls.skipped += int(k_new - k)
                k = int(k_new)
            self.ports.next_tick_ns = t0 + k * period     # the I/O thread starts no read just before it

    def _handle_calibration(self, res, auto: bool) -> None:
        q = self.calib_requests
        while q.queue:                   # a peek without the lock (get_nowait's Empty costs 1 us a tick)
            try:
                req = q.get_nowait()
            except queue.Empty:
                break
            if not req.claim():          # its query timed out and was answered: it must not run late
                continue
            h, pose = req.heading_rad, req.pose
            req.finish(self._start_functional(h) if pose == "functional" else self._calibrate(h, pose))
        if self.functional_proc is not None:
            self._functional_step()
        elif (self.tracker.calibration.functional is not None and self.tracker.calibrated and
              time.monotonic() - self._fn_saved > 30.0 and self.replay is None):
            self._fn_saved = time.monotonic()          # the online refinement, persisted every 30 s
            if self._save_calibration(self.tracker.calibration) is None:
                self.last_calibration["functional"] = self.functional_summary()
        if auto and res.valid.all() and self.tracker.window.full():
            self._calibrate()      # refused quietly while the subject is not still; retried later

    def request_stop(self, signum: int | None = None) -> None:
        """Stop the loop within a tick. Safe in a signal handler: it takes no lock. (The handler runs in
        the main thread between two bytecodes, maybe while that thread holds the stop Event's own lock on
        its way into the loop's wait; setting the Event there blocked the daemon for good on SIGTERM.)"""
        self.stop_signal = signum
        self.stop_requested = True

    def _flush_smoother(self) -> None:
        """The frames a replay's smoother still holds (the recording's last lag_s), published and written."""
        if self.smoother is None:
            return
        try:
            for fr in self.smoother.flush():
                data = self.api.send_frame(fr)
                if self.frames_out is not None:
                    self.frames_out.write(data)
            st = self.smoother.status()
            log.info("smoother: %d flights revised, %d passed through, landings moved up to %.3f m",
                     st["revised"], st["unrevised"], st["shift_max_m"])
        except Exception as e:  # the frames written so far stay
            log.warning("smoother flush failed: %s", e)

    def run(self) -> int:
        t = time.monotonic()
        self.tracker.warm_up()          # the compiled kernels, before READY and the watchdog
        k = kernels.status()
        log.info("fusion kernels: %s (%.1f s)", kernels.describe(k), time.monotonic() - t)
        with zenoh.open(self._zenoh_config()) as s:
            self.session = s
            self.api = ZenohApi(self, s)
            try:
                if self.replay is None:
                    self.ports.start()
                systemd.notify("READY=1")
                # everything made so far (modules, kernels, sessions) leaves the collector's generations:
                # its full collections then walk only what the loop makes, and pause the loop less (a fast
                # replay, which no pause delays, freezes without the collection first: 7 ms of its start)
                if self.replay is None or not self.replay.fast:
                    gc.collect()
                gc.freeze()
                # counted once: gc.get_freeze_count() walks the frozen objects (4 ms for ~300,000), too long
                # for the loop's thread to do at every health report
                self.gc_frozen = gc.get_freeze_count()
                log.info("isptrackd %s: subject %r, %d ISPs, loop %.0f Hz, zenoh %s %s", isptrack.__version__,
                         self.subject, len(self.segments), self.cfg.loop.rate_hz, self.cfg.zenoh.mode,
                         self.cfg.zenoh.listen)
                self.run_loop()
            finally:
                self.stop_event.set()
                if self.stop_signal is not None:
                    log.info("signal %d: stopping", self.stop_signal)
                self.state = "stopping"
                systemd.notify("STOPPING=1")
                if self.replay is None:
                    self._save_clocks(self._clocks_snapshot())
                self.ports.stop()
                if self.ports.recorder is not None:
                    self.ports.recorder.close()
                self._flush_smoother()
                if self.frames_out is not None:
                    self.frames_out.close()
                if self.replay is not None:
                    log.info("replayed %d samples", self.replay.samples)
                    if self.replay.bad_records:
                        log.warning("%d records of the recording could not be used (a damaged file): skipped",
                                    self.replay.bad_records)
                    self.replay.close()
                if self.procedure is not None:
                    self.procedure.stop_event.set()
                    self.procedure.join(2.0)
                self.api.close()
        log.info("stopped")
        return 0


def main(argv: list[str] | None = None, reader=None) -> int:
    """``isptrackd`` (its entry point is service.isptrackd, which may hand over a fast replay's ``reader``
    process, started before these imports)."""
    ap = argparse.ArgumentParser(prog="isptrackd", description="isptrack motion-capture daemon")
    ap.add_argument("--config", default=None,
                    help="configuration file (default: the embedded one, simulated ISPs)")
    ap.add_argument("--check-config", metavar="FILE", default=None,
                    help="validate FILE, print it (or its errors) and exit")
    ap.add_argument("--log-level", default=os.environ.get("ISPTRACK_LOG", "INFO"))
    ap.add_argument("--replay", metavar="FILE", default=None,
                    help="run the pipeline on a raw recording instead of the ports (its own configuration "
                         "unless --config is given), publishing as live")
    ap.add_argument("--fast", action="store_true", help="with --replay: as fast as possible, not in real time")
    ap.add_argument("--frames-out", metavar="FILE", default=None, help="also write every frame (msgpack) here")
    ap.add_argument("--smooth", metavar="S", type=float, nargs="?", const=1.0, default=None,
                    help="with --replay: revise the root's flights with a fixed-lag smoother holding each frame "
                         "S s (default 1) for what follows it (docs/recording.md)")
    args = ap.parse_args(argv)
    if args.smooth is not None and not args.replay:
        ap.error("--smooth is for recordings: it needs --replay")
    if args.smooth is not None and lag_problem(args.smooth):
        ap.error(f"--smooth: {lag_problem(args.smooth)}")
    systemd.setup_logging(args.log_level)
    if args.check_config:
        try:
            cfg = cfgmod.load(args.check_config)
        except cfgmod.ConfigError as e:
            print(e, file=sys.stderr)
            return cfgmod.EX_CONFIG
        print(json.dumps(cfg.model_dump(), indent=2))
        return 0
    path = args.config or str(cfgmod.default_path())
    try:
        if args.replay and not args.config:
            with open(args.replay, "rb") as f:
                head = next(recording.read(f), None)
            if not head or head.get("k") != "header":
                log.error("%s is not an isptrack raw recording", args.replay)
                return 66  # EX_NOINPUT
            path = f"{args.replay} (its recorded configuration)"
            cfg = cfgmod.from_dict(head["config"], path)
        else:
            cfg = cfgmod.load(path)
        daemon = Daemon(cfg, path, replay=args.replay, fast=args.fast, frames_out=args.frames_out,
                        smooth_s=args.smooth, reader=reader)
    except cfgmod.ConfigError as e:
        log.error("%s", e)
        return cfgmod.EX_CONFIG
    except ValueError as e:  # e.g. a segment subset that is not one tree
        log.error("invalid configuration %s: isp: %s", path, e)
        return cfgmod.EX_CONFIG

    def on_signal(signum, frame):
        daemon.request_stop(signum)
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        return daemon.run()
    except zenoh.ZError as e:
        log.error("zenoh: %s", e)
        return 69  # EX_UNAVAILABLE
    except ReplayError as e:
        log.error("replay of %s: %s", args.replay, e)
        return 74  # EX_IOERR


if __name__ == "__main__":
    sys.exit(main())
