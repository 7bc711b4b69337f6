"""Configuration model of isptrackd (``config.toml``), validated with pydantic.

Every key is documented in ``docs/configuration.md``. :func:`load` turns a TOML file into a
:class:`Config` or raises :class:`ConfigError`, whose ``problems`` name each offending key path
(``isp[3].baud``) with what is wrong.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from isptrack.body import DIMENSIONS, SEGMENTS
from isptrack.fusion import DEFAULT as DEFAULT_METHOD
from isptrack.fusion import METHODS

EX_CONFIG = 78  # sysexits.h: configuration error


class ConfigError(Exception):
    """A configuration that cannot be used; ``problems`` is a list of (key path, message)."""

    def __init__(self, problems: list[tuple[str, str]], source: str = ""):
        self.problems = problems
        self.source = source
        super().__init__(self.__str__())

    def __str__(self) -> str:
        head = f"invalid configuration {self.source}".rstrip() + ":"
        return "\n".join([head] + [f"  {p or '<top>'}: {m}" for p, m in self.problems])


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class LoopConfig(_Model):
    rate_hz: float = Field(100.0, ge=20.0, le=2000.0, description="fusion loop rate, Hz (>= 20)")
    delay_ms: float | Literal["auto"] = Field(
        "auto", description="each tick describes the instant this long before it, ms; auto: the smallest "
                            "delay that covers every ISP's arrival delays at p99.9, followed as they change")
    delay_max_ms: float = Field(0.0, ge=0.0, le=1000.0,
                                description="an automatic delay never exceeds this, ms: beyond it each "
                                            "segment is predicted forward with its gyro (0, the default: "
                                            "every frame is its tick's instant, predicted from the newest "
                                            "samples; docs/daemon.md has what waiting buys)")
    timeout_ms: float = Field(250.0, gt=0.0, le=60000.0,
                              description="a segment with no sample for this long is invalid, ms")
    io_period_ms: float = Field(8.0, ge=0.0, le=50.0,
                                description="shortest cycle of the I/O thread: reads come in batches, ms "
                                            "(with a fixed delay_ms, at most 0.8 of it is used)")

    io_reader: Literal["auto", "process", "thread"] = Field(
        "auto", description="read the ports in a process of their own or in a thread of the daemon (which "
                            "shares the interpreter lock with the loop); auto: a process above 150 Hz")
    io_spare: bool = Field(True, description="with the I/O process: keep a spare one started, imports done, "
                                             "so that a restart only opens the ports (about 30 MB)")
    realtime_priority: int = Field(0, ge=0, le=99,
                                   description="run the loop's thread under SCHED_FIFO at this priority (1-99; "
                                               "0: not); needs CAP_SYS_NICE or an RLIMIT_RTPRIO this high, and "
                                               "runs at normal priority, saying why, without")

    @property
    def io_in_process(self) -> bool:
        """Whether the ports are read in a process of their own: ``io_reader``, or with ``auto`` above a
        150 Hz loop, where a thread's hold on the interpreter lock makes ticks late (docs/daemon.md)."""
        return self.io_reader == "process" or (self.io_reader == "auto" and self.rate_hz > 150.0)

    @property
    def io_period_s(self) -> float:
        """The I/O cycle used, s: ``io_period_ms``, but with a fixed ``delay_ms`` at most 0.8 of it, so that
        a batch of samples is read before the instant its tick describes (an automatic delay covers the
        cycle by measuring it)."""
        if self.delay_ms == "auto":
            return self.io_period_ms / 1e3
        return min(self.io_period_ms, 0.8 * self.delay_ms) / 1e3

    @field_validator("delay_ms", mode="before")
    @classmethod
    def _delay(cls, v):
        if v == "auto":
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1000.0:
            raise ValueError(f'must be "auto" or a number of ms from 0 to 1000, not {v!r}')
        return float(v)


