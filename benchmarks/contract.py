"""The input contract, as a generator of streams that check it.

A valid stream (a standing IMU at 100 Hz, GPS fixes at 1 Hz) with junk of
every kind mixed in, GPS plugged out and back, and idle `advance()` calls.
The contract: no exception escapes, every junk reading is counted as
rejected, no good reading is lost, and the solution equals the clean run's
(to 1e-9 m: junk is rejected on its own). `tests/test_input_contract.py`
draws such streams with Hypothesis; `allsource bench --contract N` draws N
with numpy's generator.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from allsource.estimator import Estimator
from allsource.measurement import Measurement as M
from allsource.rig import parse_rig

RIG = {"origin": {"lat_deg": 48.0, "lon_deg": 11.0, "alt_m": 500.0},
       "sensors": [{"id": "imu", "type": "imu", "rate_hz": 100},
                   {"id": "gps", "type": "gps", "rate_hz": 1},
                   {"id": "baro", "type": "barometer", "rate_hz": 5}]}
T_END = 6.0


def good_stream(t_end=T_END, t_first=0.01, odometer=False) -> list[M]:
    """A standing IMU at 100 Hz from t_first and GPS fixes at 1 Hz at the origin
    (and odometer readings of zero speed at 1 Hz)."""
    ms = []
    k0 = int(round(t_first * 100))
    for k in range(k0, int(t_end * 100) + 1):
        t = k / 100
        ms.append(M.make("imu", t, [0, 0, 9.81, 0, 0, 0]))
        if (k - k0) % 100 == 0:
            ms.append(M.make("gps", t, [0.0, 0.0, 0.0]))
        if odometer and (k - k0) % 100 == 50:
            ms.append(M.make("odo", t, [0.0]))
    return ms


def junk(kind: str, t: float, lead: float) -> M:
    """One bad reading of a kind; t is the arrival time of the good reading before it."""
    return {
        "nan_time": M("gps", math.nan, t, np.zeros(3)),
        "none_time": M("gps", None, t, np.zeros(3)),
        "list_id": M(["gps"], t, t, np.zeros(3)),
        "unknown_sensor": M.make("lidar", t, [0.0, 0.0, 0.0]),
        "complex": M("gps", t, t, np.array([1j, 0, 0])),
        "nan_value": M.make("gps", t, [math.nan, 0, 0]),
        "huge_value": M.make("gps", t, [1e300, 0, 0]),
        "far_fix": M.make("gps", t, [1e11, 0, 0]),
        "wrong_size": M.make("gps", t, [0.0, 0.0]),
        "two_d": M("gps", t, t, np.zeros((1, 3))),
        "bad_cov": M.make("gps", t, [0.0, 0, 0], covariance=-np.eye(3)),
        "asymmetric_cov": M.make("gps", t, [0.0, 0, 0], covariance=[1e-16, 9e-9, 0, 0, 1, 0, 0, 0, 1]),
        "tight_cov": M.make("gps", t, [0.0, 0, 0], covariance=np.eye(3) * 1e-16),
        "valid_after_arrival": M.make("gps", t + 1.0, [0.0, 0, 0], t_arrival=t),
        "too_old": M.make("gps", t - 50.0, [0.0, 0, 0], t_arrival=t),
        "too_old_late_stamp": M.make("gps", t - 50.0, [0.0, 0, 0], t_arrival=t + lead),
        "future": M.make("gps", t + lead, [0.0, 0, 0]),
        "imu_range": M.make("imu", t, [500.0, 0, 9.81, 0, 0, 0]),
        "imu_out_of_order": M.make("imu", t - 0.5, [0, 0, 9.81, 0, 0, 0], t_arrival=t),
        "baro_range": M.make("baro", t, [1e7]),
        "wrong_clock": M.make("gps", t, [0.0, 0, 0], t_arrival=1.7e9),
    }[kind]


KINDS = ["nan_time", "none_time", "list_id", "unknown_sensor", "complex", "nan_value", "huge_value",
         "far_fix", "wrong_size", "two_d", "bad_cov", "asymmetric_cov", "tight_cov", "valid_after_arrival",
         "too_old", "too_old_late_stamp", "future", "imu_range", "imu_out_of_order", "baro_range",
         "wrong_clock", "duplicate"]


def play(ms, plug=None, advances=()) -> Estimator:
    """Run a stream; plug = (i, j): the GPS is unplugged before reading i and
    plugged back before reading j; advances: indices before which advance() is
    called halfway to that reading's arrival (a live loop's idle call)."""
    est = Estimator(parse_rig(RIG))
    gps = est.rig.sensor("gps")
    logging.disable(logging.CRITICAL)
    try:
        for i, m in enumerate(ms):
            if plug and i == plug[0]:
                est.remove_sensor("gps")
            if plug and i == plug[1]:
                est.add_sensor(gps)
            if i in advances and i > 0:
                a, b = ms[i - 1].t_arrival, m.t_arrival
                if all(isinstance(x, float) and math.isfinite(x) for x in (a, b)) and a < b < a + 100:
                    est.advance(max(est.clock, (a + b) / 2))
            est.process(m)
        est.finish()
    finally:
        logging.disable(logging.NOTSET)
    return est


def build(good: list[M], bad: list[tuple[str, int, float]], plug=None, advances=()):
    """Insert the junk (kind, index in `good`, lead) into the good stream; the plug
    events and advance() calls (indices in `good`) move with the readings."""
    gps_at = [j for j, m in enumerate(good) if m.sensor_id == "gps"]
    ms, good_at = list(good), list(range(len(good)))
    for kind, i, lead in sorted(bad, key=lambda j: -j[1]):   # from the back: indices stay valid
        prev = good[i - 1]
        if kind == "duplicate":   # a re-sent fix, after the original (one the estimator took)
            k = max((j for j in gps_at if good[j].t_arrival <= prev.t_arrival), default=None)
            if k is None or (plug and plug[0] <= k):
                m = junk("nan_value", prev.t_arrival, lead)
            else:
                m = M.make("gps", good[k].t_valid, good[k].value, t_arrival=prev.t_arrival)
        else:
            m = junk(kind, prev.t_arrival, lead)
        ms.insert(i, m)
        good_at = [g + 1 if g >= i else g for g in good_at]
    pl = (good_at[plug[0]], good_at[plug[1]]) if plug else None
    return ms, pl, {good_at[a] for a in advances}


def violations(good, bad, plug, advances, reference: Estimator | None = None) -> list[str]:
    """What the junk run broke of the contract (empty: nothing)."""
    ref = reference if reference is not None and not plug else play(good, plug)
    ms, pl, adv = build(good, bad, plug, advances)
    try:
        est = play(ms, pl, adv)
    except Exception as e:   # noqa: BLE001 - the contract says none escapes
        return [f"exception: {type(e).__name__}: {e}"]
    out = []
    inactive = sum(v for (_, why), v in ref.rejections.items() if why == "sensor not active")
    counted = sum(est.rejections.values()) - inactive
    if counted != len(bad):
        out.append(f"{counted} rejections for {len(bad)} junk readings: {dict(est.rejections)}")
    if est.failed_updates:
        out.append(f"failed updates: {est.failed_updates[:1]}")
    if len(est.solutions) != len(ref.solutions):
        out.append(f"{len(est.solutions)} solutions against {len(ref.solutions)}")
    elif ref.solutions:
        d = float(np.linalg.norm(est.solutions[-1].pose.translation() - ref.solutions[-1].pose.translation()))
        if not d <= 1e-9:
            out.append(f"final position {d:.3g} m from the clean run's")
    return out


def run_contract(n: int, seed: int = 0, echo=None) -> dict:
    """n random streams; returns counts and the first few violating examples."""
    rng = np.random.default_rng(seed)
    good = good_stream()
    clean = play(good)
    bad_examples, n_junk, n_bad, t0 = [], 0, 0, time.perf_counter()
    kinds = np.zeros(len(KINDS), int)
    for i in range(n):
        k = int(rng.integers(1, 13))
        bad = []
        for _ in range(k):
            j = int(rng.integers(len(KINDS)))
            kinds[j] += 1
            bad.append((KINDS[j], int(rng.integers(1, len(good))), float(rng.uniform(3.0, 500.0))))
        plug = None
        if rng.random() < 0.3:
            plug = (int(rng.integers(50, 301)), int(rng.integers(301, 551)))
        advances = {int(x) for x in rng.integers(1, len(good), int(rng.integers(0, 6)))}
        n_junk += k
        v = violations(good, bad, plug, advances, clean)
        n_bad += bool(v)
        if v and len(bad_examples) < 10:
            bad_examples.append({"junk": bad, "plug": plug, "advances": sorted(advances), "violations": v})
        if echo and (i + 1) % 1000 == 0:
            echo(f"contract: {i + 1} of {n} streams, {n_bad} violating")
    return {"streams": n, "junk_readings": n_junk, "violating_streams": n_bad,
            "junk_by_kind": dict(zip(KINDS, kinds.tolist())), "examples": bad_examples,
            "seed": seed, "wall_s": time.perf_counter() - t0}
