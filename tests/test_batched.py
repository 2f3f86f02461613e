"""The batched engine against the per-agent reference: every run of a batch, under faults
and with sensing noise, equals the reference run of the same scenario to rounding."""

import numpy as np
import pytest

from tests.support import shortened
from zflock.agent.faults import Faults, parse_fault_text
from zflock.agent.inbox import AgentInbox, CommandInbox
from zflock.tools.batched import BatchError, run_batch, run_schedule
from zflock.tools.reference import run_reference
from zflock.world.scenario_file import load_scenario
from zflock.world.sensing import NoiseModel

KEYS = ("poses", "inputs", "heading_errors", "estimates", "distance_errors")

# every kind of fault the plans know, early enough to matter in a 1.5 s run (dt = 10 ms)
PLANS = {
    "loss-delay": """
[faults]
[[faults.link]]
loss = { model = "bernoulli", p = 0.3 }
delay = { model = "constant", value = 0.02 }
""",
    "bursts-jitter-duplicates-staleness": """
[faults]
staleness = "max_age"
max_age = 0.03
[[faults.link]]
loss = { model = "gilbert", p = 0.1, r = 0.3 }
delay = { model = "uniform", low = 0.0, high = 0.05 }
order = "reorder"
duplicate = 0.2
""",
    "partition-freeze": """
[faults]
[[faults.partition]]
groups = [[1, 2], [3, 4, 5]]
from = 0.2
until = 0.7
[[faults.freeze]]
agents = [3]
from = 0.3
until = 0.6
[[faults.freeze]]
agents = [5]
from = 0.0
until = 0.1
""",
    "sense-and-command-faults": """
[faults]
[[faults.link]]
channels = ["sense"]
loss = { model = "pattern", every = 3 }
[[faults.link]]
channels = ["cmd"]
loss = { model = "bernoulli", p = 0.2 }
delay = { model = "constant", value = 0.03 }
[[faults.link]]
channels = ["est"]
rate = { per_s = 60.0, queue = 2 }
""",
}


def plan(name, n=5):
    return parse_fault_text(PLANS[name], name, n)


def assert_batch_matches(scenarios, atol=1e-9):
    results = run_batch(scenarios)
    assert len(results) == len(scenarios)
    for scenario, (metrics, recorder) in zip(scenarios, results):
        ref_metrics, ref = run_reference(scenario, None)
        a, b = ref.series(), recorder.series()
        for key in KEYS:
            np.testing.assert_allclose(b[key], a[key], rtol=0, atol=atol, err_msg=f"{scenario.seed}: {key}")
        assert metrics["settle_time_s"] == ref_metrics["settle_time_s"]
        assert metrics.get("faults") == ref_metrics.get("faults")
    return results


def test_a_batch_of_faulty_runs_equals_each_reference_run(paper):
    base = shortened(paper, 1.5)
    runs = [base.with_faults(plan(name)).with_seed(10 + i) for i, name in enumerate(PLANS)]
    runs.append(base.with_seed(3))  # and one without faults in the same batch
    results = assert_batch_matches(runs)
    # the faults did something: the partition-freeze run held agent 3 still
    frozen = results[2][1].series()["inputs"]
    assert results[2][0]["faults"]["totals"]["est"]["dropped"] > 0
    assert np.abs(frozen[:, 2]).max() > 0


def test_noise_and_faults_and_mixed_observers_in_one_batch(paper):
    base = shortened(paper, 1.5, compass=False, observer="unit", noise=NoiseModel(0.002, 0.01, 0.01))
    runs = [
        base.with_faults(plan("bursts-jitter-duplicates-staleness")).with_seed(1),
        shortened(base, 1.5, observer="boundary", observer_epsilon=0.02).with_faults(plan("loss-delay")).with_seed(2),
        shortened(base, 1.5, observer="boundary", observer_epsilon=0.05).with_seed(3),
    ]
    assert_batch_matches(runs)


@pytest.mark.parametrize("leader_estimates", ["measured", "observer"])
def test_target_runs_in_a_batch(leader_estimates):
    base = shortened(load_scenario("paper-target"), 1.5, leader_estimates=leader_estimates)
    assert_batch_matches([base.with_faults(plan("loss-delay")).with_seed(4),
                          base.with_faults(plan("partition-freeze")).with_seed(5)])


def test_backward_rate_and_actuator_limits_under_faults(paper):
    base = shortened(paper, 1.5, theta_d_rate="backward", v_max=0.2, w_max=3.0)
    assert_batch_matches([base.with_faults(plan("partition-freeze")), base.with_faults(plan("sense-and-command-faults"))])


def test_schedule_of_a_constant_delay_and_a_pattern_loss(paper):
    # 2 ticks of delay on every estimate; agent 1's commands: every second one lost
    text = """
[faults]
[[faults.link]]
delay = { model = "constant", value = 0.02 }
[[faults.link]]
channels = ["cmd"]
links = [[1, 0]]
loss = { model = "pattern", every = 2 }
"""
    s = shortened(paper, 0.05).with_faults(parse_fault_text(text, "t", 5))  # ticks 0..5
    sc = run_schedule(s)
    # agent 1 has neighbours 2..5 (four of them): nothing before tick 2, then tick t - 2
    np.testing.assert_array_equal(sc.est[:, 0, :4], [[-1] * 4, [-1] * 4, [0] * 4, [1] * 4, [2] * 4, [3] * 4])
    np.testing.assert_array_equal(sc.observed[:, 0, :4], [[False] * 4] * 2 + [[True] * 4] * 4)
    # ticks 0, 2, 4 lost: the world applies (0, 0) at tick 0, then the newest odd tick
    np.testing.assert_array_equal(sc.cmd[:, 0], [-1, 1, 1, 3, 3, 5])
    np.testing.assert_array_equal(sc.cmd[:, 1], np.arange(6))
    np.testing.assert_array_equal(sc.sense, np.tile(np.arange(6)[:, None], (1, 5)))
    assert sc.lags() == (0, 2, 1)


@pytest.mark.parametrize("name", list(PLANS))
def test_the_schedule_is_what_the_reference_receivers_use(paper, name):
    # the schedule from the fate tables against the per-agent receivers, tick by tick
    s = shortened(paper, 1.5).with_faults(plan(name)).with_seed(21)
    sc = run_schedule(s)
    faults = Faults(s.faults, s.dt, s.seed)
    inboxes = [AgentInbox(s.agent_config(i + 1, "batched"), faults) for i in range(s.n)]
    commands = CommandInbox(s.n, faults)
    for tick in range(s.ticks):
        for i, inbox in enumerate(inboxes):
            use = inbox.at(tick)
            m = len(use.estimates)
            assert sc.sense[tick, i] == use.sense
            assert sc.est[tick, i, :m].tolist() == [-1 if x is None else x for x in use.estimates]
            assert sc.observed[tick, i, :m].tolist() == ([True] * m if use.observed is None else use.observed)
            assert sc.frozen[tick, i] == use.frozen
        assert sc.cmd[tick].tolist() == [-1 if x is None else x for x in commands.at(tick)]


def test_runs_that_cannot_share_a_batch_are_refused(paper):
    a = shortened(paper, 0.1)
    with pytest.raises(BatchError, match="a batch shares everything but seed, faults and observer kind"):
        run_batch([a, shortened(paper, 0.2)])
    with pytest.raises(BatchError, match="held-message history needs .* MB, over the budget of 0 MB"):
        run_batch([a.with_faults(plan("loss-delay"))], memory_budget=1000)
