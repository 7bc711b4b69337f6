"""The daemon's zenoh interface (DESIGN.md's contract, docs/messages.md): its publishers, queryables and
liveliness token, the message builders' output put on them, and the query handlers, which parse their
parameters one way (:func:`params_of`) and answer errors as error replies."""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
from urllib.parse import parse_qs

import numpy as np
import zenoh

from isptrack import messages as msg
from service import realtime, sensorcal

log = logging.getLogger("isptrackd")


def params_of(q: zenoh.Query, known: tuple[str, ...]) -> dict[str, str]:
    """A query's selector parameters (the last value of each); ValueError naming any unknown one."""
    params = {k: v[-1] for k, v in parse_qs(str(q.parameters), keep_blank_values=True).items()}
    bad = set(params) - set(known)
    if bad:
        raise ValueError(f"unknown parameter(s) {sorted(bad)}; known: {sorted(known)}")
    return params


CALIBRATE_TIMEOUT_S = 5.0


class CalibrationRequest:
    """A pose calibration asked for over zenoh, run by the loop. Whoever comes first decides: the loop
    claims it (then it runs, and the query gets its result), or the query gives up waiting (then it is
    answered "busy" and the loop drops it: a late calibration must not overwrite the file unasked)."""

    def __init__(self, heading_rad, pose: str):
        self.heading_rad, self.pose = heading_rad, pose
        self._lock = threading.Lock()
        self._state = "queued"            # queued -> claimed -> done, or queued -> cancelled
        self._done = threading.Event()
        self.result: dict = {}

    def claim(self) -> bool:
        with self._lock:
            if self._state != "queued":
                return False
            self._state = "claimed"
            return True

    def finish(self, result: dict) -> None:
        self.result = result
        self._state = "done"
        self._done.set()

    def wait(self, timeout: float) -> dict | None:
        """The result, or None if the loop did not claim it in time (it never will now)."""
        if self._done.wait(timeout):
            return self.result
        with self._lock:
            if self._state == "queued":
                self._state = "cancelled"
                return None
        self._done.wait()                 # claimed meanwhile: it runs within a tick
        return self.result


