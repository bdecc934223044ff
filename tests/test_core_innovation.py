"""The innovation gate on its own, with a state whose estimate and covariance
are given: a reading beyond it is held, then refused or taken by the next
one; two in a row overrule it; one far beyond is refused at once."""

from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

from allsource.core.innovation import InnovationGate
from allsource.core.ledger import Ledger
from allsource.measurement import Measurement as M
from allsource.rig import EstimatorConfig

S = SimpleNamespace(index=0, t=0.0, pose=gtsam.symbol("x", 0), vel=gtsam.symbol("v", 0))   # a state's keys
SIGMA = 1.0   # of a reading, m; the state's position sigma is 0.1 m


class _Solver:
    """A solved state at the origin with a 0.1 m position sigma."""
    generation = 0
    backend = SimpleNamespace(joint_marginal_covariance=lambda keys: np.eye(9) * 0.01)

    def read_state(self, s):
        return gtsam.Pose3(), np.zeros(3), None


@pytest.fixture
def gate():
    graph = SimpleNamespace(by_index={0: S}, committed={S.pose, S.vel}, block_state={}, chains={})
    sensors = SimpleNamespace(plugins={"gps": SimpleNamespace(config=SimpleNamespace(rate_hz=1.0))},
                              active={"gps"})
    return InnovationGate(EstimatorConfig(), None, graph, _Solver(), sensors, Ledger())


def _reading(t, x):
    """A position reading x metres off the estimate, and its factor."""
    f = gtsam.GPSFactor(S.pose, np.array([x, 0.0, 0.0]), gtsam.noiseModel.Isotropic.Sigma(3, SIGMA))
    return M.make("gps", t, [x, 0.0, 0.0]), [f]


def test_a_reading_within_the_gate_is_added_at_once(gate):
    m, fs = _reading(0.1, 1.0)
    assert gate.screen(m, fs) == [(m, fs)]
    assert not gate.ledger.counts and not gate.overruled


def test_a_reading_beyond_it_is_held_then_refused_when_the_next_one_agrees(gate):
    bad, fb = _reading(0.1, 10.0)    # chi-square ~99 with 3 dof, bound 43.5 at 6 sigma
    assert gate.screen(bad, fb) == []
    good, fg = _reading(1.1, 0.5)
    assert gate.screen(good, fg) == [(good, fg)]
    assert gate.ledger.counts == {("gps", "beyond the innovation gate"): 1}
    assert not gate.overruled


def test_a_held_reading_is_released_once_its_wait_is_over(gate):
    bad, fb = _reading(0.1, 10.0)
    assert gate.screen(bad, fb) == []
    assert gate.release(before=0.1) == []          # still waiting
    assert gate.release(before=0.2) == [(bad, fb)]
    assert gate.overruled["gps"] == 1 and not gate.ledger.counts
    assert gate.release(before=10.0) == []


def test_two_readings_in_a_row_beyond_it_overrule_it(gate):
    first, f1 = _reading(0.1, 10.0)
    second, f2 = _reading(1.1, 10.0)
    assert gate.screen(first, f1) == []
    assert gate.screen(second, f2) == [(first, f1), (second, f2)]
    assert gate.overruled["gps"] == 2   # the held one taken, and the overrule
    assert not gate.ledger.counts


def test_two_outliers_in_a_row_that_disagree_with_each_other_do_not_overrule_it(gate):
    # 10 m east, then 10 m west: each ~99 in chi-square, their difference ~198 against the
    # bound 43.5; an estimate gone wrong would move both alike (the test above)
    first, f1 = _reading(0.1, 10.0)
    second, f2 = _reading(1.1, -10.0)
    assert gate.screen(first, f1) == []
    assert gate.screen(second, f2) == []   # the first refused, the second held in turn
    (t, msg), = gate.ledger.examples[("gps", "beyond the innovation gate")]
    assert t == first.t_valid and "the next reading disagrees with it too" in msg
    good, fg = _reading(2.1, 0.3)
    assert gate.screen(good, fg) == [(good, fg)]
    assert gate.ledger.counts == {("gps", "beyond the innovation gate"): 2} and not gate.overruled


def test_disagreeing_readings_are_refused_only_up_to_the_reopen_count(gate):
    # an estimate no reading agrees with and readings that disagree with each other: after
    # `innovation_gate_reopen` refused in a row, the next pair is taken (2 here: from the 5th
    # reading on, the bound scales with the sensor's median chi-square and lets them in)
    n = 2
    gate.cfg = EstimatorConfig(innovation_gate_reopen=n)
    taken = []
    for i in range(n + 2):
        m, fs = _reading(0.1 + i, 10.0 * (-1) ** i)
        taken += gate.screen(m, fs)
    assert gate.ledger.counts == {("gps", "beyond the innovation gate"): n}
    assert len(taken) == 2 and gate.overruled["gps"] == 2   # the held one taken, and the overrule


