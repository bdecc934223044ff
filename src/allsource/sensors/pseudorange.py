"""GNSS pseudo-range and delta-range (pseudo-range rate, Doppler).

Pseudo-range, type "pseudorange". One reading per satellite:
    value = [rho_m, sat_e, sat_n, sat_u]
the pseudo-range (m, satellite clock, ionosphere and troposphere already
corrected) and the satellite position in the navigation frame at transmit
time (m; the source applies the Earth-rotation correction when it converts
from ECEF, see geodesy.py). The receiver clock is this sensor's
bias block, one per state with a reading: [bias_m, drift_mps] (c * clock offset, c * clock rate),
chained by the two-state clock model (white frequency noise `clock_bias_rw`,
random-walk frequency noise `clock_drift_rw`). A constellation on another's
receiver clock, `params: {clock: <pseudorange sensor id>}`, puts its ranges
on that sensor's clock blocks and its own blocks hold its inter-system bias
[isb_m] (a random walk, `isb_rw`): one oscillator, one drift, per receiver.

Delta-range, type "delta_range". One reading per satellite:
    value = [range_rate_mps, sat_e, sat_n, sat_u, sat_ve, sat_vn, sat_vu (, w_x, w_y, w_z)]
the pseudo-range rate (m/s, = -wavelength * Doppler), the satellite
position and velocity, and optionally the body angular rate (rad/s, from
the IMU, as GTSAM's DopplerFactorArm takes it) for the lever-arm velocity
w x arm; without it that term is neglected (0.2 m/s for a 0.5 m arm in a
0.4 rad/s turn: give the rate, or inflate sigma_mps). It shares the receiver clock drift with the
pseudo-range sensor named by `params: {clock: <sensor id>}` in the rig: its
factors sit on that sensor's clock blocks (created on the delta-range's
states too). Without `params.clock`, or when the named sensor is not in the
rig, it keeps a clock block of its own (with its own clock noise settings)
and says so in the log.

Both wrap their noise in the rig's robust loss (multipath and NLOS outliers).
A pseudo-range sensor can instead take `params.mixture` (noise/scalar_mixture.py):
the residual, in units of each reading's sigma, as a Gaussian mixture whose
components (default: a line-of-sight (0.8, 0, 1) and a biased NLOS (0.2, 2, 5),
none narrower than the reading's own sigma) are refitted by EM to the sensor's
own recent residuals as the run goes.
A reading's `covariance`, when given, must be len(value)^2 long; only its
[0, 0] entry (the range or rate variance) is used, the satellite data being
taken as exact.

Simulated (the sky: gnss_sim.py): the satellites of a circular-orbit
constellation above the elevation mask, sim.truth satellites (int: the N
highest, default 8; or a list of numbers 0..23) and elevation_mask_deg (10);
the receiver clock of the clock sensor (`params.clock` followed to its end,
else its own), shared by every model that names it, plus sim.truth
inter_system_bias_m (30) for a pseudo-range on another's clock;
outlier_rate / outlier_m [lo, hi] gives exactly that fraction of the
pseudo-ranges a positive NLOS delay lo..hi. A delta-range sensor with a lever arm also reports the true body
angular rate (for w x arm).
"""

from __future__ import annotations

import logging
from collections import Counter

import gtsam
import numpy as np
from pydantic import Field

from ..factors.gnss import (clock_between_factor, mixture_pseudorange_factor, pseudorange_factor,
                           range_rate_factor)
from ..noise.scalar_mixture import parse_mixture
from ..api import BiasBlock, NoiseParams, Reject, SensorInfo, SensorPlugin
from ..sim_api import body_rate, emit, sample_times, scalar_outliers
from . import gnss_sim

log = logging.getLogger(__name__)

_MIN_SAT_RANGE_M = 1e5  # a "satellite" closer than this is a corrupted record


class ClockNoise(NoiseParams):
    clock_bias_prior_m: float = Field(1e4, gt=0, description="sigma of the initial clock bias, m")
    clock_drift_prior_mps: float = Field(10.0, gt=0, description="sigma of the initial clock drift, m/s")
    clock_bias_rw: float = Field(0.1, gt=0, description="white frequency noise, m/sqrt(s)")
    clock_drift_rw: float = Field(0.01, gt=0, description="random-walk frequency noise, m/s/sqrt(s)")