class ZenohConfig(_Model):
    mode: Literal["router", "peer", "client"] = "router"
    allow_plain_network: bool = Field(False, description="let the daemon listen on plain TCP/UDP beyond this "
                                                         "machine (no TLS, no access control: anyone on the "
                                                         "network reads and publishes body/**)")
    listen: list[str] = Field(["tcp/127.0.0.1:7447"], description="endpoints to listen on, as written: [] "
                                                                  "listens nowhere (unless config_file gives some)")
    connect: list[str] = []
    multicast_scouting: bool = False
    shared_memory: bool = Field(False, description="zenoh's shared-memory transport for consumers on this machine "
                                                  "(a 16 MiB pool for messages of 3 KiB or more: the health report)")
    config_file: str | None = Field(None, description="zenoh json5 file; its listen endpoints win where it gives "
                                                      "any, the keys above override the rest")

    @field_validator("listen")
    @classmethod
    def _plain_network(cls, v: list[str], info) -> list[str]:
        bad = plain_network_endpoints(v)
        if bad and not info.data.get("allow_plain_network", False):
            raise ValueError(f"{', '.join(bad)} listens on plain TCP/UDP beyond this machine (anyone on the "
                             "network reads and publishes body/**): use TLS (deploy/zenoh/, docs/deployment.md), "
                             "or set zenoh.allow_plain_network = true on a trusted network")
        return v


_PLAIN = ("tcp", "udp", "ws")


def plain_network_endpoints(endpoints: list[str]) -> list[str]:
    """The zenoh endpoints of ``endpoints`` that listen unencrypted beyond loopback (tcp/udp/ws on any host
    but localhost, 127.x and ::1)."""
    out = []
    for e in endpoints:
        proto, _, rest = e.partition("/")
        host = rest.split("#", 1)[0].split("?", 1)[0].rpartition(":")[0].strip("[]")
        if proto in _PLAIN and not (host == "localhost" or host.startswith("127.") or host == "::1"):
            out.append(e)
    return out


class PublishConfig(_Model):
    joints: bool = True
    segments: bool = True
    status_hz: float = Field(1.0, gt=0.0, le=50.0)
    perkey_hz: float = Field(120.0, ge=0.0, le=2000.0,
                             description="the per-joint and per-segment messages at most this often: every "
                                         "ceil(loop.rate_hz / perkey_hz)-th tick (0: every tick); frames go every tick")
    raw: bool = Field(False, description="publish every raw sample on body/<subject>/raw/<segment>")
    raw_hz: float = Field(50.0, gt=0.0, le=1000.0, description="batches of raw samples per second and segment")


class FusionConfig(_Model):
    method: Literal[METHODS] = DEFAULT_METHOD   # isptrack.fusion.PARAMS: one table
    # None: the method's own default (docs/fusion.md)
    gyr_noise_rps_rthz: float | None = Field(None, gt=0.0, description="gyro noise density, rad/s/sqrt(Hz)")
    acc_noise_mps2_rthz: float | None = Field(None, gt=0.0, description="accelerometer noise density")
    mag_noise_ut_rthz: float | None = Field(None, gt=0.0, description="magnetometer noise density, uT/sqrt(Hz)")
    recover_disagree_deg: float = Field(10.0, gt=0.0, le=180.0,
                                        description="restart a segment's filter whose gravity disagrees with a "
                                                    "quasi-static accelerometer by more than this for 0.5 s "
                                                    "(180: never; a saturated gyro restarts it either way)")
    correct_hz: float = Field(100.0, ge=10.0, le=2000.0,
                              description="Kalman correction rate, Hz: every round(loop.rate_hz / correct_hz) "
                                          "ticks; the gyro carries the orientation every tick")


