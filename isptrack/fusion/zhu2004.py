"""The linear Kalman filter of Zhu & Zhou (2004), section III.B, eqs. (6)-(10), batched over segments.

State S = [g; H] (6,): the gravity (specific force at rest, m/s^2) and magnetic field (uT) vectors in
sensor axes. A world-fixed vector v seen from a frame rotating at omega (sensor axes) obeys
dv/dt = -omega x v (the paper's printed eq. (9) has the opposite sign and a garbled magnetic block); over
a sample interval the exact transition is the rotation Phi = exp(-[omega]x dt), applied to both halves,
so the state keeps its length. Gyro noise (density sigma_w) enters as Q = sigma_w^2 dt V V^T with
V = [[g]x; [H]x], which correlates the two halves. The measurement is the identity (eq. 10): z = [acc; mag].

The fading-memory variant (the paper's section VI proposal against its lag) inflates the predicted
covariance by an adaptive factor lambda >= 1 driven by the innovations, and adapts the measurement noise:
the accelerometer's grows with its disagreement from the predicted gravity (linear acceleration), the
magnetometer's with the field's departure from the learned norm and dip (magnetic disturbance). Which
measurement was down-weighted is reported per segment in ``flags``.

The orientation R_world_sensor is the TRIAD solution of the estimated (g, H): up from g, heading from
the horizontal part of H.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from isptrack import kernels
from isptrack import rotations as rot
from isptrack.rows import ACC, GYR, MAG

FLAG_ACC = 1      # accelerometer down-weighted (linear acceleration)
FLAG_MAG = 2      # magnetometer down-weighted (magnetic disturbance)
FLAG_FADING = 4   # fading memory active
_EYE3_5 = np.eye(3)[None, None, :, None, :]   # broadcasts to (B, 2, 3, 2, 3)
G = 9.80665


def _lanes(v, n: int) -> np.ndarray:
    """v (a scalar or (n,)) as an (n,) float64 array for a kernel: an array that is one already is passed
    as it is (np.broadcast_to's read-only view would be copied again by kernels.arg)."""
    if type(v) is np.ndarray and v.shape == (n,) and v.dtype == np.float64:
        return v
    return np.broadcast_to(np.asarray(v, dtype=float), (n,))


@dataclass(frozen=True)
class Zhu2004Params:
    """Tunables. Noise densities so that per-sample std = density * sqrt(rate)."""

    gyr_noise_rps_rthz: float = 0.005      # gyro noise density driving the state model, rad/s/sqrt(Hz)
    acc_noise_mps2_rthz: float = 0.02      # accelerometer measurement noise density
    mag_noise_ut_rthz: float = 0.1         # magnetometer measurement noise density
    acc_motion_std_mps2: float = 0.0       # extra accelerometer std allowed for linear acceleration
    adaptive: bool = True                  # adaptive measurement noise (the fading variant)
    fading: bool = True                    # adaptive fading memory on the predicted covariance
    acc_reject_gain: float = 3.0           # std added per m/s^2 of |acc - g_pred| at 100 Hz (adaptive)
    mag_reject_gain: float = 3.0           # std added per uT of field departure at 100 Hz (adaptive)
    mag_dip_reject_gain: float = 1.0       # std added per degree of dip departure at 100 Hz (adaptive)
    fading_max: float = 1.2                # cap of the fading factor lambda
    field_learn_s: float = 10.0            # time constant of the learned field norm and dip
    flag_ratio: float = 4.0                # a measurement is flagged when its std grew by this factor ...
    acc_flag_mps2: float = 1.0             # ... and, for the accelerometer, its sample is this far from g
    estimate_bias: bool = False            # gyro bias as three more states (see Zhu2004Bias)
    acc_lpf_s: float = 0.0                 # >0: measure gravity by the accelerometer low-passed in the
                                           # gyro-stabilised frame: second-order Butterworth, cutoff
                                           # sqrt(2) / (2 pi acc_lpf_s) Hz as VQF's tauAcc (s)
    lever_tau_s: float = 0.0               # >0: learn the lever arm from a centre of rotation to the sensor
                                           # (m) with this memory (s) and remove its centripetal and
                                           # tangential accelerations before the low-pass
    lever_ridge_s4: float = 1e4            # regularisation of that fit, in units of |omega|^4 (rad^4/s^4):
                                           # slow rotation teaches it nothing
    mag_heading_only: bool = False         # the magnetometer corrects heading only, never inclination
    rest_bias: bool = False                # at rest, the mean gyro measures the bias
    rest_gyr_rps: float = 0.035            # rest: gyro within this of its 0.5 s mean (2 deg/s) ...
    rest_acc_mps2: float = 0.5             # ... and acc within this of its mean ...
    rest_s: float = 1.0                    # ... for this long
    rest_bias_std_rps: float = 0.002       # std of the rest measurement of the bias
    bias_rw_rps_rts: float = 2e-4          # gyro bias random walk, rad/s/sqrt(s)
    bias0_rps: float = 0.02                # initial bias uncertainty, rad/s (about 1 deg/s)
    gyr_prev_weight: float = 0.0           # rate over a sample interval = (1 - c) * this sample + c * the
                                           # previous: 0 for samples that are the interval's mean rate (as
                                           # digital gyros deliver them, and the simulator models), 0.5 for
                                           # instantaneous samples (trapezoid)

    @classmethod
    def plain(cls, **kw) -> "Zhu2004Params":
        """The paper's filter as printed: fixed noises, no fading, no adaptation. The noises are the
        paper's own model's, chosen on BROAD's 14 trials (bench/broad.py; docs/fusion.md): an accelerometer
        std of 2 m/s^2 for the body's linear acceleration (the paper lumps it into the measurement noise),
        a magnetometer density of 0.5 uT/sqrt(Hz) for what calibration leaves of hard and soft iron
        (5.03 deg total RMSE with 1 m/s^2 and 0.1 uT/sqrt(Hz), 3.92 with these)."""
        base = dict(adaptive=False, fading=False, acc_motion_std_mps2=2.0, mag_noise_ut_rthz=0.5)
        base.update(kw)
        return cls(**base)


class Zhu2004Coefficients(NamedTuple):
    """What the step reads of :class:`Zhu2004Params`, derived once: the tunables it uses as they are, the
    noises as variances. The compiled step takes it whole and reads it by name, as the numpy step does, so
    a new tunable is added here and in the two steps, and nowhere else."""

    gyr2: float                  # gyro noise density squared, rad^2/s
    bias2: float                 # bias random walk squared, rad^2/s^3
    acc_w2: float                # accelerometer noise density squared
    acc_m2: float                # linear-acceleration allowance squared, (m/s^2)^2
    mag_w2: float                # magnetometer noise density squared
    lever_tau_s: float
    lpf: bool                    # the accelerometer low-pass is on (acc_lpf_s > 0)
    lpf_k2: float                # y'' = lpf_k2 (x - y) - lpf_k1 y'
    lpf_k1: float
    rest_bias: bool
    rest_gyr2: float
    rest_acc2: float
    rest_s: float
    rest_bias_var: float
    mag_heading_only: bool
    adaptive: bool
    acc_reject_gain: float
    mag_reject_gain: float
    mag_dip_reject_gain: float
    field_learn_s: float
    flag_ratio: float
    acc_flag2: float
    fading: bool
    fading_max: float
    gyr_prev_weight: float

    @classmethod
    def from_params(cls, p: Zhu2004Params) -> "Zhu2004Coefficients":
        wc = np.sqrt(2.0) / p.acc_lpf_s if p.acc_lpf_s > 0 else 0.0
        return cls(
            gyr2=p.gyr_noise_rps_rthz**2, bias2=p.bias_rw_rps_rts**2, acc_w2=p.acc_noise_mps2_rthz**2,
            acc_m2=p.acc_motion_std_mps2**2, mag_w2=p.mag_noise_ut_rthz**2, lever_tau_s=float(p.lever_tau_s),
            lpf=p.acc_lpf_s > 0, lpf_k2=float(wc * wc), lpf_k1=float(np.sqrt(2.0) * wc), rest_bias=bool(p.rest_bias),
            rest_gyr2=p.rest_gyr_rps**2, rest_acc2=p.rest_acc_mps2**2, rest_s=float(p.rest_s),
            rest_bias_var=p.rest_bias_std_rps**2, mag_heading_only=bool(p.mag_heading_only),
            adaptive=bool(p.adaptive), acc_reject_gain=float(p.acc_reject_gain),
            mag_reject_gain=float(p.mag_reject_gain), mag_dip_reject_gain=float(p.mag_dip_reject_gain),
            field_learn_s=float(p.field_learn_s), flag_ratio=float(p.flag_ratio), acc_flag2=p.acc_flag_mps2**2,
            fading=bool(p.fading), fading_max=float(p.fading_max), gyr_prev_weight=float(p.gyr_prev_weight))


@dataclass
class Zhu2004State:
    """The evolving state of B segments; the compiled step takes these fields, in this order, and updates
    them in place, as the numpy step does. Units: m/s^2 (gravity, accelerometer), uT (field), rad/s."""

    x: np.ndarray              # (B, ns) [g; H] or [g; H; b]
    P: np.ndarray              # (B, ns, ns) its covariance
    acc_lpf: np.ndarray        # (B, 3) accelerometer low-passed in the gyro-stabilised frame
    acc_lpf_rate: np.ndarray   # (B, 3) its rate of change, m/s^3 (the low-pass's second state)
    lever: np.ndarray          # (B, 3) lever arm from the centre of rotation, m (sensor axes)
    lever_A: np.ndarray        # (B, 3, 3) the lever fit's normal equations
    lever_b: np.ndarray        # (B, 3)
    rest_gyr: np.ndarray       # (B, 3) 0.5 s means for rest detection
    rest_acc: np.ndarray       # (B, 3)
    rest_time: np.ndarray      # (B,) how long the segment has been at rest, s
    field_norm: np.ndarray     # (B,) learned undisturbed field norm, uT
    field_dip: np.ndarray      # (B,) and dip, deg
    r_acc: np.ndarray          # (B,) accelerometer std used by the last update
    r_mag: np.ndarray          # (B,) magnetometer std used by the last update
    lam: np.ndarray            # (B,) fading factor
    flags: np.ndarray          # (B,) uint8 FLAG_* of the last update
    last_gyr: np.ndarray       # (B, 3) the newest gyro sample consumed, rad/s
    initialised: np.ndarray    # (B,) bool

    @classmethod
    def zeros(cls, n: int, ns: int, ridge: np.ndarray) -> "Zhu2004State":
        z3 = lambda: np.zeros((n, 3))   # noqa: E731
        z = lambda: np.zeros(n)         # noqa: E731
        return cls(x=np.zeros((n, ns)), P=np.repeat(np.eye(ns)[None], n, axis=0), acc_lpf=z3(), acc_lpf_rate=z3(),
                   lever=z3(), lever_A=np.repeat(ridge[None], n, axis=0), lever_b=z3(), rest_gyr=z3(),
                   rest_acc=z3(), rest_time=z(), field_norm=z(), field_dip=z(), r_acc=z(), r_mag=z(),
                   lam=np.ones(n), flags=np.zeros(n, dtype=np.uint8), last_gyr=z3(),
                   initialised=np.zeros(n, dtype=bool))

    def arrays(self) -> tuple:
        """The fields in order: the compiled step's state arguments (kept until a field is assigned)."""
        a = self.__dict__.get("_arrays")
        if a is None:
            a = self._arrays = tuple(getattr(self, f.name) for f in fields(self))
        return a

    def __setattr__(self, name, value):
        object.__setattr__(self, name, value)
        if name != "_arrays":
            object.__setattr__(self, "_arrays", None)


def _state(name: str, doc: str):
    """The filter's view of one field of its :class:`Zhu2004State` (for diagnostics and tests); assigning
    to it writes into the state's array, in place."""
    def put(self, value):
        getattr(self.state, name)[...] = value
    return property(lambda self: getattr(self.state, name), put, doc=doc)


class Zhu2004:
    """Batched filter for B segments: tunables in ``p`` (:class:`Zhu2004Params`), what the step derives from
    them in ``coef`` (:class:`Zhu2004Coefficients`), the evolving state in ``state``
    (:class:`Zhu2004State`), whose fields are also exposed for diagnostics: ``x`` (B,6) or (B,9) with the
    bias, ``P`` (B,n,n), ``r_acc``/``r_mag`` (B,) the measurement stds used for the last update, ``lam``
    (B,) fading factor, ``field_norm``/``field_dip`` (B,) the learned undisturbed field, ``acc_lpf`` (B,3)
    the low-passed accelerometer, m/s^2, and ``lever`` (B,3) the fitted lever arm, m.

    ``compiled`` chooses the compiled step (isptrack.kernels) or the numpy reference once, for this object
    (default: ``kernels.ENABLED`` at construction). Both update the state arrays in place."""

    x = _state("x", "(B, ns) state [g; H(; b)]")
    P = _state("P", "(B, ns, ns) covariance")
    flags = _state("flags", "(B,) uint8 FLAG_* of the last update")
    r_acc = _state("r_acc", "(B,) accelerometer std of the last update")
    r_mag = _state("r_mag", "(B,) magnetometer std of the last update")
    lam = _state("lam", "(B,) fading factor")
    field_norm = _state("field_norm", "(B,) learned field norm, uT")
    field_dip = _state("field_dip", "(B,) learned dip, deg")
    acc_lpf = _state("acc_lpf", "(B, 3) low-passed accelerometer, m/s^2")
    lever = _state("lever", "(B, 3) lever arm, m")
    rest_time = _state("rest_time", "(B,) time at rest, s")
    last_gyr = _state("last_gyr", "(B, 3) newest gyro sample consumed, rad/s")
    initialised = _state("initialised", "(B,) bool")

    def __init__(self, n: int, params: Zhu2004Params = Zhu2004Params(), rate_hz: float = 100.0,
                 compiled: bool | None = None):
        self.n = n
        self.p = params
        self.coef = Zhu2004Coefficients.from_params(params)
        self.rate = rate_hz
        self.compiled = kernels.use(compiled)
        ns = 9 if params.estimate_bias else 6
        self.ns = ns
        self._ridge = np.eye(3) * params.lever_ridge_s4
        self.state = Zhu2004State.zeros(n, ns, self._ridge)
        self._all = np.ones(n, dtype=bool)
        self._all_init = False
        self._F = np.zeros((n, ns, ns))
        if ns == 9:
            self._F[:, 6:, 6:] = np.eye(3)
        self._d3 = np.arange(6, 9)
        self._i3 = np.arange(3)
        self._noflags = np.zeros(n, dtype=np.uint8)
        self._ones = np.ones(n)
        self._eye6 = np.eye(6)
        self._eye_b = np.repeat(np.eye(ns)[None], n, axis=0)
        self._eye3_b = np.repeat(np.eye(3)[None], n, axis=0)
        self._zeros3_b, self._zeros_b = np.zeros((n, 3)), np.zeros(n)    # matrix()'s rates and interval: none
        self._eye3 = np.eye(3)

    @property
    def bias(self) -> np.ndarray:
        """Gyro bias estimate (B, 3), rad/s (zeros without bias states)."""
        return self.x[:, 6:9] if self.ns == 9 else np.zeros((self.n, 3))

    def _base_std(self, dt):
        p = self.p
        rate = 1.0 / dt
        a = np.sqrt(p.acc_noise_mps2_rthz**2 * rate + p.acc_motion_std_mps2**2)
        m = p.mag_noise_ut_rthz * np.sqrt(rate)
        return a, m

    def _init(self, acc, mag, m):
        self.x[m] = 0.0
        self.x[m, :3] = acc[m]
        self.x[m, 3:6] = mag[m]
        a, mm = self._base_std(1.0 / self.rate)
        self.P[m] = 0.0
        self.P[m, :6, :6] = np.diag(np.r_[np.full(3, max(a, 0.5) ** 2), np.full(3, max(mm, 1.0) ** 2)])
        if self.ns == 9:
            self.P[m, 6:, 6:] = np.eye(3) * self.p.bias0_rps**2
        st = self.state
        st.acc_lpf[m] = acc[m]
        st.acc_lpf_rate[m] = 0.0
        self.lever[m] = 0.0
        st.lever_A[m] = self._ridge
        st.lever_b[m] = 0.0
        st.rest_acc[m] = acc[m]
        st.rest_gyr[m] = 0.0
        st.rest_time[m] = 0.0
        g = np.linalg.norm(acc[m], axis=-1) + 1e-12
        h = np.linalg.norm(mag[m], axis=-1) + 1e-12
        self.field_norm[m] = h
        self.field_dip[m] = np.degrees(np.arcsin(np.clip(-(acc[m] * mag[m]).sum(-1) / (g * h), -1, 1)))
        self.initialised |= m

    def reset(self, mask, acc, mag) -> None:
        """Start the segments of ``mask`` (B,) afresh from the accelerometer and magnetometer samples
        ``acc``, ``mag`` (B, 3), keeping their gyro-bias estimates: the recovery after a lost track."""
        m = np.asarray(mask, dtype=bool)
        if not m.any():
            return
        acc = np.asarray(acc, dtype=float)
        mag = np.asarray(mag, dtype=float)
        xb = self.x[m, 6:].copy()
        Pb = self.P[m, 6:, 6:].copy()
        self._init(acc, mag, m)
        self.x[m, 6:] = xb
        self.P[m, 6:, 6:] = Pb

    def turn_sensor(self, mask, R) -> None:
        """Turn the orientation of the segments of ``mask`` (B,) bool by R (k, 3, 3), one per segment of the
        mask, in the sensor's own axes (R_world_sensor <- R_world_sensor R^T): the state's gravity and field
        vectors, and the accelerometer's low-pass that lives in the same axes, become R times themselves. A
        rotation the gyro missed (it saturated), found from outside (isptrack.tracker)."""
        m = np.asarray(mask, dtype=bool)
        st = self.state
        for name in ("acc_lpf", "acc_lpf_rate", "rest_acc"):
            a = getattr(st, name)
            a[m] = (R @ a[m][:, :, None])[:, :, 0]
        x = self.x
        x[m, :3] = (R @ x[m, :3, None])[:, :, 0]
        x[m, 3:6] = (R @ x[m, 3:6, None])[:, :, 0]

    def turn_heading(self, angle) -> None:
        """Turn every segment's orientation by ``angle`` (B,) rad about the world's vertical (R_world_sensor
        <- R_z(angle) R_world_sensor), the state's field vector rotated about its gravity: a heading set
        from outside (the joints, isptrack.tracker)."""
        a = np.asarray(angle, dtype=float)
        if self.compiled:
            kernels.zhu_turn_heading(self.x, kernels.arg(a))
            return
        g = self.x[:, :3]
        u = g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)
        self.x[:, 3:6] = (rot.rot_axis_angle(u, -a) @ self.x[:, 3:6, None])[:, :, 0]

    @staticmethod
    def _put(dst, new, run, full):
        """Write ``new`` into the state array ``dst`` in place, in the rows of the segments that ran."""
        if full:
            dst[...] = new
        else:
            np.copyto(dst, new, where=run.reshape((-1,) + (1,) * (dst.ndim - 1)))

    def _lever_matrix(self, w, w_dot, n):
        """M (B, 3, 3) with M r = mean of w x (w x r) + w_dot x r: the acceleration of a sensor at r from a
        centre of rotation, averaged over the rates w (B, K, 3) rad/s (zero past each segment's n (B,)
        samples) with the mean derivative w_dot (B, 3) rad/s^2."""
        M = (np.swapaxes(w, 1, 2) @ w) * (1.0 / n)[:, None, None]       # mean w w^T
        M[:, self._i3, self._i3] -= ((w * w).sum((1, 2)) / n)[:, None]   # minus mean |w|^2 I
        return M + rot.skew(w_dot)

    def _start(self, gyr, acc, mag, mask):
        m = self._all if mask is None else np.asarray(mask, dtype=bool)
        if self._all_init:                           # the steady state: nothing left to initialise
            return m, m
        new = m & ~self.initialised
        if new.any():
            self._init(acc, mag, new)
            self.last_gyr[new] = gyr[new]
        self._all_init = bool(self.initialised.all())
        return m, m & ~new

    def update(self, gyr, acc, mag, dt, mask=None):
        gyr = np.asarray(gyr, dtype=float)
        acc = np.asarray(acc, dtype=float)
        mag = np.asarray(mag, dtype=float)
        m, run = self._start(gyr, acc, mag, mask)
        if not run.any():
            return
        dt = np.asarray(dt, dtype=float)
        if dt.shape != (self.n,):
            dt = np.full(self.n, dt)
        if self.compiled:
            return self._update_compiled(gyr[:, None], acc[:, None], mag[:, None], dt[:, None], m, run)
        c = self.p.gyr_prev_weight                            # rate over the interval
        w = gyr - self.bias if c == 0 else (1.0 - c) * gyr + c * self.last_gyr - self.bias
        M = None
        if self.p.lever_tau_s > 0:
            M = self._lever_matrix(w[:, None], (gyr - self.last_gyr) / dt[:, None], self._ones)
        if m is self._all:
            self.last_gyr[:] = gyr
        else:
            self.last_gyr[m] = gyr[m]
        Phi = rot.rotvec_to_matrix(w * (-dt)[:, None])
        self._step(Phi, dt, acc, mag, run, self._ones, gyr, M)

    def update_many(self, gyr, acc, mag, dt, counts):
        """Consume up to K samples per segment in one Kalman step: (B, K, 3) arrays, dt (B, K), counts
        (B,) valid samples per segment. The gyro is integrated exactly sample by sample; the accelerometer
        and magnetometer samples are rotated into the last sample's frame and averaged (their noise
        shrinks accordingly), so the cost no longer grows with the ISPs' rate."""
        gyr = np.asarray(gyr, dtype=float)
        acc = np.asarray(acc, dtype=float)
        mag = np.asarray(mag, dtype=float)
        counts = np.asarray(counts)
        K = gyr.shape[1]
        if K == 1:
            return self.update(gyr[:, 0], acc[:, 0], mag[:, 0], dt[:, 0], counts > 0)
        have = counts > 0
        _, run = self._start(gyr[:, 0], acc[:, 0], mag[:, 0], have)
        if self.compiled:
            return self._update_compiled(gyr, acc, mag, dt, counts, run)
        B = self.n
        on = np.arange(K)[None, :] < counts[:, None]                       # (B, K)
        w, Phis = self._rates(gyr, dt, on)
        z_all = np.concatenate([acc, mag], axis=2).reshape(B, K, 2, 3) * on[:, :, None, None]
        C = Phis[:, 0]
        zs = z_all[:, 0]
        for k in range(1, K):
            Pk = Phis[:, k]
            C = Pk @ C
            zs = zs @ np.swapaxes(Pk, 1, 2) + z_all[:, k]   # the measurements so far, in sample k's frame
        zs = zs.reshape(B, 6)
        idx = np.maximum(counts - 1, 0)
        last = np.where(have[:, None], gyr[np.arange(B), idx], self.last_gyr)
        T = np.maximum(np.where(on, dt, 0.0).sum(axis=1), 1e-6)
        nz = np.maximum(counts, 1).astype(float)
        M = None
        if self.p.lever_tau_s > 0:
            # the lever acceleration is linear in M: its mean over the samples uses the mean of M
            M = self._lever_matrix(w * on[:, :, None], (last - self.last_gyr) / T[:, None], nz)
        self.last_gyr[:] = last
        z = zs / nz[:, None]
        gm = (gyr * on[:, :, None]).sum(1) / nz[:, None]
        self._step(C, T, z[:, :3], z[:, 3:], run, nz, gm, M)

    def update_rows(self, rows, dt, counts):
        """:meth:`update_many` from the tracker's rows (B, K, WIDTH, isptrack.rows; K > 1), dt (B, K), counts
        (B,): compiled, in one call (``kernels.zhu_update``: no copies of the sensors' columns); the numpy
        reference otherwise."""
        counts = np.asarray(counts)
        if not self.compiled:
            return self.update_many(rows[:, :, GYR], rows[:, :, ACC], rows[:, :, MAG], dt, counts)
        if self._all_init:                  # the steady state (_start's first branch), without its three views
            run = counts > 0
        else:
            _, run = self._start(rows[:, 0, GYR], rows[:, 0, ACC], rows[:, 0, MAG], counts > 0)
        a = kernels.arg
        kernels.zhu_update(a(rows), a(dt), a(counts, np.int64), a(run, np.bool_), self.coef.gyr_prev_weight,
                           self.p.lever_tau_s > 0, self.coef, self._ridge, self._eye3_b, *self.state.arrays())

    def _rates(self, gyr, dt, on, last_gyr=None):
        """Rates over each sample interval (B, K, 3), bias removed, and each interval's transition
        exp(-[w dt]x) (B, K, 3, 3); padded samples (``on`` False) get the identity."""
        c = self.p.gyr_prev_weight
        if c == 0:
            w = gyr - self.bias[:, None]
        else:
            last = self.last_gyr if last_gyr is None else last_gyr
            prev = np.concatenate([last[:, None], gyr[:, :-1]], axis=1)
            w = (1.0 - c) * gyr + c * prev - self.bias[:, None]
        # every interval's rotation in one call; padded samples get dt = 0, the identity
        return w, rot.rotvec_to_matrix(w * (-np.where(on, dt, 0.0))[:, :, None])

    def transition(self, gyr, dt, counts, last_gyr=None):
        """The gyro prediction alone, the state untouched: the transition C (B, 3, 3) that carries
        sensor-frame vectors over up to K samples per segment (gyr (B, K, 3) rad/s, dt (B, K) s, counts
        (B,)), so that ``matrix(dt_ahead, pre=C, gyr=newest)`` is the orientation after them. ``last_gyr``
        (B, 3): the sample before the first (for ``gyr_prev_weight``; default the filter's last)."""
        gyr = np.asarray(gyr, dtype=float)
        if self.compiled and self.p.gyr_prev_weight == 0:
            C = np.empty((self.n, 3, 3))
            a = kernels.arg
            kernels.chain_transitions(a(gyr - self.bias[:, None]), a(dt), a(counts, np.int64), C)
            return C
        on = np.arange(gyr.shape[1])[None, :] < np.asarray(counts)[:, None]
        return rot.chain(self._rates(gyr, dt, on, last_gyr)[1])

    def _step(self, Phi, dt, acc, mag, run, navg, gyr, M=None):
        """Predict over ``dt`` (B,) with the transition ``Phi`` (B,3,3), then update with the (averaged over
        ``navg`` samples) measurement; ``M`` (B,3,3) maps the lever arm to its acceleration."""
        if self.compiled:
            return self._step_compiled(Phi, dt, acc, mag, run, navg, gyr, M)
        p, c, st, put = self.p, self.coef, self.state, self._put
        B, ns = self.n, self.ns
        full = bool(run.all())
        X = self.x[:, :6].reshape(B, 2, 3)
        Xp = X @ np.swapaxes(Phi, 1, 2)                                      # rows: Phi g, Phi H
        if ns == 6:
            x_pred = Xp.reshape(B, 6)
        else:
            x_pred = np.concatenate([Xp.reshape(B, 6), self.x[:, 6:]], axis=1)
        F = self._F
        F[:, :3, :3] = Phi
        F[:, 3:6, 3:6] = Phi
        if ns == 9:
            F[:, :6, 6:] = (Phi[:, None] @ rot.skew(X)).reshape(B, 6, 3) * (-dt)[:, None, None]
        FPF = F @ self.P @ np.swapaxes(F, 1, 2)
        # Q = s^2 dt V V^T with V = [[g]x; [H]x]; its blocks [a]x [b]x^T = (a.b) I - b a^T, at once
        D = Xp @ np.swapaxes(Xp, 1, 2)                                        # (B, 2, 2): g.g, g.H, H.H
        u = Xp.reshape(B, 6)
        Q = (D[:, :, None, :, None] * _EYE3_5) - \
            (u[:, :, None] * u[:, None, :]).reshape(B, 2, 3, 2, 3).transpose(0, 1, 4, 3, 2)
        Q = Q.reshape(B, 6, 6) * (p.gyr_noise_rps_rthz**2 * dt)[:, None, None]
        if ns == 6:
            Pp = Q
        else:
            Pp = np.zeros_like(FPF)
            Pp[:, :6, :6] = Q
            Pp[:, self._d3, self._d3] += (p.bias_rw_rps_rts**2 * dt)[:, None]
        # --- measurement noise: the per-sample white noise at the samples' own rate (dt / navg) shrinks
        # with the average of navg samples, and so does the linear-acceleration allowance
        a_base = np.sqrt(c.acc_w2 / dt + c.acc_m2 / navg)
        m_base = np.sqrt(c.mag_w2 / dt)
        acc_raw = acc
        if M is not None:
            # a sensor at r from a centre of rotation feels w x (w x r) + w_dot x r = M r on top of gravity:
            # fit r to the accelerometer's departure from the predicted gravity (ridge regression with
            # exponential forgetting; only fast rotation makes M large enough to teach it), then remove it
            a = np.minimum(1.0, dt / p.lever_tau_s)
            if not full:
                a = a * run
            Mt = np.swapaxes(M, 1, 2)
            st.lever_A += a[:, None, None] * (Mt @ M + self._ridge - st.lever_A)
            st.lever_b += a[:, None] * ((Mt @ (acc - x_pred[:, :3])[:, :, None])[:, :, 0] - st.lever_b)
            st.lever[:] = np.linalg.solve(st.lever_A, st.lever_b[:, :, None])[:, :, 0]
            acc = acc - (M @ self.lever[:, :, None])[:, :, 0]
        if p.acc_lpf_s > 0:
            # gravity is constant in the gyro-stabilised frame, linear acceleration averages out there: a
            # second-order Butterworth low-pass, y'' = wc^2 (x - y) - sqrt(2) wc y', in state-space form so
            # that its two states (the output and its rate, both vectors that turn with the sensor) keep their
            # meaning when the step changes; semi-implicit Euler (wc dt < 0.03 at 20 Hz)
            turned = np.stack([st.acc_lpf, st.acc_lpf_rate], 1) @ np.swapaxes(Phi, 1, 2)
            k2, k1 = c.lpf_k2, c.lpf_k1
            d = dt[:, None]
            v = turned[:, 1] + d * (k2 * (acc - turned[:, 0]) - k1 * turned[:, 1])
            lp = turned[:, 0] + d * v
            put(st.acc_lpf_rate, v, run, full)
            put(st.acc_lpf, lp, run, full)
            acc = lp
        if p.rest_bias:
            a = np.minimum(1.0, dt / 0.5)[:, None]
            put(st.rest_gyr, st.rest_gyr + a * (gyr - st.rest_gyr), run, full)
            put(st.rest_acc, st.rest_acc + a * (acc - st.rest_acc), run, full)
            dg, da = gyr - st.rest_gyr, acc - st.rest_acc
            still = ((dg * dg).sum(-1) < c.rest_gyr2) & ((da * da).sum(-1) < c.rest_acc2)
            put(st.rest_time, np.where(still, st.rest_time + dt, 0.0), run, full)
        z = np.concatenate([acc, mag], axis=1)
        nu = z - x_pred[:, :6]
        if p.mag_heading_only:
            # only the horizontal part of the field's innovation: the vertical part would tilt
            u = x_pred[:, :3] / np.maximum(np.sqrt((x_pred[:, :3] ** 2).sum(-1)), 1e-9)[:, None]
            nu[:, 3:] -= (nu[:, 3:] * u).sum(-1)[:, None] * u
        if p.adaptive:
            g = x_pred[:, :3]
            a_dev = np.sqrt(((acc - g) ** 2).sum(-1))
            # the allowances are densities referred to 100 Hz, so that trust per second of data does not
            # grow with the sample rate (dt is the interval this update covers)
            ref = np.sqrt(0.01 / dt)
            a_std = np.sqrt(a_base**2 + (p.acc_reject_gain * a_dev * ref) ** 2)
            hn = np.sqrt((mag * mag).sum(-1))
            gn = np.sqrt((g * g).sum(-1))
            # dip against the estimated gravity, not the raw accelerometer (which carries motion)
            dip = np.degrees(np.arcsin(np.minimum(1.0, np.maximum(-1.0, -(g * mag).sum(-1) / (gn * hn + 1e-12)))))
            n_dev = np.abs(hn - self.field_norm)
            d_dev = np.abs(dip - self.field_dip)
            m_std = np.sqrt(m_base**2 + ((p.mag_reject_gain * n_dev) ** 2 + (p.mag_dip_reject_gain * d_dev) ** 2)
                            * ref**2)
            mag_bad = m_std > p.flag_ratio * m_base
            acc_bad = (a_std > p.flag_ratio * a_base) & \
                (((acc_raw - g) ** 2).sum(-1) > p.acc_flag_mps2 ** 2)
            flags = (acc_bad * FLAG_ACC + mag_bad * FLAG_MAG).astype(np.uint8)
            # learn the undisturbed field slowly, only while it looks undisturbed and acc is quiet
            k = np.where(~mag_bad & (a_dev < 0.5), np.minimum(1.0, dt / p.field_learn_s), 0.0) * run
            st.field_norm += k * (hn - st.field_norm)
            st.field_dip += k * (dip - st.field_dip)
        else:
            a_std, m_std = a_base, m_base            # (B,): dt is (B,)
            flags = self._noflags
        r2 = np.empty((B, 6))
        r2[:, :3] = (a_std**2)[:, None]
        r2[:, 3:] = (m_std**2)[:, None]
        if p.fading:
            # innovation-based fading factor: lambda = tr(nu nu^T - R) / tr(F P F^T + Q), clipped
            num = (nu * nu - r2).sum(-1)
            den = np.trace(FPF[:, :6, :6], axis1=1, axis2=2) + np.trace(Pp[:, :6, :6], axis1=1, axis2=2)
            lam = np.clip(num / np.maximum(den, 1e-12), 1.0, p.fading_max)
            flags = flags | ((lam > 1.0 + 1e-9) * FLAG_FADING).astype(np.uint8)
            Pp += FPF * lam[:, None, None]
        else:
            lam = self._ones
            Pp += FPF
        # --- update with the identity measurement of [g; H]: K = P H^T (H P H^T + R)^-1
        S = Pp[:, :6, :6] + r2[:, :, None] * self._eye6
        K = Pp[:, :, :6] @ np.linalg.inv(S)                                   # (B, ns, 6); S is 6x6, SPD
        if p.mag_heading_only:
            # the field never corrects gravity, and corrects the bias only about the vertical
            K[:, :3, 3:] = 0.0
            if ns == 9:
                K[:, 6:, 3:] = u[:, :, None] * (u[:, None, :] @ K[:, 6:, 3:])
            x_new = x_pred + (K @ nu[:, :, None])[:, :, 0]
            IKH = self._eye_b.copy()
            IKH[:, :, :6] -= K
            P_new = IKH @ Pp @ np.swapaxes(IKH, 1, 2) + (K * r2[:, None, :]) @ np.swapaxes(K, 1, 2)
        else:
            x_new = x_pred + (K @ nu[:, :, None])[:, :, 0]
            P_new = Pp - K @ Pp[:, :6, :]
        if p.rest_bias and ns == 9 and (st.rest_time > p.rest_s).any():
            # at rest the mean gyro is the bias: a direct measurement of the bias states
            rest = (st.rest_time > p.rest_s) & run
            Sb = P_new[:, 6:, 6:] + self._eye3 * np.where(rest, p.rest_bias_std_rps**2, 1e12)[:, None, None]
            Kb = P_new[:, :, 6:] @ np.linalg.inv(Sb)                          # (B, 9, 3)
            nb = np.where(rest[:, None], st.rest_gyr - x_new[:, 6:], 0.0)
            x_new = x_new + (Kb @ nb[:, :, None])[:, :, 0]
            P_new = P_new - Kb @ P_new[:, 6:, :]
        P_new = 0.5 * (P_new + np.swapaxes(P_new, 1, 2))
        for dst, new in ((st.x, x_new), (st.P, P_new), (st.r_acc, a_std), (st.r_mag, m_std), (st.lam, lam),
                         (st.flags, flags)):
            put(dst, new, run, full)

    def _update_compiled(self, gyr, acc, mag, dt, counts, run):
        """:meth:`update_many` (and :meth:`update`, K = 1) in two compiled calls: gathering, then the step."""
        B = self.n
        C, T, z, gm = np.empty((B, 3, 3)), np.empty(B), np.empty((B, 6)), np.empty((B, 3))
        last, nz, M = np.empty((B, 3)), np.empty(B), np.empty((B, 3, 3))
        a = kernels.arg
        kernels.zhu_gather(a(gyr), a(acc), a(mag), a(dt), a(counts, np.int64), a(self.bias), a(self.last_gyr),
                           self.coef.gyr_prev_weight, C, T, z, gm, last, nz, M)
        self.last_gyr[:] = last
        self._step(C, T, z[:, :3], z[:, 3:], run, nz, gm, M if self.p.lever_tau_s > 0 else None)

    def _step_compiled(self, Phi, dt, acc, mag, run, navg, gyr, M):
        """:meth:`_step` in one compiled call (isptrack.kernels), the state updated in place."""
        a, n = kernels.arg, self.n
        kernels.zhu_step(a(Phi), a(_lanes(dt, n)), a(acc), a(mag), a(run, np.bool_), a(_lanes(navg, n)), a(gyr),
                         self._eye3_b if M is None else a(M), M is not None, self.coef, self._ridge,
                         *self.state.arrays())

    def run(self, gyr, acc, mag, dt) -> tuple[np.ndarray, np.ndarray]:
        """The batch API: :meth:`update` with every lane at every sample of whole recordings, gyr, acc, mag
        (N, B, 3) rad/s, m/s^2, uT, dt (N, B) s. Returns the orientation after each sample as quaternions
        sensor -> world (N, B, 4) [w, x, y, z] and the flags (N, B). Compiled: one call for all of it
        (kernels.zhu_batch); numpy: sample by sample. The same results either way (tests)."""
        gyr, acc, mag = (np.asarray(v, dtype=float) for v in (gyr, acc, mag))
        dt = np.asarray(dt, dtype=float)
        N, B = gyr.shape[:2]
        q = np.empty((N, B, 4))
        fl = np.empty((N, B), dtype=np.uint8)
        k = 0
        while k < N and not self._all_init:           # initialisation (the first sample) in Python
            self.update(gyr[k], acc[k], mag[k], dt[k])
            q[k], fl[k] = self.quat(), self.flags
            k += 1
        if k == N:
            return q, fl
        if self.compiled:
            a = kernels.arg
            kernels.zhu_batch(a(gyr[k:]), a(acc[k:]), a(mag[k:]), a(dt[k:]), self.p.lever_tau_s > 0, self.coef,
                              self._ridge, self._eye3_b, *self.state.arrays(), q[k:], fl[k:])
            return q, fl
        for j in range(k, N):
            self.update(gyr[j], acc[j], mag[j], dt[j])
            q[j], fl[j] = self.quat(), self.flags
        return q, fl

    def matrix(self, dt_ahead=None, pre=None, gyr=None) -> np.ndarray:
        """R_world_sensor (B,3,3); ``dt_ahead`` (s, scalar or (B,)) propagates with the last gyro (or
        ``gyr`` (B, 3), rad/s), after the transition ``pre`` (B, 3, 3) from :meth:`transition` of samples
        the filter has not consumed yet. The state is not changed."""
        if dt_ahead is None and pre is None:
            if self.compiled:       # the kernel's TRIAD, propagated by nothing (1.9 us against numpy's 55)
                out = np.empty((self.n, 3, 3))
                kernels.zhu_orientation(self.x, self._zeros3_b, self._zeros_b, self._eye3_b, False, out)
                return out
            return rot.triad(self.x[:, :3], self.x[:, 3:6])
        w = (self.last_gyr if gyr is None else gyr) - self.bias
        if self.compiled:
            out = np.empty((self.n, 3, 3))
            a = kernels.arg
            ahead = a(_lanes(0.0 if dt_ahead is None else dt_ahead, self.n))
            kernels.zhu_orientation(self.x, a(w), ahead, self._eye3_b if pre is None else a(pre), pre is not None,
                                    out)
            return out
        Phi = rot.rotvec_to_matrix(-w * np.asarray(0.0 if dt_ahead is None else dt_ahead, dtype=float)[..., None])
        if pre is not None:
            Phi = Phi @ pre
        X = self.x[:, :6].reshape(self.n, 2, 3) @ np.swapaxes(Phi, 1, 2)   # rows: Phi g, Phi h
        return rot.triad(X[:, 0], X[:, 1])

    def quat(self, dt_ahead=None, pre=None, gyr=None) -> np.ndarray:
        return rot.quat_from_matrix(self.matrix(dt_ahead, pre, gyr))


