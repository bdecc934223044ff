"""The checks of a reading on its own, before it reaches the state graph.

Its arrival time against the clock, its time, value and covariance, its age;
and duplicates (the same reading sent twice), judged against the readings
attached so far. A check raises Reject with a reason; the intake and the
assembly count it in the ledger.
"""

from __future__ import annotations

import math
import numbers
from collections import deque

import numpy as np

from ..measurement import Measurement
from ..api import VALUE_LIMIT, Reject

UNKNOWN_SENSOR = "unknown sensor"
NOT_ACTIVE = "sensor not active"   # the reason of a switched-off sensor's readings (not a loss)


def is_time(x) -> bool:
    t = type(x)
    if t is float or t is int:   # the common case first: this runs for every reading
        return True
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def finite_time(x) -> float | None:
    """x as a float number of seconds, or None when it is no time or not finite
    (an int or Fraction beyond the float range overflows: no time either)."""
    if type(x) is float:
        return x if math.isfinite(x) else None
    if not is_time(x):
        return None
    try:
        x = float(x)
    except (OverflowError, ValueError, TypeError):
        return None
    return x if math.isfinite(x) else None


def check_arrival(m: Measurement, clock: float, cfg) -> None:
    """The checks of a reading's arrival time against the clock."""
    if not isinstance(m.sensor_id, str):
        raise Reject("sensor id must be a string", f"got {type(m.sensor_id).__name__}")
    if not (is_time(m.t_arrival) and is_time(m.t_valid)):
        raise Reject("time must be a real number",
                     f"t_valid {type(m.t_valid).__name__}, t_arrival {type(m.t_arrival).__name__}")
    if finite_time(m.t_arrival) is None or finite_time(m.t_valid) is None:
        raise Reject("non-finite time")
    if m.t_arrival < clock - 1e-9:
        raise Reject("arrival time going backwards")
    if m.t_arrival > clock + cfg.max_clock_jump_s:
        # a wrong clock (say a Unix time among times since start) would otherwise make
        # an update per output period up to it, and then reject every good reading
        raise Reject("arrival time jumps ahead by more than max_clock_jump_s")


def unknown_covariance(m: Measurement) -> bool:
    """A covariance of the right size with a NaN or a zero variance in it: the
    sender's "not known" (ROS gives zeros), for which the rig's noise serves."""
    c = m.covariance
    if c is None:
        return False
    c = np.asarray(c)
    n = np.size(m.value)
    if c.dtype.kind not in "fiu" or c.ndim != 1 or c.size not in (n * n, n, 1) or not n:
        return False
    diag = c[::n + 1] if c.size == n * n else c
    return bool(np.isnan(c).any() or (diag == 0).any())


def check_reading(m: Measurement, plugin, active: bool) -> None:
    """The checks of a reading on its own (no state of the estimator needed)."""
    if plugin is None:
        raise Reject(UNKNOWN_SENSOR)
    if not active:
        raise Reject(NOT_ACTIVE)
    if m.t_valid > m.t_arrival + 1e-9:
        raise Reject("valid after its arrival")
    v = np.asarray(m.value)
    if v.dtype.kind not in "fiu":   # complex (its imaginary part would be dropped), text, objects
        raise Reject("value must be real numbers", f"dtype {v.dtype}")
    if v.ndim != 1:
        raise Reject("value must be 1-D", f"shape {v.shape}")
    if plugin.value_size is not None and v.size != plugin.value_size:
        raise Reject("wrong value size", f"{v.size}, expected {plugin.value_size}")
    if v.size and not np.abs(v).max() <= VALUE_LIMIT:   # one pass; NaN fails it too
        if not np.all(np.isfinite(v)):
            raise Reject("non-finite value")
        raise Reject(f"value out of range (|x| > {VALUE_LIMIT:g})")
    if m.covariance is not None:
        c = np.asarray(m.covariance)
        if c.dtype.kind not in "fiu":
            raise Reject("covariance must be real numbers", f"dtype {c.dtype}")
        if c.size not in (v.size ** 2, v.size, 1) or not np.all(np.isfinite(c)):
            raise Reject("bad covariance size or value")
        C = m.covariance_matrix()
        # relative: an absolute tolerance passes any asymmetry among small entries
        scale = float(np.abs(C).max())
        ev = np.linalg.eigvalsh(C) if np.abs(C - C.T).max() <= 1e-9 * scale else np.zeros(1)
        if ev.min() <= 0:
            raise Reject("covariance not symmetric positive definite")
        # a sigma below 1e-9 (in the value's units) or a condition number above 1e12
        # is a unit or scaling error, and would let this one reading override the graph
        if ev.min() < 1e-18 or ev.max() > 1e12 * ev.min():
            raise Reject("covariance degenerate (a sigma below 1e-9 or condition number above 1e12)")


