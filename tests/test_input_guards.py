"""Bad input the estimator must survive: corrupt values, a wrong clock,
re-sent readings, degenerate covariances, bad plug-ins and bad rig files.
Each is a counted rejection or a clear error, and the good readings around
it give the same answer as without it."""

import logging
import re

import numpy as np
import pytest
import yaml

from allsource.estimator import Estimator
from allsource.measurement import Measurement as M
from allsource.rig import RigError, load_rig, parse_rig
from allsource.registry import default_registry

RIG = {"origin": {"lat_deg": 48.0, "lon_deg": 11.0, "alt_m": 500.0},
       "sensors": [{"id": "imu", "type": "imu", "rate_hz": 100},
                   {"id": "gps", "type": "gps", "rate_hz": 1},
                   {"id": "baro", "type": "barometer", "rate_hz": 5}]}


def _stream(t_end=6.0, extra=()):
    """A standing IMU at 100 Hz and GPS fixes at 1 Hz at the origin; `extra`
    (t, measurement) are put in arrival order among them."""
    ms = []
    for k in range(1, int(t_end * 100) + 1):
        t = k / 100
        ms.append(M.make("imu", t, [0, 0, 9.81, 0, 0, 0]))
        if k % 100 == 0:
            ms.append(M.make("gps", t, [0.0, 0.0, 0.0]))
    for m in extra:
        i = next((i for i, x in enumerate(ms) if x.t_arrival > m.t_arrival), len(ms))
        ms.insert(i, m)
    return ms


def _run(extra=(), rig=None):
    est = Estimator(parse_rig(rig or RIG))
    with _quiet():
        est.run(_stream(extra=extra))
    return est, est.solutions[-1].pose.translation()


class _quiet:
    def __enter__(self):
        logging.disable(logging.CRITICAL)

    def __exit__(self, *a):
        logging.disable(logging.NOTSET)


@pytest.fixture(scope="module")
def clean():
    est, p = _run()
    assert not est.rejections
    return p


@pytest.mark.parametrize("bad,reason", [
    (M.make("gps", 3.005, [1e300, 0, 0]), "value out of range"),
    (M.make("imu", 3.005, [1e300, 0, 9.81, 0, 0, 0]), "value out of range"),
    (M.make("imu", 3.005, [0, 0, 9.81, 1e10, 0, 0]), "angular rate beyond the IMU's range"),
    (M.make("imu", 3.005, [0, 0, 500.0, 0, 0, 0]), "specific force beyond the IMU's range"),
    (M.make("gps", 3.5, np.array([[1.0, 2.0, 3.0]])), "value must be 1-D"),
    (M.make("gps", 3.5, [1.0, 0, 0], covariance=np.eye(3) * 1e-300), "covariance degenerate"),
    (M.make("gps", 3.5, [1.0, 0, 0], covariance=np.diag([1.0, 1.0, 1e-14])), "covariance degenerate"),
])
def test_a_corrupt_reading_is_rejected_and_changes_nothing(clean, bad, reason):
    est, p = _run([bad])
    assert [k for k in est.rejections] == [(bad.sensor_id, k[1]) for k in est.rejections]
    assert any(reason in k[1] for k in est.rejections), dict(est.rejections)
    assert sum(est.rejections.values()) == 1
    np.testing.assert_allclose(p, clean, atol=1e-9)


def test_a_wrong_clock_is_rejected_without_stalling(clean):
    # a Unix time among times since start: rejected at once (before: one update per
    # second up to it, then every good reading rejected as going backwards)
    wrong = M.make("gps", 3.5, [0.0, 0.0, 0.0], t_arrival=1.7e9)
    est, p = _run([wrong])
    assert dict(est.rejections) == {("gps", "arrival time jumps ahead by more than max_clock_jump_s"): 1}
    np.testing.assert_allclose(p, clean, atol=1e-9)


def test_a_rejected_reading_does_not_move_the_clock(clean):
    # an unknown sensor with a late-running arrival time: before, its arrival moved the
    # clock and the good readings up to it were rejected as going backwards
    est, p = _run([M("lidar_9", 3.0, 5.0, np.array([1.0]))])
    assert dict(est.rejections) == {("lidar_9", "unknown sensor"): 1}
    np.testing.assert_allclose(p, clean, atol=1e-9)


def test_a_resent_reading_counts_once():
    fix = M.make("gps", 3.5, [5.0, 0.0, 0.0])
    once, p1 = _run()
    est1, p_one = _run([M("gps", 3.5, 3.5 + 1e-4, fix.value)])
    est10, p_ten = _run([M("gps", 3.5, 3.5 + k * 1e-4, fix.value) for k in range(1, 11)])
    # a fix between the stream's: its nine re-sends are duplicates
    assert est10.rejections == {("gps", "duplicate reading (same time and value)"): 9}
    np.testing.assert_allclose(p_ten, p_one, atol=1e-9)
    assert not np.allclose(p_one, p1)