class ZenohApi:
    """Everything the daemon ``d`` declares on session ``s``, for one subject. Streams use congestion
    control DROP (a slow consumer never slows the loop); frames are express and REAL_TIME, the per-key
    joint and segment messages batched. ``close`` undeclares it all (before the session closes: ZENOH-NOTES.md)."""

    joints_on: tuple[int, ...] = ()       # the joints and segments whose key somebody subscribes to
    segments_on: tuple[int, ...] = ()

    def __init__(self, d, s: zenoh.Session):
        self.d = d
        self._lock = threading.Lock()
        sub = d.subject
        kw = dict(encoding=msg.MSGPACK, congestion_control=zenoh.CongestionControl.DROP)
        st = d.frame_static
        self.static = st
        self.pub_frame = s.declare_publisher(msg.key(sub, "frame"), express=True,
                                             priority=zenoh.Priority.REAL_TIME, **kw)
        self.pub_status = s.declare_publisher(msg.key(sub, "status"), **kw)
        self.pub_progress = s.declare_publisher(msg.key(sub, "calibration", "progress"), **kw)
        # the per-key messages are not express: zenoh batches a tick's 29 of them into few network writes
        # (a put costs 6 us instead of 45 here, and a body/** consumer gets 30 messages in a few reads), and
        # the frame, express on its own REAL_TIME queue, is never held behind them (docs/daemon.md)
        self.pub_joint = ({j: s.declare_publisher(msg.key(sub, "joint", j), **kw)
                           for j in st["joints"]} if d.cfg.publish.joints else {})
        self.pub_segment = ({g: s.declare_publisher(msg.key(sub, "segment", g), **kw)
                             for g in st["segments"]} if d.cfg.publish.segments else {})
        self._joint_list, self._segment_list = list(self.pub_joint.values()), list(self.pub_segment.values())
        # who listens to which per-key message: zenoh calls back when it changes (asking every publisher's
        # matching_status every tick took 3.6 us each, and each call let the reader thread take the GIL). The
        # callback runs on zenoh's thread (indirect=False, marked unstable in zenoh-python: the version is
        # pinned): by default each would have a Python thread of its own, 28 threads that wait for a
        # subscriber to come or go
        self._matching = {}
        self._listeners = []
        for kind, pubs in (("joint", self.pub_joint), ("segment", self.pub_segment)):
            for k, pub in enumerate(pubs.values()):
                self._listeners.append(pub.declare_matching_listener(zenoh.handlers.Callback(
                    lambda st, key=(kind, k): self._on_matching(key, st.matching), indirect=False)))
                if pub.matching_status.matching:
                    self._on_matching((kind, k), True)
        self._pack_frame = msg.packer()                # the loop's own (frames are packed on its thread only)
        self._fp: msg.FramePacker | None = None        # made at the first frame (its optional fields)
        # the per-key messages are cut out of the packed frame and put by a thread of their own, after the
        # frame: the loop's tick hands it the frame's bytes and goes on (29 puts were half of a tick's work at
        # 240 Hz)
        self._perkey = collections.deque(maxlen=8)     # the frames still to split; a full queue drops the oldest
        ph = d.cfg.publish.perkey_hz                   # every k-th tick (29 messages a tick: ~15 % of a core at 240 Hz)
        self.perkey_every = max(1, math.ceil(d.cfg.loop.rate_hz / ph - 1e-9)) if ph > 0 else 1
        self._perkey_cv = threading.Condition()
        self._perkey_stop = False
        self.perkey_dropped = 0
        self._perkey_thread = None
        if self._joint_list or self._segment_list:
            self._perkey_thread = threading.Thread(target=self._perkey_run, name="isptrack-perkey", daemon=True)
            self._perkey_thread.start()
        self.q_health = s.declare_queryable(msg.key(sub, "health"), self.on_health)
        self.q_calib = (s.declare_queryable(msg.key(sub, "calibrate"), self.on_calibrate)
                        if d.cfg.calibration.queryable else None)
        self.q_record = s.declare_queryable(msg.key(sub, "record"), self.on_record)
        self.pub_raw = ({g: s.declare_publisher(msg.key(sub, "raw", g), **kw) for g in st["segments"]}
                        if d.ports.raw_tap is not None else {})
        self.token = s.liveliness().declare_token(msg.key(sub, "alive"))

    def _on_matching(self, key: tuple[str, int], matching: bool) -> None:
        """A zenoh thread: the per-key publishers somebody subscribes to, as tuples the loop reads whole."""
        with self._lock:
            if matching:
                self._matching[key] = True
            else:
                self._matching.pop(key, None)
            self.joints_on = tuple(k for kind, k in sorted(self._matching) if kind == "joint")
            self.segments_on = tuple(k for kind, k in sorted(self._matching) if kind == "segment")

    def close(self) -> None:
        if self._perkey_thread is not None:      # no put may run while its publisher is undeclared
            with self._perkey_cv:
                self._perkey_stop = True
                self._perkey_cv.notify()
            self._perkey_thread.join(2.0)
        for e in (self._listeners + [self.token, self.q_health, self.q_calib, self.q_record, self.pub_frame,
                                     self.pub_status, self.pub_progress] + self._joint_list + self._segment_list
                  + list(self.pub_raw.values())):
            if e is None:
                continue
            try:
                e.undeclare()
            except Exception as ex:  # already gone with the session: nothing to do
                log.debug("undeclare: %s", ex)

    # --- streams
    def publish(self, res, t_wall_ns: int) -> bytes:
        """The tick's frame, and the per-joint and per-segment messages where somebody subscribes to them
        (as zenoh's matching listeners last said: the packing is the cost, most consumers take frames).
        Returns the packed frame."""
        d, st, p = self.d, self.static, res.pose
        body = d.tracker.body
        jv = res.valid[body.joint_parent] & res.valid[body.joint_child]
        sm = d.smoother
        if sm is None:       # packed straight from the arrays (msg.FramePacker: the bytes of the dict's msgpack)
            fp = self._fp
            if fp is None or fp.contact != (res.contact is not None) or fp.com != (res.com is not None):
                fp = self._fp = msg.FramePacker(d.subject, st["segments"], st["joints"], st["parent"], st["child"],
                                                contact=res.contact is not None, com=res.com is not None)
            data = fp.pack(res.tick, res.t_ns, t_wall_ns, p.quat, p.p_prox, p.p_dist, res.valid, res.flags,
                           p.joint_angle, p.joint_axis, jv, p.joint_limit, res.contact, res.contact_conf, res.com)
            return self._send(data, res.tick, None, fp)
        fr = msg.frame_dict(d.subject, res.tick, res.t_ns, t_wall_ns, st["segments"], st["joints"],
                            st["parent"], st["child"], p.quat, p.p_prox, p.p_dist, res.valid, res.flags,
                            p.joint_angle, p.joint_axis, jv, p.joint_limit, res.contact, res.contact_conf,
                            res.com)
        return b"".join([self.send_frame(f) for f in sm.push(fr)])   # a replay's smoother: lag_s later

    def send_frame(self, fr: dict) -> bytes:
        """Publish one frame dict (a replay's smoother revises them): the frame key, and the per-key messages
        (every perkey_every-th tick) to the thread that splits them. Returns the packed frame."""
        return self._send(self._pack_frame(fr), fr["tick"], fr, None)

    def _send(self, data: bytes, tick: int, fr: dict | None, fp: msg.FramePacker | None) -> bytes:
        """The packed frame on the frame key; every perkey_every-th tick handed to the per-key thread, which
        cuts the messages out of its bytes with the packer ``fp`` that made them (or splits ``fr``, when the
        frame came as a dict)."""
        self.pub_frame.put(data)
        if (self.joints_on or self.segments_on) and tick % self.perkey_every == 0:
            with self._perkey_cv:
                if len(self._perkey) == self._perkey.maxlen:
                    self.perkey_dropped += 1
                self._perkey.append((data, fr, fp))
                self._perkey_cv.notify()
        return data

    def _perkey_run(self) -> None:
        """The thread that splits each frame into its per-joint and per-segment messages, in tick order."""
        realtime.name_thread()
        if self.d.ports.rt_priority > 0:          # as the reader's (none in a replay)
            realtime.set_fifo(self.d.ports.rt_priority)
        pack = msg.packer()                       # this thread's own
        while True:
            with self._perkey_cv:
                while not self._perkey and not self._perkey_stop:
                    self._perkey_cv.wait()
                if self._perkey_stop:
                    return
                data, fr, fp = self._perkey.popleft()
            try:
                joints_on, segments_on = self.joints_on, self.segments_on
                if fr is None:            # cut out of the packed frame (msg.FramePacker: the same bytes)
                    jm = fp.joints(data, joints_on) if joints_on else ()
                    sg = fp.segments(data, segments_on) if segments_on else ()
                else:
                    jm = [pack(msg.joint_dict(fr, j)) for j in joints_on]
                    sg = [pack(msg.segment_dict(fr, i)) for i in segments_on]
                pubs = self._joint_list
                for j, m in zip(joints_on, jm):
                    pubs[j].put(m)
                pubs = self._segment_list
                for i, m in zip(segments_on, sg):
                    pubs[i].put(m)
            except Exception as e:  # zenoh refusing a put must not stop the thread
                log.warning("per-key publish failed: %s", e)

    def status(self, health: dict, t_wall_ns: int) -> None:
        self.pub_status.put(msg.pack(msg.status_dict(self.d.subject, health, t_wall_ns)))

    def progress(self, m: dict) -> None:
        """A calibration procedure's progress or result; a lost message must not stop the caller."""
        try:
            self.pub_progress.put(msg.pack(m))
        except Exception as e:
            log.warning("progress publish failed: %s", e)

    def publish_raw(self) -> None:
        """Everything the I/O thread decoded since the last call, one message per segment."""
        tap = self.d.ports.raw_tap
        by_seg: dict[str, list] = {}
        for _ in range(len(tap)):
            r = tap.popleft()
            by_seg.setdefault(r["seg"], []).append(r)
        for seg, recs in by_seg.items():
            pub = self.pub_raw.get(seg)
            if pub is not None:
                pub.put(msg.pack({"v": 1, "seg": seg, "records": recs}))

    # --- queries
    def on_health(self, q: zenoh.Query) -> None:
        try:
            q.reply(q.key_expr, json.dumps(self.d.health_snapshot or self.d.health()), encoding=msg.JSON)
        except Exception as e:
            log.warning("health query failed: %s", e)

    def on_calibrate(self, q: zenoh.Query) -> None:
        """``body/<subject>/calibrate?procedure=...`` (docs/messages.md, docs/calibration.md)."""
        d = self.d
        try:
            params = params_of(q, ("procedure", "heading_deg", "isp"))
            proc = params.get("procedure", "npose")
            if proc in sensorcal.PROCEDURES:
                q.reply(q.key_expr, json.dumps(d.start_procedure(proc, params.get("isp", "all"))),
                        encoding=msg.JSON)
                return
            if proc not in ("npose", "tpose", "functional"):
                raise ValueError(f"unknown procedure {proc!r}: known are npose, tpose, functional, "
                                 f"{', '.join(sensorcal.PROCEDURES)}")
            heading = params.get("heading_deg")
            heading_rad = None if heading in (None, "") else float(np.radians(float(heading)))
            if heading_rad is not None and not np.isfinite(heading_rad):
                raise ValueError("heading_deg must be a finite number")
        except ValueError as e:
            q.reply_err(json.dumps({"ok": False, "error": str(e)}), encoding=msg.JSON)
            return
        req = CalibrationRequest(heading_rad, proc)
        d.calib_requests.put(req)
        box = req.wait(CALIBRATE_TIMEOUT_S)
        if box is None:
            q.reply_err(json.dumps({"ok": False, "error": "daemon busy: calibration not run"}),
                        encoding=msg.JSON)
            return
        if box.get("ok"):
            q.reply(q.key_expr, json.dumps(box), encoding=msg.JSON)
        else:
            q.reply_err(json.dumps(box), encoding=msg.JSON)

    def on_record(self, q: zenoh.Query) -> None:
        """``body/<subject>/record?action=start|stop|status|header``: raw recording on the daemon's disk, or
        the header a remote recorder of ``raw/**`` writes first (docs/recording.md)."""
        d = self.d
        try:
            params = params_of(q, ("action",))
            action = params.get("action", "status")
            if action == "header":
                q.reply(q.key_expr, msg.pack(d.record_header()), encoding=msg.MSGPACK)
                return
            if action not in ("start", "stop", "status"):
                raise ValueError(f"unknown action {action!r}: known are start, stop, status, header")
            if d.replay is not None and action == "start":
                raise ValueError("replaying a recording: nothing to record")
            with d.recorder_lock:
                rec = d.ports.recorder
                if action == "start":
                    started = rec is None
                    if started:
                        rec = d.new_recorder()
                        try:
                            rec.open()
                        except OSError as e:
                            raise ValueError(f"cannot record: {e}") from e
                        d.ports.set_recorder(rec)
                        log.info("recording started on request")
                    out = {"ok": True, "started": started, **rec.status()}
                elif action == "stop":
                    d.ports.set_recorder(None)
                    if rec is not None:
                        rec.close()
                        log.info("recording stopped on request: %d records", rec.records)
                    out = {"ok": True, "stopped": rec is not None,
                           **(rec.status() if rec else {"recording": False})}
                else:
                    out = {"ok": True, **(rec.status() if rec else {"recording": False})}
            q.reply(q.key_expr, json.dumps(out), encoding=msg.JSON)
        except ValueError as e:
            q.reply_err(json.dumps({"ok": False, "error": str(e)}), encoding=msg.JSON)
        except Exception as e:  # a failing query must not take zenoh's thread down
            log.warning("record query failed: %s", e)