def test_a_reading_far_beyond_it_is_refused_at_once(gate):
    far, ff = _reading(0.1, 1e3)    # chi-square ~1e6, bound 1.0e4 at 100 sigma
    assert gate.screen(far, ff) == []
    assert gate.ledger.counts == {("gps", "far beyond the innovation gate"): 1}
    assert gate.release(before=100.0) == []   # refused, not held


def test_a_held_reading_of_a_removed_sensor_is_refused(gate):
    bad, fb = _reading(0.1, 10.0)
    assert gate.screen(bad, fb) == []
    gate.sensors.active.discard("gps")
    assert gate.release(before=1.0) == []
    assert gate.ledger.counts == {("gps", "sensor removed while the innovation gate held it"): 1}


def test_a_bias_block_is_carried_through_its_chain():
    """A new barometer-like block b after a solved block a (b = a + w, w of
    sigma 0.5): b's mean is a's, its variance a's plus 0.25, and its correlation
    with the state a's; the block a leaves the joint covariance. From the
    chain's prior (sigma 3): mean 0, variance 9, no correlation."""
    a, b = gtsam.symbol("b", 1), gtsam.symbol("b", 2)
    spec = SimpleNamespace(
        prior=lambda k: gtsam.PriorFactorDouble(k, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, 3.0)),
        between=lambda i, j, dt: gtsam.BetweenFactorDouble(i, j, 0.0, gtsam.noiseModel.Isotropic.Sigma(1, 0.5)))
    chain = SimpleNamespace(plugin=SimpleNamespace(bias_block=lambda: spec), by_state={0: a, 1: b})
    graph = SimpleNamespace(chains={"baro": chain}, pending={b: 0.0},
                            block_state={a: SimpleNamespace(t=0.0), b: SimpleNamespace(t=1.0)})
    gate = InnovationGate(EstimatorConfig(), None, graph, _Solver(), None, Ledger())
    rng = np.random.default_rng(0)
    L = rng.normal(size=(10, 10))
    P = L @ L.T   # pose, velocity, a
    v = gtsam.Values()
    v.insert(a, 2.0)
    out, order = gate._carried(v, P, [S.pose, S.vel, a], a, b, spec)
    assert order == [S.pose, S.vel, b] and out.shape == (10, 10)
    assert v.atDouble(b) == pytest.approx(2.0)
    assert out[9, 9] == pytest.approx(P[9, 9] + 0.25)
    np.testing.assert_allclose(out[:9, 9], P[:9, 9], atol=1e-12)
    np.testing.assert_allclose(out[:9, :9], P[:9, :9], atol=1e-12)
    v2 = gtsam.Values()
    out, order = gate._carried(v2, P[:9, :9], [S.pose, S.vel], None, b, spec)
    assert order == [S.pose, S.vel, b] and v2.atDouble(b) == pytest.approx(0.0)
    assert out[9, 9] == pytest.approx(9.0) and not out[:9, 9].any()


def test_a_propagated_prediction_carries_the_joint_covariance_into_the_reading_s_body_frame():
    """The prediction from the latest solved state (pose, velocity and a bias
    block: 10 x 10) is M J M' + Q: M is the motion model's F between the two
    poses' body frames, the identity on the block; Q is in the predicted pose's
    body frame and leaves the block alone. Random F, Q and J, rotated poses: equal
    to the explicit products to round-off."""
    from allsource.core.innovation import _body_frame
    rng = np.random.default_rng(7)
    L = rng.normal(size=(10, 10))
    J = L @ L.T
    F, W = rng.normal(size=(9, 9)), rng.normal(size=(9, 9))
    Q = W @ W.T
    pose = gtsam.Pose3(gtsam.Rot3.Ypr(0.4, 0.2, -0.3), np.zeros(3))
    p = gtsam.Pose3(gtsam.Rot3.Ypr(-1.1, 0.1, 0.5), np.array([5.0, 1.0, 0.0]))
    solver = SimpleNamespace(read_state=lambda s: (pose, np.zeros(3), ()),
                             backend=SimpleNamespace(joint_marginal_covariance=lambda keys: J))
    motion = SimpleNamespace(propagate=lambda *a: (p, np.ones(3), F, Q))
    gate = InnovationGate(EstimatorConfig(), None, None, solver, SimpleNamespace(motion=motion), Ledger())
    _, _, P = gate._propagated(S, 1.0, [gtsam.symbol("b", 0)])
    M = np.eye(10)
    M[:9, :9] = _body_frame(p) @ F @ _body_frame(pose).T
    Qb = np.zeros((10, 10))
    Qb[:9, :9] = _body_frame(p) @ Q @ _body_frame(p).T
    np.testing.assert_allclose(P, M @ J @ M.T + Qb, rtol=1e-12, atol=1e-12 * np.abs(P).max())