_F64 = np.dtype(np.float64)


def passes(m: Measurement, plugin, clock: float, cfg) -> bool:
    """True only when check_arrival, unknown_covariance, check_reading and
    check_age would all take m as it is, for an active sensor's plugin: the
    common case (float times, a float64 value, no covariance) tested cheaply, as
    this runs for every reading, IMU samples at 100-1000 Hz among them. False
    says nothing: those checks then run and name the reason, if there is one."""
    if not common_form(m, plugin, clock, cfg):
        return False
    v = m.value
    if not v.size:
        return True
    a = v.tolist()
    total = sum(a)   # a NaN or an infinity makes it one; so does an overflow (a value far out of range)
    return total - total == 0.0 and max(a) <= VALUE_LIMIT and min(a) >= -VALUE_LIMIT


def common_form(m: Measurement, plugin, clock: float, cfg) -> bool:
    """passes(m) short of the values themselves: float times on the clock and
    within max_delay_s of it, no covariance, a one-dimensional float64 value of
    the type's size. False says nothing."""
    ta, tv = m.t_arrival, m.t_valid
    if type(ta) is not float or type(tv) is not float or m.covariance is not None:
        return False
    if not (clock - 1e-9 <= ta <= clock + cfg.max_clock_jump_s and tv <= ta + 1e-9
            and tv >= max(clock, ta) - cfg.max_delay_s and math.isfinite(tv) and math.isfinite(ta)):
        return False
    v = m.value
    if type(v) is not np.ndarray or v.dtype is not _F64 or v.ndim != 1:
        return False
    size = plugin.value_size
    return size is None or v.size == size


def check_age(m: Measurement, clock: float, cfg) -> None:
    """Against the clock as it will be once this reading arrived."""
    if m.t_valid < max(clock, m.t_arrival) - cfg.max_delay_s:
        raise Reject("older than max_delay_s")


class Duplicates:
    """The same reading twice (a re-sent message) would count its information
    twice, and so would two readings at one time of a sensor that makes one per
    time (`one_reading_per_time`: the first is kept). Kept for max_delay_s of
    arrival time: an older copy is refused by its age anyway. Only readings
    attached are remembered (`remember`): a copy of a refused one is not a
    duplicate."""

    def __init__(self, max_delay_s: float):
        self.max_delay_s = max_delay_s
        # per sensor: time of validity -> the values attached at it, and (arrival, time, value) in order
        self._seen: dict[str, tuple[dict[float, set[bytes]], deque]] = {}

    def check(self, m: Measurement, clock: float, one_per_time: bool = False) -> None:
        seen = self._seen.get(m.sensor_id)
        if seen is None:
            seen = self._seen[m.sensor_id] = ({}, deque())
        at, order = seen
        while order and order[0][0] < clock - self.max_delay_s:
            _, t, v = order.popleft()
            at[t].discard(v)
            if not at[t]:
                del at[t]
        values = at.get(float(m.t_valid))
        if values and np.asarray(m.value, float).tobytes() in values:
            raise Reject("duplicate reading (same time and value)")
        if values and one_per_time:
            raise Reject("a second reading at the same time, with another value (the first is kept)")

    def remember(self, m: Measurement) -> None:
        at, order = self._seen[m.sensor_id]
        t, v = float(m.t_valid), np.asarray(m.value, float).tobytes()
        at.setdefault(t, set()).add(v)
        order.append((m.t_arrival, t, v))


FROZEN_REPEATS = 20   # readings in a row with exactly one value: no noise of a working receiver does that


class Repeats:
    """A value repeated exactly, reading after reading, by a sensor whose noise
    makes that impossible (`one_reading_per_time`): a frozen receiver sending its
    last fix again. From the FROZEN_REPEATS-th such reading on, refused until the
    value changes."""

    def __init__(self):
        # sensor -> its last reading's time and value, and the times in a row with that value
        self._last: dict[str, tuple[float, bytes, int]] = {}

    def check(self, m: Measurement) -> None:
        t, v = float(m.t_valid), np.asarray(m.value, float).tobytes()
        last_t, last, n = self._last.get(m.sensor_id, (None, None, 0))
        if t == last_t and v == last:   # a re-sent copy is a duplicate, not a repeat
            return
        n = n + 1 if v == last else 1
        self._last[m.sensor_id] = (t, v, n)
        if n >= FROZEN_REPEATS:
            raise Reject(f"value repeated exactly {FROZEN_REPEATS} times in a row or more (a frozen receiver?)")
