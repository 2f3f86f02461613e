import math

import numpy as np
import pytest

from agent.config import AgentConfig, Gains
from agent.step import AgentState, agent_step, initial_state
from agent.wire import Sensing


def config(**changes) -> AgentConfig:
    base = dict(
        run_id="t",
        agent_id=1,
        neighbours=(2,),
        distances=(1.0,),
        law="flocking",
        gains=Gains(k_a=1.0, c=2.0, alpha=(0.1,)),
        observer="unit",
        observer_epsilon=1e-3,
        theta_d_rate="backward",
        compass=False,
        pinned=True,
        dt=0.1,
        initial_estimates=((0.0, 0.0),),
    )
    base.update(changes)
    return AgentConfig(**base)


def sensing(**changes) -> Sensing:
    base = dict(
        tick=0,
        t=0.0,
        rel_positions=np.array([[2.0, 0.0]]),  # the neighbour 2 m ahead
        rel_headings=np.array([math.pi / 2]),  # ... and turned left by 90 degrees
        references=np.array([[0.0, 1.0]]),  # v0 points to our left
    )
    base.update(changes)
    return Sensing(**base)


def test_step_by_hand_in_the_body_frame():
    cfg = config()
    state = AgentState(estimates=np.array([[0.0, 6.0]]), velocity=np.zeros(2))
    # neighbour's estimate [0, -1] in its frame is [1, 0] in ours (turned by +90 deg)
    out = agent_step(cfg, state, sensing(), np.array([[[0.0, -1.0]]]), np.zeros((1, 2)))
    # p_ij = [-2, 0], z = 4 - 1 = 3, formation term = -1 * 3 * [-2, 0] = [6, 0]; u = [6, 0] + v^ = [6, 6]
    np.testing.assert_allclose(out.command.u, [6.0, 6.0])
    assert out.command.theta_tilde == pytest.approx(-math.pi / 4)
    assert out.command.v == pytest.approx(6.0)  # 6 sqrt2 cos(pi/4)
    assert out.command.w == pytest.approx(math.pi / 2)  # -2 * (-pi/4) + 0 (no history yet)
    # s = (v^ - v^_j) + (v^ - v0) = ([0, 6] - [1, 0]) + ([0, 6] - [0, 1]) = [-1, 11]
    s = np.array([-1.0, 11.0])
    step = cfg.dt * -0.1 * s / np.linalg.norm(s)
    a = math.pi / 2 * cfg.dt  # the body turns by w dt: the estimate is carried back by -a
    back = np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    np.testing.assert_allclose(out.state.estimates[0], back @ (np.array([0.0, 6.0]) + step))
    np.testing.assert_allclose(out.state.velocity, back @ np.array([6.0, 0.0]))
    np.testing.assert_allclose(out.estimate.estimates, out.state.estimates)
    assert out.estimate.tick == 1 and out.command.tick == 0


def test_backward_rate_uses_own_history():
    cfg = config()
    state = AgentState(estimates=np.array([[0.0, 6.0]]), velocity=np.zeros(2), prev_theta_tilde=-0.7, prev_w=0.3, has_history=True)
    out = agent_step(cfg, state, sensing(), np.array([[[0.0, -1.0]]]), np.zeros((1, 2)))
    rate = 0.3 - (-math.pi / 4 + 0.7) / cfg.dt
    assert out.command.w == pytest.approx(math.pi / 2 + rate)


def test_compass_frame_gives_the_same_command_as_the_body_frame():
    """With exact sensing the two frames are one law: same u (rotated), theta~, v, w."""
    heading = 0.8
    body = config(observer="boundary", theta_d_rate="paper")
    comp = config(observer="boundary", theta_d_rate="paper", compass=True)
    rot = np.array([[math.cos(heading), -math.sin(heading)], [math.sin(heading), math.cos(heading)]])
    est_body = np.array([[0.1, 0.2]])
    nbr_body = np.array([[[0.0, -1.0]]])  # neighbour frame (its heading: ours + 90 deg)
    nbr_rot = np.array([[math.cos(heading + math.pi / 2), -math.sin(heading + math.pi / 2)], [math.sin(heading + math.pi / 2), math.cos(heading + math.pi / 2)]])
    nbr_vel = np.array([[0.3, 0.0]])
    out_b = agent_step(body, AgentState(est_body, np.zeros(2)), sensing(), nbr_body, nbr_vel)
    out_c = agent_step(
        comp,
        AgentState(est_body @ rot.T, np.zeros(2)),
        sensing(compass=heading),
        nbr_body @ nbr_rot.T,
        nbr_vel @ nbr_rot.T,
    )
    np.testing.assert_allclose(out_c.command.u, rot @ out_b.command.u, atol=1e-12)
    for field in ("theta_tilde", "v", "w"):
        assert getattr(out_c.command, field) == pytest.approx(getattr(out_b.command, field), abs=1e-12)


def test_zero_u_means_do_not_turn():
    cfg = config(pinned=False)
    # neighbour exactly at distance 1 and no estimate: u = 0
    out = agent_step(cfg, AgentState(np.zeros((1, 2)), np.zeros(2)), sensing(rel_positions=np.array([[1.0, 0.0]]), references=None), np.zeros((1, 1, 2)), np.zeros((1, 2)))
    assert (out.command.v, out.command.w, out.command.theta_tilde) == (0.0, 0.0, 0.0)


def test_actuator_limits_are_applied_by_the_agent():
    cfg = config(v_max=0.5, w_max=0.2)
    out = agent_step(cfg, AgentState(np.array([[0.0, 6.0]]), np.zeros(2)), sensing(), np.array([[[0.0, -1.0]]]), np.zeros((1, 2)))
    assert (out.command.v, out.command.w) == (0.5, 0.2)


def test_initial_state_uses_configured_estimates():
    cfg = config(initial_estimates=((0.5, -0.5),))
    np.testing.assert_allclose(initial_state(cfg, sensing()).estimates, [[0.5, -0.5]])
