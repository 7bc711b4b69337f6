"""The port multiplexer: one I/O thread reads every configured serial port with ``selectors``.

Each read is stamped with ``time.monotonic_ns()``, decoded (isptrack.protocol), mapped to host time
(isptrack.align) and appended to the segment's bounded FIFO in one :class:`SampleStore`, which the fusion
loop drains. A port that fails to open, disappears or errors is closed and reopened with capped backoff;
the other ports carry on, and nothing raises out of the thread.
"""

from __future__ import annotations

import logging
import os
import selectors
import threading
import time
from collections import deque
from typing import TYPE_CHECKING

import numpy as np
import serial

from isptrack import kernels, recording
from isptrack.protocol import make_decoder
from isptrack.rows import WIDTH
from isptrack.rows import empty as empty_rows
from isptrack.rows import make as make_rows
from service import realtime
from service.devices import DeviceStats, swap_device
from service.reader import DeviceStatus, Reader

if TYPE_CHECKING:     # the I/O process reads the ports without pydantic's models (isptrack.config)
    from isptrack.config import IspConfig

log = logging.getLogger("isptrack.ports")

if "service.urlhandler" not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append("service.urlhandler")

BACKOFF_MIN_S = 0.05
BACKOFF_MAX_S = 0.25


class SampleStore:
    """Bounded FIFOs of samples, one per segment, in one (S, capacity, 10) array: rows [t_host_ns, gyr3,
    acc3, mag3] (float64).

    The I/O thread pushes one segment's rows at a time; the loop drains every segment at once (one lock,
    one copy) into the tracker's queue (:meth:`drain_into`), or as a padded (S, K, 10) array and counts
    (S,) (:meth:`drain`). When a segment's FIFO is full its oldest rows
    are dropped and counted in ``dropped`` (S,).
    """

    def __init__(self, segments: list[str], capacity: int = 8192):
        self.segments = list(segments)
        self.index = {s: i for i, s in enumerate(self.segments)}
        self.cap = capacity
        S = len(self.segments)
        self._a = np.zeros((S, capacity, WIDTH))
        self._n = np.zeros(S, dtype=np.int64)
        self._lock = threading.Lock()
        self.dropped = np.zeros(S, dtype=np.int64)
        self.total = np.zeros(S, dtype=np.int64)
        self._kernel = kernels.ENABLED

    def push(self, i: int, rows: np.ndarray) -> None:
        """Append rows (n, 10) to segment ``i``'s FIFO."""
        n = len(rows)
        if n == 0:
            return
        a = self._a[i]
        with self._lock:
            have = int(self._n[i])
            self.total[i] += n
            if n >= self.cap:
                self.dropped[i] += have + n - self.cap
                a[:] = rows[-self.cap:]
                self._n[i] = self.cap
                return
            over = have + n - self.cap
            if over > 0:
                a[:have - over] = a[over:have]
                have -= over
                self.dropped[i] += over
            a[have:have + n] = rows
            self._n[i] = have + n

    def push_many(self, rows: np.ndarray, counts: np.ndarray) -> None:
        """Append rows[i, :counts[i]] (S, K, 10) to every segment's FIFO at once (counts (S,) int64): one
        lock, and one compiled copy (kernels.queue_push) when every FIFO has room; else segment by segment
        as :meth:`push` (which drops the oldest)."""
        with self._lock:
            if self._kernel and int((self._n + counts).max()) <= self.cap:
                self.total += counts
                kernels.queue_push(self._a, self._n, kernels.arg(rows), kernels.arg(counts, np.int64))
                return
        for i in np.flatnonzero(counts):
            self.push(int(i), rows[i, :counts[i]])

    def drain(self) -> tuple[np.ndarray, np.ndarray]:
        """Everything buffered, oldest first: rows (S, K, 10) (a copy; past each segment's count, stale)
        and counts (S,). The FIFOs are left empty."""
        with self._lock:
            counts = self._n.copy()
            out = self._a[:, :int(counts.max()) if len(counts) else 0].copy()
            self._n[:] = 0
        return out, counts

    def drain_into(self, push_many) -> None:
        """Hand everything buffered to ``push_many(rows, counts)`` (``Tracker.push_many``) under the lock,
        straight from the FIFOs' array: the tracker's queue copies the valid rows once, and the FIFOs are
        left empty. The tracker's queue stays a separate FIFO: it holds samples until their tick (the
        loop's delay) and is the pure core's, with no lock; this is the thread boundary."""
        with self._lock:
            push_many(self._a, self._n)
            self._n[:] = 0

    def __len__(self) -> int:
        """Rows buffered over all segments."""
        return int(self._n.sum())