def clock_block(n: ClockNoise) -> BiasBlock:
    return BiasBlock(
        initial=np.zeros(2),
        prior=lambda k: gtsam.PriorFactorVector(
            k, np.zeros(2), gtsam.noiseModel.Diagonal.Sigmas(np.array([n.clock_bias_prior_m,
                                                                         n.clock_drift_prior_mps]))),
        between=lambda a, b, dt: clock_between_factor(a, b, dt, n.clock_bias_rw, n.clock_drift_rw))


def _sigma_from(m, default: float) -> float:
    """The reading's own sigma (covariance [0, 0]) or the rig's."""
    c = m.covariance_matrix()
    return float(np.sqrt(c[0, 0])) if c is not None else default


def receiver_clock(config, rig) -> str:
    """The id of the pseudo-range sensor whose [bias, drift] blocks are the
    receiver clock of sensor `config`: its `params.clock`, followed to the
    sensor that names none (a constellation that shares another's clock), or
    its own id without one (or when the named sensor is not in the rig, said in
    the log)."""
    types = {s.id: s for s in rig.sensors}
    cid, seen = config.id, [config.id]
    while True:
        nxt = ((config if cid == config.id else types[cid]).params or {}).get("clock")
        if nxt is None:
            return cid
        if not isinstance(nxt, str):
            raise ValueError(f"sensor {cid!r}: params.clock must be a sensor id, got {nxt!r}")
        if nxt not in types:
            log.warning("sensor %r: clock sensor %r is not in the rig; using a clock of its own", cid, nxt)
            return cid
        if types[nxt].type != "pseudorange":
            raise ValueError(f"sensor {cid!r}: params.clock {nxt!r} is a {types[nxt].type!r} sensor, "
                             "not a pseudorange one")
        if nxt in seen:
            raise ValueError(f"sensor {config.id!r}: params.clock makes a loop ({' -> '.join(seen + [nxt])})")
        seen.append(nxt)
        cid = nxt


def isb_block(n: "PseudorangeNoise") -> BiasBlock:
    """The inter-system bias (m) of a constellation on another's receiver clock:
    a random walk (hardware delays drift with temperature, slowly)."""
    return BiasBlock(
        initial=np.zeros(1),
        prior=lambda k: gtsam.PriorFactorVector(k, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, n.isb_prior_m)),
        between=lambda a, b, dt: gtsam.BetweenFactorVector(
            a, b, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, n.isb_rw * np.sqrt(max(dt, 1e-6)))))


def _simulated_clock(truth, cfg, noise, sim, rig):
    """The true receiver clock of sensor `cfg` (`noise` its own ClockNoise)
    and, for a pseudo-range sensor on another's clock, its inter-system bias
    (m, sim.truth inter_system_bias_m, default 30)."""
    cid = cfg.id if rig is None else receiver_clock(cfg, rig)
    if cid == cfg.id:
        return gnss_sim.clock_truth(truth, cid, noise), 0.0
    clock = gnss_sim.clock_truth(truth, cid, PseudorangeSensor.validate_noise(rig.sensor(cid).noise))
    own = (cfg.params or {}).get("clock") is not None and cfg.type == "pseudorange"
    return clock, float(sim.truth.get("inter_system_bias_m", 30.0)) if own else 0.0


class _ClockUser:
    """Warm start of new clock blocks, so a robust loss does not take a clock
    offset of kilometres for an outlier. A component still at the block's
    initial 0 is predicted from the last block this plugin saw, else taken
    from this reading (bias for a pseudo-range, drift for a range rate). The
    clock factors are linear: this moves the starting point, not the answer."""

    def _init_clock(self):
        self._last: tuple[float, int] | None = None

    def _predicted_clock(self, ctx, t: float) -> float | None:
        """Clock bias (m) at t from the last block seen and its drift, if solved."""
        if self._last is None:
            return None
        tl, kl = self._last
        c = ctx.value(kl)
        if c is None:
            return None
        c = np.asarray(c, float).reshape(-1)
        if c[0] == 0.0:
            return None
        return float(c[0] + c[1] * (t - tl))

    def _warm_start(self, ctx, key: int, t: float, own: dict[int, float]) -> None:
        v = ctx.value(key)
        if v is None:
            return
        v = np.array(v, float).reshape(-1)
        pred = [None, None]
        if self._last is not None:
            tl, kl = self._last
            c = ctx.value(kl)
            if c is not None:
                c = np.asarray(c, float).reshape(-1)
                if c[0] != 0.0 and c[1] != 0.0:
                    pred[0] = c[0] + c[1] * (t - tl)
                if c[1] != 0.0:
                    pred[1] = c[1]
        changed = False
        for i in (0, 1):
            if v[i] == 0.0:
                g = pred[i] if pred[i] is not None else own.get(i)
                if g is not None:
                    v[i], changed = g, True
        if changed:
            ctx.insert_value(key, v)
        if self._last is None or t >= self._last[0]:
            self._last = (t, key)


