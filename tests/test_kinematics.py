import math

import numpy as np

from zflock.world.kinematics import clamp_inputs, unicycle_step, wrap_angles


def test_straight_line_when_w_is_zero():
    out = unicycle_step(np.array([[1.0, 2.0, math.pi / 2]]), np.array([[0.5, 0.0]]), 2.0)
    np.testing.assert_allclose(out, [[1.0, 3.0, math.pi / 2]], atol=1e-15)


def test_quarter_circle_arc_is_exact():
    # v = 1, w = pi/2 for 1 s: radius 2/pi, a quarter turn to the left
    out = unicycle_step(np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, math.pi / 2]]), 1.0)
    np.testing.assert_allclose(out, [[2 / math.pi, 2 / math.pi, math.pi / 2]], atol=1e-15)


def test_many_small_steps_equal_one_big_step():
    pose = np.array([[0.3, -0.2, 2.5]])
    inputs = np.array([[0.7, -1.3]])
    small = pose
    for _ in range(100):
        small = unicycle_step(small, inputs, 0.01)
    np.testing.assert_allclose(small, unicycle_step(pose, inputs, 1.0), atol=1e-12)


def test_wrap_and_clamp():
    np.testing.assert_allclose(wrap_angles(np.array([math.pi, -math.pi, 3 * math.pi / 2])), [math.pi, math.pi, -math.pi / 2])
    np.testing.assert_allclose(clamp_inputs(np.array([[2.0, -9.0], [-0.1, 0.1]]), 1.0, 6.0), [[1.0, -6.0], [-0.1, 0.1]])
    np.testing.assert_allclose(clamp_inputs(np.array([[2.0, -9.0]]), None, None), [[2.0, -9.0]])


def test_the_chord_is_v_dt_sinc_at_the_mid_heading_as_numpy_computes_it():
    # the step writes np.sinc out: the same numbers to the last bit, at w = 0 too
    rng = np.random.default_rng(7)
    poses = rng.uniform(-3.0, 3.0, size=(64, 3))
    inputs = rng.normal(size=(64, 2))
    inputs[::4, 1] = 0.0
    inputs[1::8, 1] = -0.0
    dt = 0.01
    half = 0.5 * inputs[:, 1] * dt
    chord = inputs[:, 0] * dt * np.sinc(half / np.pi)
    out = unicycle_step(poses, inputs, dt)
    assert out[:, 0].tobytes() == (poses[:, 0] + chord * np.cos(poses[:, 2] + half)).tobytes()
    assert out[:, 1].tobytes() == (poses[:, 1] + chord * np.sin(poses[:, 2] + half)).tobytes()
