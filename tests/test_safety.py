"""The safety filter: constraint rows by hand, the QP against cvxopt, the fallback."""

import math

import numpy as np
import pytest

cvxopt = pytest.importorskip("cvxopt")
cvxopt.solvers.options.update(show_progress=False, abstol=1e-12, reltol=1e-12, feastol=1e-12)

from zflock.agent.safety import FILTERED, FREE, STOPPED, Barrier, barrier_rows, create_safety_filter, nearest_feasible
from zflock.world.kinematics import unicycle_step
from zflock.world.sensing import proximity, walls

BARRIER = Barrier(distance=0.06, projection=0.01, gain=10.0)  # D_b = 0.08 m


def test_robot_row_by_hand():
    # robot j 0.1 m straight ahead, turned by 90 degrees: its point ahead is at (0.1, 0.01)
    a, b = barrier_rows(BARRIER, np.array([[0.1, 0.0, math.pi / 2]]), None)
    # q = p~_i - p~_j = (0.01, 0) - (0.1, 0.01) = (-0.09, -0.01)
    np.testing.assert_allclose(a, [[0.18, 0.02]])
    np.testing.assert_allclose(b, [0.5 * 10.0 * (0.09**2 + 0.01**2 - 0.08**2)])


def test_wall_row_by_hand():
    # a wall 0.05 m behind the robot's centre: its inward normal points forward in the body frame
    a, b = barrier_rows(BARRIER, np.zeros((0, 3)), np.array([[1.0, 0.0, 0.05]]))
    # h_w = d + l n_x - D_b / 2 = 0.05 + 0.01 - 0.04; row -n^T x <= gamma h_w
    np.testing.assert_allclose(a, [[-1.0, 0.0]])
    np.testing.assert_allclose(b, [10.0 * 0.02])


def h_of(poses, barrier):
    """h_01 of the points ahead of robots 0 and 1, world frame, m^2."""
    ahead = poses[:, :2] + barrier.projection * np.column_stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])])
    return float(np.sum((ahead[0] - ahead[1]) ** 2) - barrier.point_distance**2)


def test_row_is_the_derivative_of_h_along_the_unicycle():
    """-a^T x is h' of the world's integration (j still), from i's body-frame measurement only."""
    poses = np.array([[0.3, -0.2, 2.1], [0.37, -0.15, -0.4]])
    rel = proximity(poses, 1.0)[0]  # robot 1 as robot 0 measures it
    a, _ = barrier_rows(BARRIER, rel, None)
    v, w = 0.07, -1.3
    dt = 1e-6
    moved = unicycle_step(poses, np.array([[v, w], [0.0, 0.0]]), dt)
    rate = (h_of(moved, BARRIER) - h_of(poses, BARRIER)) / dt
    np.testing.assert_allclose(-np.asarray(a[0]) @ [v, BARRIER.projection * w], rate, rtol=1e-4)


def test_two_halves_make_the_whole_barrier_condition():
    """Both robots at their bound: h' = -gamma h exactly (each takes half)."""
    poses = np.array([[0.0, 0.0, 0.0], [0.12, 0.01, math.pi]])  # head on
    seen = proximity(poses, 1.0)
    filt = create_safety_filter(BARRIER, None, None)
    out = [filt(0.3, 0.0, seen[i], None) for i in range(2)]
    assert all(o.status == FILTERED for o in out)
    dt = 1e-7
    inputs = np.array([[o.v, o.w] for o in out])
    rate = (h_of(unicycle_step(poses, inputs, dt), BARRIER) - h_of(poses, BARRIER)) / dt
    np.testing.assert_allclose(rate, -BARRIER.gain * h_of(poses, BARRIER), rtol=1e-4)


def cvxopt_nearest(target, a, b):
    """min ||x - target||^2 s.t. a x <= b with cvxopt's interior-point QP."""
    sol = cvxopt.solvers.qp(cvxopt.matrix(np.eye(2) * 2.0), cvxopt.matrix(-2.0 * target),
                            cvxopt.matrix(a), cvxopt.matrix(b))
    return np.array(sol["x"]).ravel(), sol["status"]


@pytest.mark.parametrize("seed", range(40))
def test_qp_against_cvxopt_on_random_feasible_instances(seed):
    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 12))
    a = rng.normal(size=(m, 2))
    inside = rng.normal(size=2)
    b = a @ inside + rng.exponential(0.5, size=m)  # feasible: inside satisfies every row
    target = rng.normal(scale=3.0, size=2)
    exact = nearest_feasible(target, a, b)
    library, status = cvxopt_nearest(target, a, b)
    assert status == "optimal"
    np.testing.assert_allclose(exact, library, atol=1e-6)
    assert np.all(a @ exact <= b + 1e-9)