class PseudorangeNoise(ClockNoise):
    sigma_m: float = Field(3.0, gt=0, description="pseudo-range noise, m")
    clock_jump_tolerance_m: float | None = Field(
        3000.0, gt=0, description="a receiver clock step: a reading whose residual against the predicted "
        "clock is a whole number of milliseconds (c * 1 ms = 299.79 km) to within this is repaired, one "
        "off by more than this but not a whole number is refused, and a step on which every reading of "
        "an epoch agrees is applied to the readings after it (None: no repair)")
    isb_prior_m: float = Field(1e4, gt=0, description="with params.clock: sigma of the initial inter-system bias, m")
    isb_rw: float = Field(0.01, gt=0, description="with params.clock: random walk of the inter-system bias, "
                          "m/sqrt(s)")


# in units of each reading's sigma: a line-of-sight and a biased (NLOS) component; the
# reading's stated sigma is a floor (on UrbanNav a free refit shrank it to 0.13 and the
# 3-sigma coverage to 40-67 %: residuals of a fitted graph understate errors correlated in time)
DEFAULT_MIXTURE = {"components": [(0.8, 0.0, 1.0), (0.2, 2.0, 5.0)], "min_sigma": 1.0}
MS_M = 299_792.458   # c * 1 ms: consumer receivers steer their clock in steps of whole milliseconds