class Port:
    """One serial line (one or several ISPs on it) and its decoder."""

    def __init__(self, url: str, baud: int, protocol: str, isps: list[IspConfig]):
        self.url = url
        self.baud = baud
        self.protocol = protocol
        sens = {i.device: (i.acc_lsb, i.gyr_lsb, i.mag_lsb) for i in isps
                if None not in (i.acc_lsb, i.gyr_lsb, i.mag_lsb)}
        self.sensitivities = sens
        self.decoder = make_decoder(protocol, sens)
        self.devices = {i.device: DeviceStats(i.segment, i.device) for i in isps}
        # the port's one device (the usual case: its reads go through the compiled fast path), else None
        self.one = next(iter(self.devices.values())) if len(self.devices) == 1 else None
        self.ser: serial.SerialBase | None = None
        self.fd: int | None = None
        self.backoff = BACKOFF_MIN_S
        self.next_open = 0.0
        self.opens = 0
        self.reconnects = 0
        self.errors = 0
        self.unknown_device = 0
        self.last_error = ""
        self.bytes = 0
        self.first_rx_after_open_ns = 0
        self.opening = False             # an open is under way in its own thread (it may block: socket://)
        self.low_latency_wanted = isps[0].low_latency
        self.low_latency: bool | None = None   # as the driver took it at the last open (None: no such setting)

    @property
    def is_open(self) -> bool:
        return self.ser is not None


def low_latency(ser) -> tuple[bool | None, str]:
    """Ask the serial driver to hand bytes over at once (``ASYNC_LOW_LATENCY``, pyserial's
    ``set_low_latency_mode``): Linux's ftdi_sio then sets the adapter's latency timer to 1 ms (16 ms from
    the factory, which delivers each ISP's samples in 16 ms bursts). (True, "") if the driver took it,
    (False, why) if it refused (a pseudo-terminal, a driver without the setting), (None, "") for ports that
    have no such setting (sim://, socket://, loop://, another platform)."""
    if not hasattr(ser, "set_low_latency_mode"):
        return None, ""
    try:
        ser.set_low_latency_mode(True)
        return True, ""
    except (ValueError, OSError) as e:
        return False, str(e)


def by_port(isps: list[IspConfig]) -> dict[str, list[IspConfig]]:
    """The ISPs grouped by serial line, in configuration order."""
    out: dict[str, list[IspConfig]] = {}
    for i in isps:
        out.setdefault(i.port, []).append(i)
    return out


