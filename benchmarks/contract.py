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


def play(ms, plug=None, advances=(), rig=RIG) -> Estimator:
    """Run a stream (on `rig`); plug = (i, j): the GPS is unplugged before reading i and
    plugged back before reading j; advances: indices before which advance() is
    called halfway to that reading's arrival (a live loop's idle call)."""
    est = Estimator(parse_rig(rig))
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


# ---------------------------------------------------------------- late arrivals
# a window that moves within the stream: readings older than it but younger than max_delay_s exist
LATE_RIG = {**RIG, "estimator": {"lag_s": 3.0, "max_delay_s": 6.0}}
LATE_T_END = 12.0
LATE_KINDS = ["resent", "before_first_state", "older_than_window"]


def late_reading(kind: str, good: list[M], i: int, lead: float) -> M | None:
    """A reading the estimator refuses only once it reaches the state graph, arriving `lead`
    seconds after the good reading i-1 (up to 3 s: ahead of the stream); None when that kind
    cannot be made there."""
    t = good[i - 1].t_arrival + lead
    if kind == "resent":   # a copy of a fix taken before (within max_delay_s)
        fixes = [m for m in good[:i] if m.sensor_id == "gps" and m.t_valid > t - 5.0]
        return M.make("gps", fixes[-1].t_valid, fixes[-1].value, t_arrival=t) if fixes else None
    if kind == "before_first_state":
        return M.make("gps", -0.5, [0.0, 0.0, 0.0], t_arrival=t) if t < 5.0 else None
    # older than the window (lag_s 3 s behind the horizon), younger than max_delay_s (6 s)
    tv = t - 4.5
    return M.make("baro", tv, [95000.0], t_arrival=t) if tv > 0.5 else None


def late_violations(good, clean: Estimator, late: list[tuple[str, int, float]]) -> tuple[list[str], int]:
    """What a stream with these late readings broke (empty: nothing), and how many were put in:
    each one refused, every solution the clean run's to 1e-9 m."""
    ms, n = list(good), 0
    for kind, i, lead in sorted(late, key=lambda j: -j[1]):
        m = late_reading(kind, good, i, lead)
        if m is not None:
            k = next((j for j in range(i, len(ms)) if ms[j].t_arrival > m.t_arrival), len(ms))
            ms.insert(k, m)
            n += 1
    try:
        est = play(ms, rig=LATE_RIG)
    except Exception as e:   # noqa: BLE001 - the contract says none escapes
        return [f"exception: {type(e).__name__}: {e}"], n
    out = []
    if sum(est.rejections.values()) != n:
        out.append(f"{sum(est.rejections.values())} rejections for {n} late readings: {dict(est.rejections)}")
    if len(est.solutions) != len(clean.solutions):
        out.append(f"{len(est.solutions)} solutions against {len(clean.solutions)}")
    else:
        d = max((float(np.linalg.norm(a.pose.translation() - b.pose.translation()))
                 for a, b in zip(est.solutions, clean.solutions)), default=0.0)
        if not d <= 1e-9:
            out.append(f"a solution {d:.3g} m from the clean run's")
    return out, n


def run_late(n: int, seed: int = 0, echo=None) -> dict:
    """n random streams, each with 1 to 6 readings refused late (re-sent copies, readings before
    the first state, readings older than the window) arriving up to 3 s ahead of the stream."""
    rng = np.random.default_rng(seed)
    good = good_stream(LATE_T_END)
    clean = play(good, rig=LATE_RIG)
    examples, n_late, n_bad, t0 = [], 0, 0, time.perf_counter()
    for i in range(n):
        late = [(LATE_KINDS[int(rng.integers(len(LATE_KINDS)))], int(rng.integers(1, len(good))),
                 float(rng.uniform(0.0, 3.0))) for _ in range(int(rng.integers(1, 7)))]
        v, k = late_violations(good, clean, late)
        n_late += k
        n_bad += bool(v)
        if v and len(examples) < 10:
            examples.append({"late": late, "violations": v})
        if echo and (i + 1) % 1000 == 0:
            echo(f"late arrivals: {i + 1} of {n} streams, {n_bad} differing")
    return {"streams": n, "late_readings": n_late, "differing_streams": n_bad, "examples": examples,
            "seed": seed, "wall_s": time.perf_counter() - t0}


# ---------------------------------------------------------------- unknown sensor ids
def run_unknown_ids(n: int) -> dict:
    """n readings, each of a sensor id never seen before, through process(): the rate they
    are refused at (per second of wall and of CPU time) and the growth of the process's
    peak resident memory meanwhile (the readings are made one at a time, so what grows is
    what the estimator keeps)."""
    import resource
    est = Estimator(parse_rig(RIG))
    value = np.zeros(3)
    logging.disable(logging.CRITICAL)
    try:
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(n):
            est.process(M(f"junk{i}", 1.0, 1.0, value))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    finally:
        logging.disable(logging.NOTSET)
    # per CPU second too: on a shared machine the wall rate says more about the others' load
    return {"readings": n, "refused": sum(est.rejections.values()), "readings_per_s": n / wall,
            "readings_per_cpu_s": n / cpu,
            "peak_rss_growth_mb": (rss1 - rss0) / 1024, "ledger_keys": len(est.rejections), "wall_s": wall}