class PseudorangeSensor(SensorPlugin, _ClockUser):
    noise_mixture = False
    noise_mixture_note = "use params.mixture, in units of each reading's sigma"
    type_name = "pseudorange"
    info = SensorInfo("unary", "global", ("position",), 3)
    Noise = PseudorangeNoise
    value_size = 4
    template_rate_hz = 1.0

    def __init__(self, config, rig):
        super().__init__(config, rig)
        self._arm = np.asarray(config.extrinsic.translation, float)
        self._init_clock()
        self.clock_jumps: list[tuple[float, float]] = []   # (time, milliseconds) of each step
        self.clock_faults: Counter[str] = Counter()   # what the clock-step repair did, by kind
        self._votes: tuple[float, list[float]] | None = None   # (epoch, each reading's offset, ms)
        self._epoch = None   # (the previous epoch's state, the current epoch's)
        self.adaptive = parse_mixture(config.params, DEFAULT_MIXTURE)
        # on another sensor's receiver clock, this sensor's own blocks are its inter-system bias
        self.clock_id = receiver_clock(config, rig)
        self.shares_clock = self.clock_id != self.id
        self._last_isb: int | None = None

    def _jump_at(self, t: float) -> float:
        """The receiver clock steps (m) up to time t, repaired."""
        return MS_M * sum(k for tj, k in self.clock_jumps if tj <= t)

    def _clock_offset(self, t: float, residual: float) -> float:
        """The repair (m) of one reading whose residual against the predicted
        clock is `residual`, its vote counted for its epoch. A whole, non-zero
        number of milliseconds is repaired in that reading alone; an offset
        larger than the tolerance but not whole is refused (Reject). The step
        itself is recorded (an event, applied to the readings after the epoch)
        only once a later epoch shows that every reading of this one moved by
        the same offset, as a receiver steering its clock moves them all: a
        partial epoch (some satellites' ranges a millisecond long) shifts no
        other reading."""
        tol = self.noise.clock_jump_tolerance_m
        if tol is None:
            return 0.0
        votes = self._votes[1] if t == self._votes[0] else []   # a late reading of a closed epoch: no vote
        k = round(residual / MS_M)
        if abs(residual) < tol:
            votes.append(0.0)
            return 0.0
        if k != 0 and abs(residual - k * MS_M) < tol:
            votes.append(float(k))
            return k * MS_M
        votes.append(residual / MS_M)
        self.clock_faults["offset not a whole millisecond, refused"] += 1
        raise Reject("pseudo-range off the predicted clock by a fraction of a millisecond",
                     f"{residual:.1f} m ({residual / MS_M:.3f} ms) at t={t:.3f}")

    def _open_epoch(self, t: float) -> None:
        """A reading of a later epoch closes the current one: its step is
        recorded when all its readings agree on it."""
        if self._votes is not None and t <= self._votes[0]:
            return
        self._close_epoch()
        self._votes = (t, [])

    def _close_epoch(self) -> None:
        if self._votes is None or not self._votes[1] or self.noise.clock_jump_tolerance_m is None:
            return
        t, votes = self._votes
        tol_ms = self.noise.clock_jump_tolerance_m / MS_M
        lead = votes[0]
        if lead == 0.0 or max(abs(v - lead) for v in votes) >= tol_ms:
            if any(v != 0.0 for v in votes):
                self.clock_faults["offset in part of an epoch, not a clock step"] += 1
            return
        whole = round(lead)
        step = float(whole) if abs(lead - whole) < tol_ms else float(np.median(votes))
        self.clock_jumps.append((t, step))
        self.clock_faults["clock step of the whole epoch"] += 1
        log.warning("%s: receiver clock step of %.4g ms at t=%.3f (all %d readings of the epoch), repaired",
                    self.id, step, t, len(votes))

    def check(self, m):
        if np.linalg.norm(m.value[1:4]) < _MIN_SAT_RANGE_M:
            return "satellite position closer than 100 km to the origin"
        if not 0.0 < m.value[0] < 1e9:
            return f"pseudo-range {m.value[0]:.1f} m out of range"
        return None

    def bias_block(self):
        return isb_block(self.noise) if self.shares_clock else clock_block(self.noise)

    def _isb(self, ctx, s, kc: int, offset) -> tuple[int | None, float]:
        """This state's inter-system bias key and value (None, 0 on a clock of
        its own), a new block warm-started from the last one, else from
        `offset()` (this reading's rho - range) less the receiver clock, once solved."""
        if not self.shares_clock:
            return None, 0.0
        ki = ctx.bias_key(self.id, s)
        v = float(np.ravel(ctx.value(ki))[0])
        if v == 0.0:
            last = None if self._last_isb is None else ctx.value(self._last_isb)
            if last is not None and np.ravel(last)[0] != 0.0:
                v = float(np.ravel(last)[0])
            else:
                clk = float(np.ravel(ctx.value(kc))[0])
                v = offset() - clk if clk != 0.0 else 0.0
            if v != 0.0:
                ctx.insert_value(ki, np.array([v]))
        self._last_isb = ki
        return ki, v

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        kc = ctx.bias_key(self.clock_id, s)
        rho, sat = float(m.value[0]), m.value[1:4]
        est = ctx.estimate(s)
        p = est[0].transformFrom(self._arm) if est else np.asarray(self.rig.initial.position, float)
        # the step test needs the antenna within a few km: this state's estimate, or the last
        # solved epoch's (a new state is not initialised until its motion segment is built)
        if self._epoch is None or s.t > self._epoch[1].t:
            self._epoch = (self._epoch[1] if self._epoch else None, s)   # (previous epoch's state, this one's)
        prev = self._epoch[0]
        near = est or (ctx.estimate(prev) if prev is not None and prev.t < s.t else None)
        predicted = self._predicted_clock(ctx, s.t)
        self._open_epoch(m.t_valid)
        rho -= self._jump_at(m.t_valid)
        ki, isb = self._isb(ctx, s, kc, lambda: rho - float(np.linalg.norm(sat - p)))
        if predicted is not None and near is not None:
            pn = near[0].transformFrom(self._arm)
            rho -= self._clock_offset(m.t_valid, rho - float(np.linalg.norm(sat - pn)) - predicted - isb)
        self._warm_start(ctx, kc, s.t, {0: rho - float(np.linalg.norm(sat - p)) - isb})
        sigma = _sigma_from(m, self.noise.sigma_m)
        if self.adaptive is not None:
            self.adaptive.hold(s, kc, ki, rho, np.asarray(sat, float), sigma)
            return [mixture_pseudorange_factor(s.pose, kc, rho, sat, self._arm, sigma, self.adaptive.mixture, ki)]
        return [pseudorange_factor(s.pose, kc, rho, sat, self._arm, self.noise_model([sigma]), ki)]

    def before_update(self, ctx, horizon: float) -> None:
        """Whitened residuals of the readings whose states are solved; refit the mixture."""
        if self.adaptive is None:
            return

        def residual(est, kc, ki, rho, sat, sigma):
            clk = ctx.value(kc)
            isb = 0.0 if ki is None else ctx.value(ki)
            if clk is None or isb is None:
                return None
            offset = float(np.ravel(clk)[0]) + float(np.ravel(isb)[0])
            return (rho - float(np.linalg.norm(sat - est[0].transformFrom(self._arm))) - offset) / sigma
        self.adaptive.learn(ctx, residual)


    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        n = cls.validate_noise(cfg.noise)
        clock, isb = _simulated_clock(truth, cfg, n, sim, rig)
        ts, vals = [], []
        for ti, pa, _, _, ids, sp, _ in gnss_sim.epochs(truth, sample_times(truth, cfg, sim), cfg, sim, rig):
            for i in ids:
                rho = np.linalg.norm(sp[i] - pa) + clock.bias(ti) + isb + rng.normal(0, n.sigma_m)
                ts.append(ti)
                vals.append(np.r_[rho, sp[i]])
        vals = np.asarray(vals).reshape(-1, 4)
        vals[:, 0] += scalar_outliers(len(vals), sim, rng)
        return emit(cfg, sim, rng, np.asarray(ts), vals)


