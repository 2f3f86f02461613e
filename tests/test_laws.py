import math

import numpy as np
import pytest

from zflock.agent import laws


def test_wrap_angle_into_half_open_interval():
    assert laws.wrap_angle(math.pi) == pytest.approx(math.pi)
    assert laws.wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert laws.wrap_angle(1.5 * math.pi) == pytest.approx(-0.5 * math.pi)
    assert laws.wrap_angle(-5.0) == pytest.approx(-5.0 + 2 * math.pi)


def test_squared_distance_errors():
    np.testing.assert_allclose(laws.squared_distance_errors(np.array([[3.0, 4.0], [1.0, 0.0]]), np.array([4.0, 1.0])), [9.0, 0.0])


def test_formation_term_by_hand():
    p = np.array([[1.0, 0.0], [0.0, 2.0]])
    # -2 * (1 * [1, 0] + (-1) * [0, 2]) = [-2, 4]
    np.testing.assert_allclose(laws.formation_term(p, np.array([1.0, -1.0]), 2.0), [-2.0, 4.0])


def test_formation_term_rate_by_hand():
    p = np.array([[1.0, 0.0]])
    # rel = [1, 1] - [0, 1] = [1, 0]; (0.5 I + 2 p p^T) rel = [2.5, 0]; times -k_a = -1
    out = laws.formation_term_rate(p, np.array([0.5]), 1.0, np.array([1.0, 1.0]), np.array([[0.0, 1.0]]))
    np.testing.assert_allclose(out, [-2.5, 0.0])


def test_formation_term_rate_is_the_time_derivative():
    rng = np.random.default_rng(0)
    p_i, p_j = rng.normal(size=2), rng.normal(size=(3, 2))
    v_i, v_j = rng.normal(size=2), rng.normal(size=(3, 2))
    d = np.array([0.5, 1.0, 1.5])

    def term(t):
        p_ij = (p_i + t * v_i) - (p_j + t * v_j)
        return laws.formation_term(p_ij, laws.squared_distance_errors(p_ij, d), 3.0)

    h = 1e-6
    numeric = (term(h) - term(-h)) / (2 * h)
    p_ij = p_i - p_j
    analytic = laws.formation_term_rate(p_ij, laws.squared_distance_errors(p_ij, d), 3.0, v_i, v_j)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-6)


def test_observer_directions():
    sign = laws.create_observer_direction("sign")
    unit = laws.create_observer_direction("unit")
    np.testing.assert_allclose(sign(0.3, -2.0), [1.0, -1.0])
    assert sign(0.0, -0.0) == (0.0, 0.0)
    np.testing.assert_allclose(unit(3.0, 4.0), [0.6, 0.8])
    assert unit(0.0, 0.0) == (0.0, 0.0)
    np.testing.assert_allclose(laws.create_observer_direction("boundary", 10.0)(3.0, 4.0), [0.3, 0.4])
    np.testing.assert_allclose(laws.create_observer_direction("boundary", 1.0)(3.0, 4.0), [0.6, 0.8])


def test_unit_and_boundary_are_rotation_equivariant_sign_is_not():
    x = np.array([0.3, -0.7])
    rot = np.array(laws.rotation(0.9))
    for kind in ("unit", "boundary"):
        f = laws.create_observer_direction(kind, 0.1)
        np.testing.assert_allclose(f(*rot @ x), rot @ f(*x), atol=1e-15)
    sign = laws.create_observer_direction("sign")
    assert not np.allclose(sign(*rot @ x), rot @ sign(*x))


def test_observer_kind_errors():
    with pytest.raises(ValueError, match="unknown observer kind 'tanh'"):
        laws.create_observer_direction("tanh")
    with pytest.raises(ValueError, match="epsilon > 0"):
        laws.create_observer_direction("boundary", 0.0)


def test_consensus_sum_uses_plus_pinning_term():
    own = np.array([1.0, 1.0])
    nbrs = np.array([[0.0, 0.0], [2.0, 1.0]])
    # (own - n1) + (own - n2) = [0, 1]; + (own - ref) = [0, 1] -> [0, 2]  (PAPER_NOTES 1: plus)
    np.testing.assert_allclose(laws.consensus_sum(own, nbrs, np.array([1.0, 0.0])), [0.0, 2.0])
    np.testing.assert_allclose(laws.consensus_sum(own, nbrs, None), [0.0, 1.0])


def test_heading_error_and_zero_u():
    assert laws.heading_error(np.array([0.0, 1.0]), 0.0) == pytest.approx(-math.pi / 2)
    assert laws.heading_error(np.array([-1.0, 0.0]), 0.5) == pytest.approx(0.5 - math.pi)
    assert laws.heading_error(np.zeros(2), 2.0) == 0.0


def test_theta_d_rates():
    assert laws.theta_d_rate_paper(np.array([1.0, 0.0]), np.array([0.0, 2.0])) == pytest.approx(2.0)
    assert laws.theta_d_rate_paper(np.array([0.0, 2.0]), np.array([1.0, 0.0])) == pytest.approx(-0.5)
    assert laws.theta_d_rate_paper(np.zeros(2), np.array([1.0, 0.0])) == 0.0
    # theta_d = theta - theta~: prev_w - (0.1 - 0.05) / 0.01 = 1 - 5
    assert laws.theta_d_rate_backward(0.1, 0.05, 1.0, 0.01) == pytest.approx(-4.0)
    # the difference of theta~ is wrapped: crossing pi is a change of +0.02, not -2 pi
    assert laws.theta_d_rate_backward(-math.pi + 0.01, math.pi - 0.01, 1.0, 0.01) == pytest.approx(-1.0)


def test_speed_and_turn_rate():
    assert laws.speed(np.array([3.0, 4.0]), math.pi / 3) == pytest.approx(2.5)
    assert laws.turn_rate(math.pi / 3, 0.5, 10.0) == pytest.approx(-10 * math.pi / 3 + 0.5)


def test_clamp():
    assert laws.clamp(3.0, 2.0) == 2.0
    assert laws.clamp(-3.0, 2.0) == -2.0
    assert laws.clamp(-3.0, None) == -3.0


@pytest.mark.parametrize("kind", laws.OBSERVER_KINDS)
def test_agreeing_estimates_give_sigma_exactly_zero(kind):
    # six neighbours: 6 * 0.1 - (0.1 + ... + 0.1) is 1.1e-16, not 0, so only a sum of
    # differences is zero here; sigma is discontinuous at 0 and would turn the ulps into a step
    own = np.array([0.1, 0.3])
    nbrs = np.tile(own, (6, 1))
    sigma = laws.create_observer_direction(kind, 1e-2)
    for reference in (None, own.copy()):
        s = laws.consensus_sum(own, nbrs, reference)
        assert s.tolist() == [0.0, 0.0]
        assert sigma(*s) == (0.0, 0.0)