class PortManager(Reader):
    """Owns the ports and the I/O thread. ``store`` is what the loop drains, its segments in the order
    ``segments`` gives (default: the order of ``isps``)."""

    def __init__(self, isps: list[IspConfig], buffer_capacity: int = 8192, io_period_s: float = 0.002,
                 calstore=None, segments: list[str] | None = None):
        self.ports = [Port(url, g[0].baud, g[0].protocol, g) for url, g in by_port(isps).items()]
        self.store = SampleStore(segments or [i.segment for i in isps], buffer_capacity)
        for _, d in self.device_stats():
            d.index = self.store.index[d.segment]
        self.io_period_s = io_period_s   # shortest I/O cycle: bytes of fast ISPs are read in batches
        self.calstore = calstore          # service.sensorcal.Store: per-serial sensor calibrations
        self._recorder = None             # service.recorder.Recorder: raw samples to a file
        self._raw_tap: deque | None = None  # raw sample records for publishing (the loop pops them)
        self._captures: dict[str, list[np.ndarray]] = {}   # raw rows kept for calibration procedures
        self._devs = {d.segment: d for _, d in self.device_stats()}
        self._by_index: list[DeviceStats | None] = [None] * len(self.store.segments)   # the store's order
        for d in self._devs.values():
            self._by_index[d.index] = d
        self._cal_cache: tuple | None = None   # ingest_many's: for which _cal_gen, which segments, their arrays
        self._cal_gen = 0                      # counts the calibrations set (set_calibration, _load_cal)
        self.next_tick_ns = 0              # the loop's next deadline (monotonic ns), set by the loop ...
        self.tick_guard_ns = 200_000       # ... which no read starts this close before
        # set between the loop's ticks: the I/O thread decodes nothing while a tick runs, because each call
        # the tick makes into zenoh or a kernel lets this thread take the interpreter lock, and the tick
        # then waits for it (up to the 5 ms switch interval) in the middle of its work
        self._loop_idle = threading.Event()
        self._loop_idle.set()
        self._sel = selectors.DefaultSelector()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.last_cycle = time.monotonic()
        self._opened: deque = deque()      # (port, serial or None, error) from the opening threads
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)

    # --- lifecycle
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="isptrack-io", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass
        if self._thread is not None:
            self._thread.join(timeout)
        for p in self.ports:
            self._close(p, reopen=False)
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def device_stats(self):
        """(Port, DeviceStats) of every device: the reader's own state (replay and the I/O process use it;
        everyone else :meth:`status`)."""
        for p in self.ports:
            for d in p.devices.values():
                yield p, d

    # --- the Reader interface
    def status(self) -> list[DeviceStatus]:
        out = []
        for p, d in self.device_stats():
            c = p.decoder.counters
            out.append(DeviceStatus(
                d.segment, d.index, p.url, d.device, d.serial, p.is_open, d.rate_hz, d.samples,
                c.lost_samples + c.dropped_no_info, c.crc_errors + c.malformed + c.bad_length, c.resyncs,
                c.restarts, p.reconnects, d.aligner.offset_ns / 1e6, d.aligner.drift_ppm, d.aligner.converged,
                p.last_error or None, d.cal_key, d.cal, d.aligner.arrival_ms(50.0), d.aligner.arrival_ms(99.9),
                p.low_latency, d.aligner.carried_ppm is not None, d.aligner.carry_out()))
        return out

    def carry_in(self, carry: dict) -> None:
        """A restarted reader's start: per segment, (serial, ClockAligner.carry_out) of the reader before.
        The serial is taken as this device's (so that another pack's INFO drops the drift: ``identify``)."""
        for _, d in self.device_stats():
            c = carry.get(d.segment)
            if c is not None and d.serial is None and d.aligner.epochs == 0:
                serial, prior = c
                d.serial = serial
                d.aligner.carry_in(prior)

    @property
    def recorder(self):
        return self._recorder

    def set_recorder(self, recorder) -> None:
        self._recorder = recorder

    @property
    def raw_tap(self) -> deque | None:
        return self._raw_tap

    def set_raw_tap(self, tap: deque | None) -> None:
        self._raw_tap = tap

    def set_calibration(self, segment: str, cal, key: str | None = None) -> None:
        d = self._devs[segment]
        if key:
            d.cal_key = key
        d.cal = cal                       # one reference swapped: the I/O thread applies it from its next read
        self._cal_gen += 1

    def start_capture(self, segment: str) -> None:
        self._captures[segment] = []      # dict item assignment: atomic; ingest appends to whatever list it got

    def captured(self, segment: str, clear: bool = False) -> np.ndarray:
        cap = self._captures.get(segment)
        if cap is None:
            return empty_rows(0)
        if clear:
            self._captures[segment] = []
        cap = list(cap)                   # a snapshot: the I/O thread may append meanwhile
        return np.concatenate(cap) if cap else empty_rows(0)

    @property
    def capturing(self) -> list[str]:
        """The segments whose rows are being captured."""
        return list(self._captures)

    def stop_capture(self, segment: str) -> None:
        self._captures.pop(segment, None)

    # --- the I/O thread
    def progress_age_s(self) -> float:
        """Seconds since the I/O thread last went round its cycle (its select waits 0.2 s at most)."""
        return time.monotonic() - self.last_cycle

    def _run(self) -> None:
        realtime.name_thread()
        if self.rt_priority > 0:
            realtime.set_fifo(self.rt_priority)
        while not self._stop.is_set():
            t0 = self.last_cycle = time.monotonic()
            try:
                self._iterate()
            except Exception:  # never let the I/O thread die
                log.exception("unexpected error in the I/O thread")
                time.sleep(0.05)
            rest = self.io_period_s - (time.monotonic() - t0)
            if rest > 0:
                self._stop.wait(rest)

    def _iterate(self) -> None:
        now = time.monotonic()
        timeout = 0.2
        while self._opened:
            self._opened_one(*self._opened.popleft())
        for p in self.ports:
            if p.ser is None and not p.opening:
                if now >= p.next_open:
                    self._start_open(p)
                else:
                    timeout = min(timeout, max(0.0, p.next_open - now))
        events = self._sel.select(timeout)
        for key, _ in events:
            p = key.data
            if p is None:
                try:
                    os.read(self._wake_r, 64)
                except OSError:
                    pass
                continue
            self._yield_to_loop()
            # each read stamped just before it: bytes that came while the ports before it were decoded
            # must not get an earlier stamp than their arrival (the clock fit takes the earliest as the
            # floor, and one such point turns its line)
            self._read(p, time.monotonic_ns())

    def tick_begins(self) -> None:
        self._loop_idle.clear()

    def tick_ends(self) -> None:
        self._loop_idle.set()

    def _yield_to_loop(self) -> bool:
        """While the loop runs a tick, and just before its next deadline (``next_tick_ns``), wait until the
        tick is over: a read holds the interpreter lock for tens of microseconds, and the tick should not
        wait for it. True if it waited."""
        if not self._loop_idle.is_set():
            self._loop_idle.wait(0.25)          # a loop stuck in a tick does not stop the reading
            return True
        d = self.next_tick_ns - time.monotonic_ns()
        if 0 < d <= self.tick_guard_ns:
            time.sleep(d / 1e9 + 50e-6)
            return True
        return False

    def _start_open(self, p: Port) -> None:
        """Open ``p`` in a thread of its own: opening may block (a ``socket://`` port connects for up to
        pyserial's 5 s), and the other ports must be read meanwhile. The result comes back through
        ``_opened`` and the wake-up pipe."""
        p.opening = True

        def opener():
            try:
                # exclusive: a second daemon or isptrack list must not silently take this port's bytes
                ser = serial.serial_for_url(p.url, baudrate=p.baud, timeout=0, exclusive=True)
                ser.fileno()
                res = (p, ser, None, *(low_latency(ser) if p.low_latency_wanted else (None, "")))
            except Exception as e:  # SerialException, OSError, ValueError: all mean "not now"
                res = (p, None, e, None, "")
            self._opened.append(res)
            try:
                os.write(self._wake_w, b"o")
            except OSError:            # stopped meanwhile
                if res[1] is not None:
                    res[1].close()
        threading.Thread(target=opener, name=f"isptrack-open-{p.url}", daemon=True).start()

    def _opened_one(self, p: Port, ser, e, low: bool | None = None, why: str = "") -> None:
        p.opening = False
        if self._stop.is_set():
            if ser is not None:
                ser.close()
            return
        if ser is None:
            p.last_error = str(e)
            p.next_open = time.monotonic() + p.backoff
            if p.backoff == BACKOFF_MIN_S or p.opens == 0:
                log.warning("cannot open %s: %s (retrying)", p.url, e)
            p.backoff = min(BACKOFF_MAX_S, p.backoff * 2)
            return
        fd = ser.fileno()
        p.ser, p.fd = ser, fd
        if low is False and p.low_latency is not False:      # said once, not at every reopen
            log.info("%s: no low-latency mode (%s); an FTDI adapter then delivers in bursts of its latency "
                     "timer (deploy/99-isptrack.rules sets it to 1 ms)", p.url, why)
        p.low_latency = low
        p.first_rx_after_open_ns = 0
        if p.opens:
            p.reconnects += 1
            log.info("reopened %s", p.url)
        else:
            log.info("opened %s", p.url)
        p.opens += 1
        p.backoff = BACKOFF_MIN_S
        # a replugged line may start mid-frame and its devices may have restarted
        p.decoder = make_decoder(p.protocol, p.sensitivities)
        for d in p.devices.values():
            d.aligner.restart()
        self._sel.register(fd, selectors.EVENT_READ, p)

    def _close(self, p: Port, reopen: bool = True) -> None:
        if p.ser is None:
            return
        try:
            self._sel.unregister(p.fd)
        except (KeyError, ValueError, OSError):
            pass
        try:
            p.ser.close()
        except Exception:
            pass
        p.ser = p.fd = None
        p.next_open = time.monotonic() + (p.backoff if reopen else 1e9)

    def _load_cal(self, p: Port, d: DeviceStats) -> None:
        """Look up the device's sensor calibration by its serial (or port and id without INFO)."""
        if self.calstore is None:
            return
        key = self.calstore.key(d.serial, p.url, d.device)
        if key == d.cal_key:
            return
        d.cal_key = key
        d.cal = self.calstore.load(key)
        self._cal_gen += 1
        if d.cal is not None:
            log.info("%s: sensor calibration of %s applied", d.segment, key)

    def _read(self, p: Port, t_rx: int) -> None:
        try:
            data = os.read(p.fd, 65536)
            if not data:
                raise OSError("end of file: device disconnected")
        except BlockingIOError:
            return
        except Exception as e:  # unplugged: EIO on a pty, SerialException on hardware
            p.errors += 1
            p.last_error = str(e)
            log.warning("port %s failed: %s (reopening)", p.url, e)
            self._close(p)
            return
        p.bytes += len(data)
        if not p.first_rx_after_open_ns:
            p.first_rx_after_open_ns = t_rx
        dec = p.decoder
        one = p.one if getattr(dec, "compiled", False) else None
        try:
            if one is not None and self._recorder is None and self._raw_tap is None and \
                    (one.cal_key or self.calstore is None) and one.aligner.compiled:
                # the usual read in one compiled call (kernels.read_rows); anything else comes back decoded
                rows, out = dec.feed_rows(data, one.device, one.aligner, float(t_rx))
                if rows is not None:
                    self._ingest_rows(one, rows, t_rx)
                    return
            else:
                out = dec.feed(data)
        except Exception:
            log.exception("decoder failed on %s", p.url)
            p.decoder = make_decoder(p.protocol, p.sensitivities)
            return
        for info in out.infos:
            d = p.devices.get(info.dev)
            if d is not None and info.serial != d.serial:
                if self.identify(d, info.serial) and self._recorder is not None:
                    self._recorder.write(recording.swap(d.segment, d.device, t_rx, info.serial))
                self._load_cal(p, d)
        s = out.samples
        if not len(s):
            return
        devs = s.dev
        if not out.several_devices or (devs == devs[0]).all():
            uniq = (int(devs[0]),)
        else:
            uniq = tuple(set(devs.tolist()))
        rs_all = s.restart if out.any_restart else None      # None: no sample begins an epoch
        for dev in uniq:
            d = p.devices.get(dev)
            sel = slice(None) if len(uniq) == 1 else (devs == dev)
            if d is None:
                p.unknown_device += int((devs == dev).sum())
                continue
            if not d.cal_key:
                self._load_cal(p, d)
            rec, tap = self._recorder, self._raw_tap
            if rec is not None or tap is not None:
                r = recording.samples(d.segment, dev, t_rx, s.t_us[sel], s.restart[sel], s.gyr[sel], s.acc[sel],
                                      s.mag[sel])
                if rec is not None:
                    rec.write(r)
                if tap is not None:
                    tap.append(r)     # deque.append: atomic, bounded (maxlen)
            self.ingest(d, s.t_us[sel], t_rx, None if rs_all is None else rs_all[sel], s.gyr[sel], s.acc[sel],
                        s.mag[sel])

    def identify(self, d: DeviceStats, serial: str, swapped: bool | None = None) -> bool:
        """The device's INFO names ``serial``. Returns whether another pack now answers for it (a serial known
        before and different; replay passes what the recording says): then its clock drift is not carried
        over (``ClockAligner.swapped``). Shared by the live I/O thread and replay."""
        if swapped is None:
            swapped = d.serial is not None and serial != d.serial
        if swapped:
            swap_device(d, serial)
        d.serial = serial
        return swapped

    def ingest(self, d: DeviceStats, t_us, t_rx: int, restart, gyr, acc, mag) -> np.ndarray:
        """One read's samples of one device: host times, sensor calibration, into the segment's buffer.
        Shared by the live I/O thread and replay. ``restart`` (n,) bool marks samples that begin an epoch
        (None: none does). Returns the host times."""
        host = d.aligner.update(t_us, t_rx, restart)
        self._ingest_rows(d, make_rows(host, gyr, acc, mag), t_rx)
        return host

    def ingest_many(self, rows: np.ndarray, counts: np.ndarray, into=None) -> None:
        """Samples of every segment at once, their host times already mapped (a replay's tick,
        ``service.replay``): rows (S, K, WIDTH) in the store's segment order, of which the first counts[i]
        (S,) are segment i's, modified in place. As :meth:`_ingest_rows` for each: a capture's copy, the
        sensor calibration (bit for bit ``apply_rows``'s), the segment's buffer, or ``into(rows, counts)``
        instead (``Tracker.push_many``: a replay's loop, which feeds the tracker on its own thread, skips the
        buffer's copy). Counters are the caller's."""
        if self._captures:
            for seg, cap in list(self._captures.items()):
                i = self.store.index[seg]
                if counts[i]:
                    cap.append(rows[i, :counts[i]].copy())
        if self._cal_cache is None or self._cal_cache[0] != self._cal_gen:
            from isptrack import calib  # here: the I/O process, which never replays, does not import it
            cals = [None if d is None else d.cal for d in self._by_index]
            idx = [i for i, c in enumerate(cals) if c is not None]
            self._cal_cache = (self._cal_gen, np.array(idx, dtype=np.int64),
                               calib.calibration_arrays([cals[i] for i in idx]) if idx else None)
        _, idx, params = self._cal_cache
        if params is not None:
            from isptrack.calib import apply_rows_many
            sub = rows[idx]
            apply_rows_many(sub, params)
            rows[idx] = sub
        (self.store.push_many if into is None else into)(rows, counts)

    def _ingest_rows(self, d: DeviceStats, rows: np.ndarray, t_rx: int) -> None:
        """:meth:`ingest` from the rows on: a capture's copy, the sensor calibration, the segment's buffer."""
        cap = self._captures.get(d.segment)    # read once: a procedure may stop capturing meanwhile
        if cap is not None:
            cap.append(rows.copy())
        cal = d.cal
        if cal is not None:
            rows = cal.apply_rows(rows)
        self.store.push(d.index, rows)
        n = len(rows)
        d.samples += n
        if d._rate_t == 0:
            d._rate_t = t_rx
        d._rate_n += n
        if t_rx - d._rate_t >= 1_000_000_000:
            d.rate_hz = d._rate_n * 1e9 / (t_rx - d._rate_t)
            d._rate_n, d._rate_t = 0, t_rx