class DeltaRangeNoise(ClockNoise):
    sigma_mps: float = Field(0.05, gt=0, description="range-rate noise, m/s")


class DeltaRangeSensor(SensorPlugin, _ClockUser):
    type_name = "delta_range"
    info = SensorInfo("unary", "differential", ("speed",), 1)
    Noise = DeltaRangeNoise
    value_size = None  # 7, or 10 with the angular rate
    template_rate_hz = 1.0

    def __init__(self, config, rig):
        super().__init__(config, rig)
        self._arm = np.asarray(config.extrinsic.translation, float)
        self._init_clock()
        self.clock_id = receiver_clock(config, rig)

    def check(self, m):
        if m.value.size not in (7, 10):
            return f"wrong value size {m.value.size} (expected 7, or 10 with the angular rate)"
        if np.linalg.norm(m.value[1:4]) < _MIN_SAT_RANGE_M:
            return "satellite position closer than 100 km to the origin"
        if abs(m.value[0]) > 2e4:
            return f"range rate {m.value[0]:.1f} m/s out of range"
        return None

    def bias_block(self):
        return clock_block(self.noise)  # used only when it keeps its own clock

    def factors(self, m, ctx):
        s = ctx.state(m.t_valid)
        kc = ctx.bias_key(self.clock_id, s)
        rate, sat, sat_v = float(m.value[0]), m.value[1:4], m.value[4:7]
        est = ctx.estimate(s)
        p, v = ((est[0].transformFrom(self._arm), np.asarray(est[1]))
                if est else (np.asarray(self.rig.initial.position, float), np.asarray(self.rig.initial.velocity, float)))
        u = (sat - p) / np.linalg.norm(sat - p)
        self._warm_start(ctx, kc, s.t, {1: rate - float(u @ (sat_v - v))})
        noise = self.noise_model([_sigma_from(m, self.noise.sigma_mps)])
        omega = m.value[7:10] if m.value.size == 10 else None
        return [range_rate_factor(s.pose, s.vel, kc, rate, sat, sat_v, self._arm, noise, omega)]

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        n = cls.validate_noise(cfg.noise)
        clock, _ = _simulated_clock(truth, cfg, n, sim, rig)
        R_arm = np.asarray(cfg.extrinsic.translation, float)
        with_rate = bool(np.any(R_arm != 0))
        ts, vals = [], []
        for ti, pa, R, v, ids, sp, sv in gnss_sim.epochs(truth, sample_times(truth, cfg, sim), cfg, sim, rig):
            w = body_rate(truth, ti)
            va = v + R @ np.cross(w, R_arm)
            for i in ids:
                u = (sp[i] - pa) / np.linalg.norm(sp[i] - pa)
                rate = u @ (sv[i] - va) + clock.drift(ti) + rng.normal(0, n.sigma_mps)
                ts.append(ti)
                # with a lever arm the front end passes the gyro rate along (for w x arm)
                vals.append(np.r_[rate, sp[i], sv[i], w] if with_rate else np.r_[rate, sp[i], sv[i]])
        return emit(cfg, sim, rng, np.asarray(ts), np.asarray(vals).reshape(-1, 10 if with_rate else 7))