def test_same_time_different_value_is_not_a_duplicate():
    # about the standard pressure at the rig's 500 m (a sea-level pressure pulled the altitude
    # 9 m away from the fixes, which the innovation gate then refused)
    a = M("baro", 3.2, 3.2, np.array([95461.0]))
    b = M("baro", 3.2, 3.2, np.array([95456.0]))
    est, _ = _run([a, b])
    assert not est.rejections


def test_failed_add_sensor_leaves_the_estimator_unchanged(clean):
    rig = {**RIG, "sensors": RIG["sensors"][1:]}          # no IMU
    est = Estimator(parse_rig(rig))
    imu = parse_rig(RIG).sensor("imu")
    with pytest.raises(ValueError, match=r"motion source \(imu\) cannot be plugged in after start"):
        est.add_sensor(imu)
    assert "imu" not in est.plugins and est.motion_id is None
    with _quiet():
        for m in _stream(3.0):
            est.process(m)   # the IMU's readings: unknown sensor, counted; no TypeError
    assert est.rejections[("imu", "unknown sensor")] == 300 and est.solutions


def test_add_sensor_with_a_known_id_and_another_config_is_an_error():
    est = Estimator(parse_rig(RIG))
    gps = parse_rig(RIG).sensor("gps")
    est.remove_sensor("gps")
    est.add_sensor(gps)                      # the same config: re-activated
    assert "gps" in est.active
    other = gps.model_copy(update={"noise": {"sigma_h": 100.0}})
    with pytest.raises(ValueError, match="known with another configuration"):
        est.add_sensor(other)


@pytest.mark.parametrize("patch,where", [
    ({"initial": {"position": [float("nan"), 0, 0]}}, "initial.position"),
    ({"origin": {"lat_deg": 48.0, "lon_deg": 11.0, "alt_m": float("inf")}}, "origin.alt_m"),
    ({"sensors": [{"id": "imu", "type": "imu", "rate_hz": float("inf")}]}, "sensors.0 (imu).rate_hz"),
    ({"sensors": [{"id": "g", "type": "gps", "rate_hz": 1, "noise": {"sigma_h": float("inf")}}]},
     "sensors.0 (g).noise.sigma_h"),
    ({"sensors": [{"id": "c", "type": "camera", "rate_hz": 4, "params": {"units": "pixels"}}]},
     "pixel units need params.intrinsics"),
])
def test_bad_rig_values_are_errors_at_load(tmp_path, patch, where):
    f = tmp_path / "rig.yaml"
    f.write_text(yaml.safe_dump({**RIG, **patch}))
    with pytest.raises(RigError, match=re.escape(where)):
        load_rig(f, default_registry())


def test_unreadable_rig_file_is_a_rig_error(tmp_path):
    f = tmp_path / "rig.yaml"
    f.write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(RigError, match="cannot read rig"):
        load_rig(f)
    with pytest.raises(RigError, match="a folder, not a rig"):
        load_rig(tmp_path)


def test_a_failed_scan_match_is_rejected():
    rig = {**RIG, "sensors": RIG["sensors"] + [{"id": "lidar", "type": "lidar2d", "rate_hz": 1}]}
    good = M.make("lidar", 4.0, [3.0, 0.01, 0.0, 0.0])
    bad = M.make("lidar", 5.0, [4.0, 1e9, 0.0, 0.0])   # 1e9 m in 1 s: before, the answer moved 1.6e9 m
    est, p = _run([good, bad], rig)
    assert dict(est.rejections) == {("lidar", "displacement faster than max_speed_mps"): 1}
    assert np.linalg.norm(p) < 1.0


class _FailOnce:
    """A backend raising once on an update with new factors, as on an indeterminate
    system (and, with fail_rebuild, on the first rebuild too)."""

    def __init__(self, backend, fail_rebuild=False):
        self.backend, self.failed, self.fail_rebuild = backend, False, fail_rebuild

    def update(self, graph, *args, **kw):
        if not self.failed and graph.size():
            self.failed = True
            raise RuntimeError("Indeterminate linear system detected near x3")
        return self.backend.update(graph, *args, **kw)

    def rebuild(self, *args):
        if self.fail_rebuild:
            self.fail_rebuild = False
            raise RuntimeError("Indeterminate linear system detected near x3")
        return self.backend.rebuild(*args)

    def __getattr__(self, name):
        return getattr(self.backend, name)


class _RaiseOnCall:
    """A backend whose n-th call of one method raises exc."""

    def __init__(self, backend, method, n, exc):
        self.backend, self.method, self.n, self.exc, self.calls = backend, method, n, exc, 0

    def __getattr__(self, name):
        attr = getattr(self.backend, name)
        if name != self.method:
            return attr

        def call(*args, **kw):
            self.calls += 1
            if self.calls == self.n:
                raise self.exc
            return attr(*args, **kw)
        return call