class BodyConfig(_Model):
    height_m: float = Field(1.75, gt=0.5, lt=2.6)
    root: Literal["lower_trunk", "foot_l", "foot_r"] = "lower_trunk"
    lengths_m: dict[str, float] = Field(default_factory=dict,
                                        description="per-segment length overrides, m")
    dimensions: dict[str, float] = Field(default_factory=dict,
                                         description="tape measurements, m (docs/body.md): hip_height, ...")
    offsets_m: dict[str, list[float]] = Field(default_factory=dict,
                                              description="per-segment proximal joint in the parent's frame, m")
    clamp_limits: bool = False
    anchor: Literal["contacts", "fixed", "stance_foot"] = Field(
        "contacts", description="world translation of the body: contacts (the feet pin it, ballistic in "
                                "flight; docs/body.md), fixed (the pelvis stays), stance_foot (the lower foot)")
    # off by default: on real motion (bench/bench_mocap.py) the lock costs the joints more than the feet's
    # slide it saves, and it ties on the real recordings (bench/bench_real.py)
    foot_lock: bool = Field(False, description="with anchor contacts, the legs' IK keeps each foot on the floor "
                                               "where it landed (docs/body.md)")
    # off by default: it ties on real recordings and real motion (bench/bench_real.py, bench/bench_mocap.py)
    accel_aid: bool = Field(False, description="with anchor contacts: the body's horizontal acceleration, from the "
                                               "root's path, taken out of every accelerometer before the fusion "
                                               "(better tilt in walks and stairs; docs/body.md)")
    heading_hold: bool = Field(True, description="a pack whose magnetometer is disturbed takes its heading from its "
                                                 "knee neighbour (docs/body.md)")

    @field_validator("dimensions")
    @classmethod
    def _known_dimensions(cls, v: dict[str, float]) -> dict[str, float]:
        for k, x in v.items():
            if k not in DIMENSIONS:
                raise ValueError(f"unknown body dimension {k!r} (known: {', '.join(DIMENSIONS)})")
            if not 0.0 <= x < 3.0:
                raise ValueError(f"dimension {k!r} must be in [0, 3) m, got {x}")
        return v

    @field_validator("offsets_m")
    @classmethod
    def _offsets(cls, v: dict[str, list[float]]) -> dict[str, list[float]]:
        for k, x in v.items():
            if k not in SEGMENTS:
                raise ValueError(f"unknown segment {k!r} (known: {', '.join(SEGMENTS)})")
            if len(x) != 3 or not all(abs(c) < 2.0 for c in x):
                raise ValueError(f"offset of {k!r} must be [x, y, z] in m, each within 2 m")
        return v

    def geometry(self):
        """The body's geometry: height, tape measurements, then length and offset overrides (ValueError if
        the measurements contradict each other)."""
        from isptrack.body import Geometry
        return Geometry.from_dimensions(self.height_m, self.dimensions, self.lengths_m,
                                        {k: tuple(x) for k, x in self.offsets_m.items()})

    @field_validator("lengths_m")
    @classmethod
    def _known_segments(cls, v: dict[str, float]) -> dict[str, float]:
        for k, length in v.items():
            if k not in SEGMENTS:
                raise ValueError(f"unknown segment {k!r} (known: {', '.join(SEGMENTS)})")
            if not 0.0 < length < 1.5:
                raise ValueError(f"length of {k!r} must be in (0, 1.5) m, got {length}")
        return v


class CalibrationConfig(_Model):
    file: str = Field("calibration.json", description="where the N-pose calibration is kept")
    queryable: bool = True
    on_start: bool = Field(True, description="calibrate automatically on the first still N-pose")
    still_s: float = Field(1.0, gt=0.1, le=30.0, description="stillness needed for N-pose calibration")
    functional: Literal["online", "off"] = Field(
        "online", description="refine each pack's turn about its segment's long axis and the body's heading "
                              "from joint motion, all the time (docs/body.md)")
    functional_timeout_s: float = Field(60.0, gt=5.0, le=600.0,
                                        description="procedure=functional gives up after this, s")


class RecordConfig(_Model):
    enabled: bool = Field(False, description="record every raw sample of every ISP")
    dir: str = Field("recordings", description="where; relative to the state directory")
    max_mb: float = Field(100.0, gt=0.0, description="start a new file after this many megabytes")
    max_s: float = Field(3600.0, gt=0.0, description="start a new file after this many seconds")
    min_free_mb: float = Field(200.0, ge=0.0, description="refuse to start, or pause, below this much free "
                                                          "space in the recordings' file system (MB)")
    fsync_s: float = Field(1.0, gt=0.0, le=60.0, description="make the file durable this often (s)")


