import math
import subprocess
import sys

import numpy as np
import pytest

from zflock.agent import laws
from zflock.agent.config import AgentConfig, Gains
from zflock.agent.step import AgentState, agent_step, initial_state
from zflock.agent.messages import Sensing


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


@pytest.mark.parametrize("observer", laws.OBSERVER_KINDS)
def test_agreeing_estimates_give_an_observer_rate_of_exactly_zero(observer):
    # six neighbours and the reference all at the agent's own estimate; heading 0, so the
    # compass frame is the body frame without round-off: the estimate must not move at all
    own = np.array([[0.1, 0.3]])
    cfg = config(observer=observer, compass=True, neighbours=(2, 3, 4, 5, 6, 7), distances=(1.0,) * 6)
    s = sensing(compass=0.0, rel_positions=np.tile([1.0, 0.0], (6, 1)), rel_headings=np.zeros(6), references=own.copy())
    out = agent_step(cfg, AgentState(own.copy(), np.zeros(2)), s, np.tile(own, (6, 1, 1)), np.zeros((6, 2)))
    assert [list(r) for r in out.state.estimates] == own.tolist()


def composed_laws(cfg: AgentConfig, state: AgentState, s: Sensing, nbr_est, nbr_vel, observed, present):
    """One step written as the composition of :mod:`zflock.agent.laws`, the way the paper reads:
    what the step must compute. Returns (u, theta~, v, w, next estimates, own velocity)."""
    g = cfg.gains
    if cfg.compass:
        heading, rot_t = s.compass, np.array(laws.rotation(s.compass)).T
        p_ij, refs = -(s.rel_positions @ rot_t), None if s.references is None else s.references @ rot_t
    else:
        heading, p_ij, refs = 0.0, -s.rel_positions, s.references
        turns = [np.array(laws.rotation(a)) for a in s.rel_headings]
        nbr_est = np.array([e @ r.T for e, r in zip(nbr_est, turns)])
        nbr_vel = np.array([v @ r.T for v, r in zip(nbr_vel, turns)])
    p_ij, nbr_vel = p_ij[present], nbr_vel[present]
    z = laws.squared_distance_errors(p_ij, np.asarray(cfg.distances)[present])
    sigma = laws.create_observer_direction(cfg.observer, cfg.observer_epsilon)
    est = state.estimates
    rates = np.array([-a * np.array(sigma(*laws.consensus_sum(est[k], nbr_est[observed][:, k],
                                                                None if refs is None else refs[k])))
                      for k, a in enumerate(g.alpha)])

    def feedthrough(x):
        return x[0] if cfg.law == "flocking" else x[0] + g.k_t * x[1]

    leader = cfg.is_target_leader
    u = g.k_t * refs[1] + refs[0] if leader else laws.formation_term(p_ij, z, g.k_a) + feedthrough(est)
    theta_tilde = laws.heading_error(u, heading)
    v = laws.clamp(laws.speed(u, theta_tilde), cfg.v_max)
    own_vel = v * np.array([math.cos(heading), math.sin(heading)])
    if leader:
        rate = s.reference_rate @ rot_t if cfg.compass else s.reference_rate
        ref_rates = np.array([rate, refs[0] - own_vel])
    if cfg.theta_d_rate == "paper":
        u_dot = ref_rates[0] + g.k_t * ref_rates[1] if leader else \
            laws.formation_term_rate(p_ij, z, g.k_a, own_vel, nbr_vel) + feedthrough(rates)
        theta_d_rate = laws.theta_d_rate_paper(u, u_dot)
    elif state.has_history:
        theta_d_rate = laws.theta_d_rate_backward(theta_tilde, state.prev_theta_tilde, state.prev_w, cfg.dt)
    else:
        theta_d_rate = 0.0
    w = laws.clamp(laws.turn_rate(theta_tilde, theta_d_rate, g.c), cfg.w_max)
    measured = leader and cfg.leader_estimates == "measured"
    next_est = refs + cfg.dt * ref_rates if measured else est + cfg.dt * rates
    if not cfg.compass:
        back = np.array(laws.rotation(-w * cfg.dt)).T
        next_est, own_vel = next_est @ back, own_vel @ back
    return u, theta_tilde, v, w, next_est, own_vel


@pytest.mark.parametrize("law, leader_estimates", [("flocking", "measured"), ("target", "measured"), ("target", "observer")])
@pytest.mark.parametrize("observer", ["sign", "unit", "boundary"])
@pytest.mark.parametrize("compass", [False, True])
@pytest.mark.parametrize("theta_d_rate", ["paper", "backward"])
def test_the_step_computes_what_composing_the_laws_computes(law, leader_estimates, observer, compass, theta_d_rate):
    rng = np.random.default_rng([len(law), len(observer), compass, len(theta_d_rate), len(leader_estimates)])
    k = 1 if law == "flocking" else 2
    for case in range(40):
        m = int(rng.integers(1, 7))
        pinned, limits = bool(case % 2), (None, None) if case % 3 else (0.4, 0.6)
        cfg = config(neighbours=tuple(range(2, m + 2)), distances=tuple(rng.uniform(0.3, 2.0, m)), law=law,
                     gains=Gains(k_a=1.3, c=2.5, alpha=tuple(rng.uniform(0.05, 0.5, k)), k_t=0.7),
                     observer=observer, compass=compass, theta_d_rate=theta_d_rate, pinned=pinned,
                     initial_estimates=((0.0, 0.0),) * k, v_max=limits[0], w_max=limits[1],
                     leader_estimates=leader_estimates)
        s = sensing(rel_positions=rng.standard_normal((m, 2)), rel_headings=rng.uniform(-3.0, 3.0, m),
                    compass=float(rng.uniform(-3.0, 3.0)) if compass else None,
                    references=rng.standard_normal((k, 2)) if pinned else None,
                    reference_rate=rng.standard_normal(2) if pinned and law == "target" else None)
        state = AgentState(rng.standard_normal((k, 2)), rng.standard_normal(2), 0.3, -0.2, has_history=case % 4 > 0)
        nbr_est, nbr_vel = rng.standard_normal((m, k, 2)), rng.standard_normal((m, 2))
        observed, present = rng.random(m) < 0.7, rng.random(m) < 0.8
        given = (observed, present) if case % 5 else (None, None)
        out = agent_step(cfg, state, s, nbr_est, nbr_vel, *given)
        u, theta_tilde, v, w, next_est, own_vel = composed_laws(
            cfg, state, s, nbr_est, nbr_vel, *(np.ones(m, bool) if g is None else g for g in given))
        np.testing.assert_allclose(out.command.u, u, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose([out.command.theta_tilde, out.command.v, out.command.w], [theta_tilde, v, w],
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out.state.estimates, next_est, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out.state.velocity, own_vel, rtol=1e-12, atol=1e-12)
        assert out.estimate.estimates is out.state.estimates and out.command.estimates is state.estimates


@pytest.mark.processes
def test_the_pure_step_imports_no_codec_and_no_transport():
    # a fresh interpreter: this test process has msgpack and zenoh loaded already
    probe = "import sys, zflock.agent.step; print(sorted({'msgpack', 'zenoh'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.processes
def test_the_modules_of_an_agent_process_import_no_numpy():
    probe = ("import sys, zflock.agent.__main__, zflock.agent.runner, zflock.agent.realtime, zflock.agent.process, "
             "zflock.agent.faults.control, zflock.agent.gpio, zflock.agent.ros2.body; print('numpy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