@dataclass(frozen=True)
class BiasParams(Zhu2004Params):
    """Tunables of :class:`Zhu2004Bias` (the fading memory is off: the bias state removes the lag and
    drift it was meant to cure)."""

    fading: bool = False
    estimate_bias: bool = True


class Zhu2004Bias(Zhu2004):
    """The paper's filter with the gyro bias b as three more states: S = [g; H; b] (9,).

    A world-fixed vector seen from the sensor obeys dv/dt = -(omega - b) x v, so over a sample interval
    v <- Phi v with Phi = exp(-[(omega - b) dt]x), and a bias error db moves it by -Phi [v]x db dt: that
    is the coupling that makes b observable from the accelerometer (tilt axes) and the magnetometer
    (heading axis). The measurement stays the identity on [g; H]; the noise adapts as in the fading
    variant. ``bias`` (B, 3) is the current estimate, rad/s.
    """

    def __init__(self, n: int, params: BiasParams = BiasParams(), rate_hz: float = 100.0,
                 compiled: bool | None = None):
        super().__init__(n, params, rate_hz, compiled)


@dataclass(frozen=True)
class RobustParams(BiasParams):
    """Tunables of :class:`Zhu2004Robust`."""

    acc_lpf_s: float = 2.5
    lever_tau_s: float = 1.0
    mag_heading_only: bool = True
    rest_bias: bool = True
    # one parameter set for every recording, chosen on the BROAD benchmark (bench/broad.py), the paper's
    # experiments (bench/bench_fusion.py) and its arm experiment (bench/bench_arm.py); see docs/fusion.md
    acc_noise_mps2_rthz: float = 0.01
    acc_reject_gain: float = 3.0
    mag_noise_ut_rthz: float = 2.0
    bias_rw_rps_rts: float = 1e-4


class Zhu2004Robust(Zhu2004):
    """The default: the paper's [g; H] Kalman filter with gyro-bias states (as :class:`Zhu2004Bias`) and
    three robustness measures for real recordings:

    - the accelerations of a lever arm about a centre of rotation (``lever``, m, fitted online over
      ``lever_tau_s``) are removed from the accelerometer;
    - gravity is measured by the accelerometer low-passed in the gyro-stabilised frame (a second-order
      Butterworth, ``acc_lpf_s``): gravity is constant there while linear acceleration averages out, so
      motion barely tilts it;
    - the magnetometer corrects heading only: its innovation is projected on the horizontal plane and its
      gain on gravity is zero (on the bias, only about the vertical), so a magnet never tilts a segment;
    - at rest (gyro and accelerometer within ``rest_gyr_rps``/``rest_acc_mps2`` of their 0.5 s means for
      ``rest_s``), the mean gyro measures the bias directly, which converges in seconds.
    """

    def __init__(self, n: int, params: RobustParams = RobustParams(), rate_hz: float = 100.0,
                 compiled: bool | None = None):
        super().__init__(n, params, rate_hz, compiled)