class IspConfig(_Model):
    segment: str
    port: str = Field(min_length=1, description="device path or pyserial URL (sim://, socket://, loop://)")
    baud: int = Field(115200, ge=300, le=3_000_000)
    protocol: Literal["binary", "ascii"] = "binary"
    device: int = Field(0, ge=0, le=255)
    acc_lsb: float | None = Field(None, gt=0.0)
    gyr_lsb: float | None = Field(None, gt=0.0)
    mag_lsb: float | None = Field(None, gt=0.0)
    low_latency: bool = Field(True, description="ask the serial driver to deliver bytes at once "
                                                "(ASYNC_LOW_LATENCY: an FTDI adapter's latency timer 16 -> 1 ms); "
                                                "skipped where the port has no such setting, and health says so")

    @field_validator("segment")
    @classmethod
    def _known_segment(cls, v: str) -> str:
        if v not in SEGMENTS:
            raise ValueError(f"unknown segment {v!r} (known: {', '.join(SEGMENTS)})")
        return v


class Config(_Model):
    subject: str = Field("s1", pattern=r"^[A-Za-z0-9_\-]{1,64}$")
    loop: LoopConfig = LoopConfig()
    zenoh: ZenohConfig = ZenohConfig()
    publish: PublishConfig = PublishConfig()
    fusion: FusionConfig = FusionConfig()
    body: BodyConfig = BodyConfig()
    calibration: CalibrationConfig = CalibrationConfig()
    record: RecordConfig = RecordConfig()
    isp: list[IspConfig] = Field(default_factory=list)

    def segments(self) -> list[str]:
        """The configured segments in body-model order."""
        have = {i.segment for i in self.isp}
        return [s for s in SEGMENTS if s in have]


def _path(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def _cross_checks(cfg: Config) -> list[tuple[str, str]]:
    problems = []
    seen_seg: dict[str, int] = {}
    seen_dev: dict[tuple[str, int], int] = {}
    for i, isp in enumerate(cfg.isp):
        if isp.segment in seen_seg:
            problems.append((f"isp[{i}].segment",
                             f"segment {isp.segment!r} already used by isp[{seen_seg[isp.segment]}]"))
        seen_seg.setdefault(isp.segment, i)
        key = (isp.port, isp.device)
        if key in seen_dev:
            problems.append((f"isp[{i}].device",
                             f"port {isp.port!r} device {isp.device} already used by isp[{seen_dev[key]}]"))
        seen_dev.setdefault(key, i)
    if not cfg.isp:
        problems.append(("isp", "no ISP configured: add at least one [[isp]] table"))
    return problems


def from_dict(data: dict, source: str = "") -> Config:
    """Validate a parsed TOML document; raises :class:`ConfigError` naming every bad key."""
    try:
        cfg = Config.model_validate(data)
    except ValidationError as e:
        problems = []
        for err in e.errors():
            msg = err["msg"]
            if err["type"] == "extra_forbidden":
                msg = "unknown key"
            problems.append((_path(err["loc"]), msg))
        raise ConfigError(problems, source) from None
    problems = _cross_checks(cfg)
    try:
        cfg.body.geometry()
    except ValueError as e:
        problems.append(("body.dimensions", str(e)))
    if problems:
        raise ConfigError(problems, source)
    return cfg


def loads(text: str, source: str = "") -> Config:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError([("", f"not valid TOML: {e}")], source) from None
    return from_dict(data, source)


def load(path: str | Path) -> Config:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError([("", f"cannot read {p}: {e.strerror}")], str(p)) from None
    return loads(text, str(p))


def default_path() -> Path:
    """The embedded default configuration (simulated ISPs), shipped inside the package."""
    return Path(__file__).with_name("default_config.toml")