@pytest.mark.parametrize("seed", range(20))
def test_filter_against_cvxopt_on_random_robot_neighbourhoods(seed):
    """Random robots around, limits on: the filter's point velocity is the library's optimum."""
    rng = np.random.default_rng(100 + seed)
    near = np.column_stack([rng.uniform(-0.15, 0.15, size=(4, 2)), rng.uniform(-math.pi, math.pi, 4)])
    near = near[np.hypot(near[:, 0], near[:, 1]) > 0.085]  # outside the barrier: 0 is feasible
    v, w = rng.uniform(-0.2, 0.2), rng.uniform(-3.0, 3.0)
    v_max, w_max = 0.2, 4.0
    out = create_safety_filter(BARRIER, v_max, w_max)(v, w, near, None)
    a, b = barrier_rows(BARRIER, near, None)
    l = BARRIER.projection
    box_a = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    box_b = np.array([v_max, v_max, l * w_max, l * w_max])
    library, status = cvxopt_nearest(np.array([v, l * w]), np.vstack([a, box_a]), np.concatenate([b, box_b]))
    assert status == "optimal"
    np.testing.assert_allclose([out.v, l * out.w], library, atol=1e-6)
    assert out.status in (FREE, FILTERED)


def test_a_feasible_command_is_returned_unchanged():
    out = create_safety_filter(BARRIER, None, None)(0.1, 0.7, np.array([[-0.2, 0.0, 0.0]]), None)
    assert (out.v, out.w, out.status) == (0.1, 0.7, FREE)


def test_contradictory_rows_are_infeasible():
    assert nearest_feasible(np.zeros(2), np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-1.0, -1.0])) is None
    assert nearest_feasible(np.zeros(2), np.zeros((1, 2)), np.array([-1.0])) is None


def test_robots_inside_each_other_give_the_stop_fallback_never_nan():
    # squeezed from both sides, already inside both barriers, with a speed limit too small to get out
    near = np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
    out = create_safety_filter(BARRIER, 0.01, 1.0)(0.1, 0.5, near, None)
    assert (out.v, out.w, out.status) == (0.0, 0.0, STOPPED)
    # the same place exactly (q = 0): a row 0 x <= negative
    out = create_safety_filter(BARRIER, None, None)(0.1, 0.5, np.array([[0.0, 0.0, 0.0]]), None)
    assert (out.v, out.w, out.status) == (0.0, 0.0, STOPPED)


def test_one_robot_inside_the_barrier_backs_away():
    """A single violated row is feasible: the filter drives the points apart (h' > 0)."""
    near = np.array([[0.07, 0.0, 0.0]])  # q = (-0.07, 0): h < 0
    out = create_safety_filter(BARRIER, None, None)(0.1, 0.0, near, None)
    assert out.status == FILTERED and out.v < 0.0
    assert np.isfinite([out.v, out.w]).all()


def test_a_measurement_without_proximity_stops_the_robot():
    out = create_safety_filter(BARRIER, None, None)(0.1, 0.5, None, None)
    assert (out.v, out.w, out.status) == (0.0, 0.0, STOPPED)


def test_wall_ahead_caps_the_forward_speed():
    arena = ((0.0, 1.0), (0.0, 1.0))
    poses = np.array([[0.05, 0.5, math.pi]])  # 5 cm from the wall x = 0, facing it
    seen = walls(poses, arena, 0.2)[0]
    out = create_safety_filter(BARRIER, None, None)(0.2, 0.0, np.zeros((0, 3)), seen)
    # n (body) = (-1, 0), h_w = 0.05 - 0.01 - 0.04 = 0: the point may not approach at all
    np.testing.assert_allclose([out.v, out.w], [0.0, 0.0], atol=1e-12)
    assert out.status == FILTERED


def test_frame_free_under_rotation_and_translation():
    rng = np.random.default_rng(7)
    poses = np.column_stack([rng.uniform(-0.1, 0.1, size=(5, 2)), rng.uniform(-math.pi, math.pi, 5)])
    turn, shift = 1.234, np.array([3.0, -2.0])
    c, s = math.cos(turn), math.sin(turn)
    moved = np.column_stack([poses[:, :2] @ np.array([[c, s], [-s, c]]) + shift, poses[:, 2] + turn])
    filt = create_safety_filter(BARRIER, 0.2, 4.0)
    for a, b in zip(proximity(poses, 0.3), proximity(moved, 0.3)):
        np.testing.assert_allclose(a[:, :2], b[:, :2], atol=1e-12)
        one, two = filt(0.15, 1.0, a, None), filt(0.15, 1.0, b, None)
        np.testing.assert_allclose([one.v, one.w], [two.v, two.w], atol=1e-9)
        assert one.status == two.status
