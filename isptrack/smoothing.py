"""A fixed-lag smoother of the root's path through the room, for recordings (``isptrackd --replay --smooth``
and ``isptrack export --smooth``), in the spirit of Xsens' reprocessing: what the live stream cannot know
when it must publish, a recording can wait ``lag_s`` for.

What it revises: **flight phases** (a jump, a run's float). Live, a flight follows the ballistic path from
the velocity the pinned feet gave the root at take-off (:mod:`isptrack.locomotion`), and the feet land
wherever that path puts them. The take-off velocity is the weak part: in the simulator's jumps it comes
out 0.5-4 % low horizontally, and the velocity the kinematics give the root just after the landing errs
the other way by as much. Once the landing and ``fit_s`` of stance after it are in the buffer, the smoother

- takes as the flight's horizontal velocity the mean (``landing_weight``) of the take-off's and the
  landing's (a least-squares line through the root over ``skip_s`` .. ``fit_s`` after touch-down, where the
  pinned feet carry it);
- turns the flight's path to it (a ballistic path still: the correction grows linearly with time in the
  air) and moves everything after the landing by what that changes at touch-down (the feet's pins with
  it: the stance foot stays put in the output);
- spreads the landing's vertical step (the ballistic height at touch-down against the floor the feet
  land on) over the flight the same way, so the root comes down on the floor instead of stepping to it.

A flight longer than ``flight_max_s`` (no ballistic path: the live root glides) or whose take-off has
already left the buffer is passed through unrevised and counted in ``unrevised``.

Pure: per frame, the root's position (3,) m (world), whether any foot is down, and the frame's instant;
out, ``lag`` frames later, the correction (3,) m to add to every position of that frame. In Python floats
(one 3-vector a frame: numpy's per-call cost would be all of it). Frames are dicts as
:func:`isptrack.messages.frame_dict` makes them (:class:`FrameSmoother`, :func:`smooth_frames`)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from isptrack.locomotion import G, LocomotionParams


@dataclass
class SmootherParams:
    """Tunables (units in the names)."""

    lag_s: float = 1.0             # how long a frame is held for what follows it
    fit_s: float = 0.08            # the landing's velocity: the root's line over skip_s .. fit_s after touch-down
    skip_s: float = 0.02
    landing_weight: float = 0.5    # the landing's share in the flight's horizontal velocity
    flight_max_s: float = LocomotionParams.flight_max_s   # longer, the live root glides (not ballistic): kept


LAG_RANGE_S = (0.7, 60.0)     # the lags the tools take: a flight of up to flight_max_s and its landing's fit_s


def lag_problem(lag_s: float) -> str | None:
    """Why ``lag_s`` is no lag for the tools (``--smooth``), or None."""
    lo, hi = LAG_RANGE_S
    if lo <= lag_s <= hi:
        return None
    p = SmootherParams()
    return (f"the lag must be {lo:g}-{hi:g} s (a flight of up to {p.flight_max_s:g} s and the landing's "
            f"{p.fit_s:g} s)")


class RootSmoother:
    """Fixed-lag smoother of the root's flights (module docstring). :meth:`push` one frame's root, contact
    and instant; it returns the oldest frame's (key, correction) once the frame is ``lag_s`` old, else None;
    :meth:`flush` returns the rest at the end of a recording."""

    def __init__(self, params: SmootherParams | None = None):
        self.p = params or SmootherParams()
        self.buf: deque = deque()      # [abs index, t s, root (3-list), any foot down, correction (3-list), key]
        self.n = 0                     # frames pushed
        self.offset = [0.0, 0.0, 0.0]  # what every frame from now on is moved by (the landings revised so far)
        self.was_down = None           # the last frame's contact (None: none yet)
        self.takeoff = -1              # abs index of the last frame down before the current flight
        self.landing = -1              # abs index of the first frame down after it (-1: still in the air)
        self.revised = 0               # flights revised
        self.unrevised = 0             # flights passed through (too long, or the take-off out of the buffer)
        self.shift_max_m = 0.0         # the largest horizontal move of a landing

    def push(self, t_s: float, root: list, down: bool, key=None):
        """One frame: its instant (s), the root's position (3-list or array, m), whether any foot is down,
        and anything to hand back with it (``key``). Returns (key, correction 3-list m) of the frame that is
        now ``lag_s`` old, or None."""
        i = self.n
        self.n += 1
        down = bool(down)
        if self.was_down is not None:
            if self.was_down and not down:
                if self.landing >= 0:        # a bounce: that landing is fitted with the stance it had
                    self._finish(i - 1)
                self.takeoff, self.landing = i - 1, -1
            elif not self.was_down and down and self.takeoff >= 0:
                self.landing = i
        self.was_down = down
        # appended after a bounce's revision: this frame takes the offset that revision left
        self.buf.append([i, t_s, [float(x) for x in root], down, list(self.offset), key])
        if self.landing >= 0 and t_s - self._entry(self.landing)[1] >= self.p.fit_s:
            self._finish(i)
        old = self.buf[0]
        if t_s - old[1] >= self.p.lag_s:
            self.buf.popleft()
            return old[5], old[4]
        return None

    def flush(self) -> list:
        """The frames still held, oldest first: [(key, correction)]."""
        out = [(e[5], e[4]) for e in self.buf]
        self.buf.clear()
        return out

    def _entry(self, i: int) -> list:
        return self.buf[i - self.buf[0][0]]

    def _finish(self, last: int) -> None:
        self._revise(last)
        self.takeoff = self.landing = -1

    def _revise(self, last: int) -> None:
        """The flight from ``self.takeoff`` to ``self.landing``, with stance up to ``last`` after it."""
        p, a, b = self.p, self.takeoff, self.landing
        if a < self.buf[0][0] or b - a < 2:
            self.unrevised += 1
            return
        ea, eb = self._entry(a), self._entry(b)
        T = eb[1] - ea[1]
        if T > p.flight_max_s or T <= 0.0:
            self.unrevised += 1
            return
        # the live flight's horizontal velocity (straight in the horizontal: ballistic), from the take-off
        # frame to the last frame in the air
        el = self._entry(b - 1)
        dt_f = el[1] - ea[1]
        v_to = [(el[2][k] - ea[2][k]) / dt_f for k in (0, 1)]
        # the landing's: a least-squares line through the root where the pinned feet carry it
        pts = [self._entry(j) for j in range(b, last + 1)]
        pts = [e for e in pts if p.skip_s - 1e-9 <= e[1] - eb[1] <= p.fit_s + 1e-9]
        if len(pts) < 3:
            self.unrevised += 1
            return
        tm = sum(e[1] for e in pts) / len(pts)
        stt = sum((e[1] - tm) ** 2 for e in pts)
        v_la = [sum((e[1] - tm) * e[2][k] for e in pts) / stt for k in (0, 1)]
        # the landing's velocity counts along the take-off's direction only: across it, the legs' heading
        # errors in the landing's knee bend are most of it
        sp = (v_to[0] * v_to[0] + v_to[1] * v_to[1]) ** 0.5
        if sp > 1e-6:
            u = (v_to[0] / sp, v_to[1] / sp)
            along = v_la[0] * u[0] + v_la[1] * u[1]
            dv = [p.landing_weight * (along - sp) * u[k] for k in (0, 1)]
        else:
            dv = [0.0, 0.0]
        # vertically, the ballistic path from the take-off's height to the landing's in the flight's time
        # (the live one left with the take-off's vertical velocity and was held above the floor)
        za, zb = ea[2][2], eb[2][2]
        v0 = (zb - za + 0.5 * G * T * T) / T
        shift = [dv[0] * T, dv[1] * T]
        for j in range(a + 1, last + 1):
            e = self._entry(j)
            c = e[4]
            if j < b:
                f = e[1] - ea[1]
                c[0] += dv[0] * f
                c[1] += dv[1] * f
                c[2] += za + v0 * f - 0.5 * G * f * f - e[2][2]
            else:
                c[0] += shift[0]
                c[1] += shift[1]
        self.offset[0] += shift[0]
        self.offset[1] += shift[1]
        self.revised += 1
        self.shift_max_m = max(self.shift_max_m, (shift[0] ** 2 + shift[1] ** 2) ** 0.5)


def _root_index(frame: dict) -> int:
    """The frame's root segment: the one that is no joint's child."""
    children = set(frame["child"])
    return next(i for i, s in enumerate(frame["segments"]) if s not in children)


def correct_frame(frame: dict, c: list) -> dict:
    """``frame`` (a dict) with every position moved by ``c`` (3-list, m): the segments' ends and the centre
    of mass. In place; returns it."""
    if c[0] == 0.0 and c[1] == 0.0 and c[2] == 0.0:
        return frame
    for name in ("p_prox", "p_dist"):
        frame[name] = [[x[0] + c[0], x[1] + c[1], x[2] + c[2]] for x in frame[name]]
    if frame.get("com") is not None:
        x = frame["com"]
        frame["com"] = [x[0] + c[0], x[1] + c[1], x[2] + c[2]]
    return frame


class FrameSmoother:
    """:class:`RootSmoother` over frame dicts: :meth:`push` a frame, get back the frames that are ``lag_s``
    old, corrected (a list, usually of one; empty while the buffer fills); :meth:`flush` at the end. A frame
    without contacts (a body without feet) counts as standing."""

    def __init__(self, params: SmootherParams | None = None):
        self.root = RootSmoother(params)
        self._ri = None

    def status(self) -> dict:
        """For health: the lag, flights revised and passed through, the largest move of a landing (m)."""
        r = self.root
        return {"lag_s": r.p.lag_s, "revised": r.revised, "unrevised": r.unrevised,
                "shift_max_m": round(r.shift_max_m, 4)}

    def push(self, frame: dict) -> list:
        if self._ri is None:
            self._ri = _root_index(frame)
        contact = frame.get("contact")
        down = True if contact is None else any(contact)
        frame["smoothed_s"] = self.root.p.lag_s
        out = self.root.push(frame["t_ns"] * 1e-9, frame["p_prox"][self._ri], down, frame)
        return [] if out is None else [correct_frame(*out)]

    def flush(self) -> list:
        return [correct_frame(f, c) for f, c in self.root.flush()]


def smooth_frames(frames: list, params: SmootherParams | None = None) -> list:
    """A whole recording's frames (dicts, in order) smoothed: the same frames as a :class:`FrameSmoother`
    with the same lag would publish, corrected in place. Frames smoothed already (``smoothed_s``) are an
    error: a second pass would revise the revised flights again."""
    if any(f.get("smoothed_s") is not None for f in frames[:1]):
        raise ValueError(f"these frames were smoothed already (lag {frames[0]['smoothed_s']} s)")
    s = FrameSmoother(params)
    out = []
    for f in frames:
        out.extend(s.push(f))
    out.extend(s.flush())
    return out