def _run_failing_once(fail_rebuild=False):
    est = Estimator(parse_rig(RIG))
    ms = _stream()
    with _quiet():
        for m in ms[:250]:          # the first update (t = 1 s) commits the priors
            est.process(m)
        failing = est.backend = _FailOnce(est.backend, fail_rebuild)
        for m in ms[250:]:
            est.process(m)
        est.finish()
    assert failing.failed
    return est


def test_a_failed_update_rebuilds_isam2_and_the_estimator_goes_on():
    est = _run_failing_once()
    assert len(est.failed_updates) == 1 and "Indeterminate" in est.failed_updates[0]
    assert est.rebuilds == 1
    # the failed update's GPS fix is dropped and counted; its motion factors are kept
    dropped = {k: v for k, v in est.rejections.items() if k[1] == "dropped: iSAM2 update failed"}
    assert dropped == {("gps", "dropped: iSAM2 update failed"): 1}, dropped
    # every update gave a solution, and the states go on being solved to the end (before the
    # rebuild the failed update's states stayed unsolved and the solution stopped at t = 2 s)
    assert [s.t_update for s in est.solutions][-1] >= 6.0
    assert est.solutions[-1].t == pytest.approx(6.0)
    assert np.linalg.norm(est.solutions[-1].pose.translation()) < 0.5   # standing at the origin
    assert est.factor_count("gps") == 5                                 # 6 fixes, one dropped


def test_without_rebuild_the_failed_update_is_dropped_and_the_solution_stops():
    # what a selection window does (it discards a run with a failed update anyway)
    est = Estimator(parse_rig(RIG))
    est.rebuild_on_failure = False
    ms = _stream()
    with _quiet():
        for m in ms[:250]:
            est.process(m)
        est.backend = _FailOnce(est.backend)
        for m in ms[250:]:
            est.process(m)
        est.finish()
    assert est.rebuilds == 0 and len(est.failed_updates) == 1
    assert est.rejections[("motion", "dropped: iSAM2 update failed")] > 0
    assert [s.t_update for s in est.solutions][-1] >= 6.0 and est.solutions[-1].t == 2.0


def test_when_the_rebuild_fails_too_the_committed_factors_are_kept():
    # a rebuild with the failed update's motion factors raises as well: iSAM2 is rebuilt from
    # the factors committed before, and the update's states stay unsolved
    est = _run_failing_once(fail_rebuild=True)
    assert est.rebuilds == 1 and len(est.failed_updates) == 1
    dropped = {k: v for k, v in est.rejections.items() if k[1] == "dropped: iSAM2 update failed"}
    assert dropped.get(("gps", "dropped: iSAM2 update failed")) == 1 and dropped.get(("motion", "dropped: iSAM2 update failed"), 0) > 0
    assert est.solutions[-1].t == 2.0     # the last state solved before the failure


def test_a_factor_dropped_by_a_failed_update_can_still_be_removed():
    # a camera replaces its smart factor at the next update: the one a failed update dropped
    # is neither pending nor committed, and removing it must not raise
    import gtsam

    from allsource.core.factor_book import FactorBook
    book = FactorBook()
    h = book.add(gtsam.PriorFactorDouble(1, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, 1.0)), "camera")
    book.dropped(book.take_ready(lambda k: True))
    book.remove(h)
    assert book.pending == [] and book.to_remove == [] and book.count() == 0


def test_a_readout_that_raises_costs_that_solution_only():
    # a backend that cannot give the latest state (an indeterminate system, or one left
    # without the state after every rebuild failed): that update has no solution, the failure
    # is on record, and the run goes on (before, the IndexError reached the caller)
    est = Estimator(parse_rig(RIG))
    ms = _stream()
    with _quiet():
        est.backend = _RaiseOnCall(est.backend, "joint_marginal_covariance", 3, IndexError(
            "Requested the BayesTree clique for a key that is not in the BayesTree"))
        for m in ms:
            est.process(m)
        est.finish()
    assert len(est.failed_updates) == 1 and est.failed_updates[0].startswith("readout: IndexError")
    ticks = [s.t_update for s in est.solutions]
    assert len(ticks) == len(set(ticks)) and 3.0 not in ticks and ticks[-1] >= 6.0


def test_a_state_the_backend_cannot_solve_is_read_at_its_linearization_point_and_rebuilt():
    # iSAM2 took an update but back-substitution fails (an indeterminate system QR only
    # finds when solving): the state comes from the linearization point, the failure is on
    # record, and the backend is rebuilt before the next update
    est = Estimator(parse_rig(RIG))
    ms = _stream()
    with _quiet():
        for m in ms[:250]:
            est.process(m)
        est.backend = _RaiseOnCall(est.backend, "value", 5, RuntimeError(
            "Indeterminate linear system detected while working near variable\nx3"))
        for m in ms[250:]:
            est.process(m)
        est.finish()
    assert est.rebuilds == 1
    assert any(f.startswith("indeterminate after an update") for f in est.failed_updates), est.failed_updates
    assert [s.t_update for s in est.solutions][-1] >= 6.0
    assert np.linalg.norm(est.solutions[-1].pose.translation()) < 0.5   # standing at the origin
