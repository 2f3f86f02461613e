"""The fates of all links x ticks as arrays against the scalar fates, message by message:
every delay (to the bit), cause and copy count, every delivery tick and every held message,
on many random plans; and the array form of every model against its scalar form."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from zflock.agent.faults import (
    BoundedPareto, Constant, Empirical, Faults, FourState, GilbertElliott, HoldLast, Pattern, Ramp, TruncatedNormal,
    Uniform, parse_fault_table, run_links,
)
from zflock.agent.faults.fate_tables import CAUSES, fate_table, frozen_table

DT = 0.01
TICKS = 300  # past one block of 256 draws
N = 3
LINKS = run_links(N, np.array([[0, 1], [1, 2]]))  # 4 estimate links, 3 sensing, 3 command
EST_PAIRS = [[s, d] for c, s, d in LINKS if c == "est"]

prob = st.floats(0.0, 1.0)
secs = st.floats(0.0, 0.06)
times = st.floats(0.0, TICKS * DT)


def ramp(values):
    """A number, or a timeline of 1-3 points with increasing times."""
    timeline = st.lists(st.tuples(times, values), min_size=1, max_size=3, unique_by=lambda p: p[0]).map(
        lambda pts: [[t, v] for t, v in sorted(pts)])
    return st.one_of(values, timeline)


@st.composite
def window(draw):
    start = draw(st.floats(0.0, TICKS * DT * 0.8))
    if draw(st.booleans()):
        return {"from": start}
    return {"from": start, "until": start + draw(st.floats(0.01, TICKS * DT))}


@st.composite
def loss_model(draw):
    kind = draw(st.sampled_from(["bernoulli", "gilbert", "4state", "pattern"]))
    if kind == "bernoulli":
        return {"model": kind, "p": draw(ramp(prob))}
    if kind == "gilbert":
        return {"model": kind, "p": draw(ramp(prob)), "r": draw(ramp(prob)), "1-h": draw(ramp(prob)),
                "1-k": draw(ramp(prob))}
    if kind == "4state":
        p13, p31 = draw(prob), draw(prob)
        return {"model": kind, "p13": p13, "p14": draw(st.floats(0.0, 1.0 - p13)), "p31": p31,
                "p32": draw(st.floats(0.0, 1.0 - p31)), "p23": draw(prob)}
    every = draw(st.integers(0, 5))
    out = {"model": kind, "every": every, "offset": draw(st.integers(0, max(every - 1, 0)))}
    if every == 0 or draw(st.booleans()):
        start = draw(times)
        out["windows"] = [[start, start + draw(st.floats(0.01, 1.0))]]
    return out


@st.composite
def delay_model(draw):
    kind = draw(st.sampled_from(["constant", "uniform", "normal", "pareto"]))
    if kind == "constant":
        return {"model": kind, "value": draw(ramp(secs))}
    if kind == "uniform":
        low = draw(secs)
        return {"model": kind, "low": low, "high": low + draw(secs)}
    if kind == "normal":
        return {"model": kind, "mean": draw(ramp(secs)), "std": draw(st.floats(0.0, 0.02))}
    low = draw(st.floats(0.001, 0.03))
    return {"model": kind, "shape": draw(st.floats(0.5, 3.0)), "low": low, "high": low + draw(st.floats(0.001, 0.05))}


@st.composite
def link_rule(draw):
    rule = {"channels": draw(st.lists(st.sampled_from(["est", "sense", "cmd"]), min_size=1, max_size=3, unique=True))}
    if rule["channels"] == ["est"] and draw(st.booleans()):
        rule["links"] = draw(st.lists(st.sampled_from(EST_PAIRS), min_size=1, max_size=4, unique_by=tuple))
    rule.update(draw(window()))
    for key, strategy in (("loss", loss_model()), ("delay", delay_model()), ("duplicate", ramp(prob)),
                          ("order", st.sampled_from(["fifo", "reorder"]))):
        if draw(st.booleans()):
            rule[key] = draw(strategy)
    if draw(st.integers(0, 5)) == 0:  # a rate limit: that link is decided message by message
        rule["rate"] = {"per_s": draw(st.floats(20.0, 200.0)), "queue": draw(st.integers(0, 3)),
                        "drop": draw(st.sampled_from(["newest", "oldest"]))}
    return rule


@st.composite
def fault_table(draw):
    table = {"link": draw(st.lists(link_rule(), min_size=1, max_size=3))}
    if draw(st.booleans()):
        table["partition"] = [{"groups": [[1], [2, 3]], **draw(window())}]
    if draw(st.booleans()):
        agents = draw(st.lists(st.integers(1, N), min_size=1, max_size=N, unique=True))
        table["freeze"] = [{"agents": agents, **draw(window())}]
    return table


def fate_of(table, row, seq):
    delays = table.delays[row, seq]
    code = table.cause[row, seq]
    return tuple(delays[~np.isnan(delays)].tolist()), CAUSES[code - 1] if code else "", int(table.copies[row, seq])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fault_table(), st.integers(0, 2**32))
def test_the_table_decides_every_message_as_the_scalar_fates_do(data, seed):
    plan = parse_fault_table(data, "random plan", N)
    table = fate_table(Faults(plan, DT, seed), LINKS, TICKS)
    scalar = Faults(plan, DT, seed)
    due, held = table.due, table.held
    for row, link in enumerate(LINKS):
        scalar_link = scalar.link(*link)
        hold = HoldLast(scalar_link)
        for seq in range(TICKS):
            fate = scalar_link.fate(seq)
            assert fate_of(table, row, seq) == (fate.delays, fate.cause, fate.copies), (link, seq)
            assert tuple(d for d in due[row, seq] if d >= 0) == scalar_link.due(seq)
            newest = hold.at(seq)
            assert held[row, seq] == (-1 if newest is None else newest)


def test_a_plan_with_a_live_change_is_decided_by_its_links():
    loss = {"link": [{"loss": {"model": "bernoulli", "p": 0.5}}]}
    delay = {"link": [{"delay": {"model": "constant", "value": 0.03}}]}
    faults = Faults(parse_fault_table(loss, "loss", N), DT, 3)
    faults.change(100, parse_fault_table(delay, "delay", N))
    table = fate_table(faults, LINKS, 200)
    est = LINKS.index(("est", 1, 2))
    assert {fate_of(table, est, s)[1] for s in range(100)} == {"", "loss"}
    # after the change: nothing lost, everything 3 ticks late
    assert all(fate_of(table, est, s)[1] == "" for s in range(100, 200))
    np.testing.assert_array_equal(table.due[est, 100:, 0], np.arange(103, 203))


def test_no_plan_is_every_message_on_time():
    table = fate_table(Faults(None, DT, 1), LINKS, 5)
    assert all(fate_of(table, r, s) == ((0.0,), "", 1) for r in range(len(LINKS)) for s in range(5))
    np.testing.assert_array_equal(table.held, np.tile(np.arange(5), (len(LINKS), 1)))


def test_frozen_table_follows_the_freeze_windows():
    plan = parse_fault_table({"freeze": [{"agents": [2], "from": 0.02, "until": 0.04}]}, "freeze", N)
    frozen = frozen_table(plan, np.arange(1, N + 1), np.arange(6) * DT)
    np.testing.assert_array_equal(frozen, [[0] * 6, [0, 0, 1, 1, 0, 0], [0] * 6])


def test_ramp_values_interpolate_and_hold_as_at():
    r = Ramp(((1.0, 0.0), (3.0, 4.0), (4.0, 1.0)))
    t = np.array([0.0, 1.0, 2.0, 2.5, 3.0, 3.5, 4.0, 9.0])
    np.testing.assert_allclose(r.values(t), [0.0, 0.0, 2.0, 3.0, 4.0, 2.5, 1.0, 1.0], rtol=0, atol=0)
    np.testing.assert_array_equal(r.values(t), [r.at(x) for x in t])
    np.testing.assert_array_equal(Ramp.constant(0.3).values(t), np.full(len(t), 0.3))


@pytest.mark.parametrize("model", [
    Constant(Ramp(((0.0, 0.01), (1.0, 0.03)))),
    Uniform(Ramp.constant(0.01), Ramp(((0.0, 0.02), (2.0, 0.05)))),
    TruncatedNormal(Ramp.constant(0.02), Ramp.constant(0.01), Ramp.constant(0.0), Ramp.constant(0.05)),
    BoundedPareto(Ramp.constant(1.5), Ramp.constant(0.01), Ramp.constant(0.2)),
    Empirical("trace", (0.004, 0.01, 0.02, 0.5)),
])
def test_delay_models_in_array_form_give_the_same_seconds(model):
    rng = np.random.default_rng(5)
    u, t = rng.random(500), rng.random(500) * 3.0
    np.testing.assert_array_equal(model.seconds_many(u, t), [model.seconds(a, b) for a, b in zip(u, t)])


def test_the_empirical_model_picks_the_trace_entry_of_each_draw():
    model = Empirical("trace", (0.1, 0.2, 0.3, 0.4))
    np.testing.assert_allclose(model.seconds_many(np.array([0.0, 0.26, 0.5, 0.999]), np.zeros(4)),
                               [0.1, 0.2, 0.3, 0.4], rtol=0, atol=0)


FOUR_STATE = FourState(*(Ramp.constant(p) for p in (0.2, 0.3, 0.4, 0.5, 0.1)))
NAMES = {GilbertElliott: ["good", "bad"], FourState: [1, 2, 3, 4]}  # the scalar states, by code


@pytest.mark.parametrize("model", [
    GilbertElliott(Ramp.constant(0.3), Ramp(((0.0, 0.2), (2.0, 0.6))), Ramp.constant(0.9), Ramp.constant(0.1)),
    FOUR_STATE,
])
def test_chain_tables_give_each_states_step(model):
    rng = np.random.default_rng(2)
    u1, u2, t = rng.random(400), rng.random(400), rng.random(400) * 3.0
    nxt, lost = model.tables(u1, u2, np.arange(400), t)
    names = NAMES[type(model)]
    for k in range(400):
        for code, state in enumerate(names):
            verdict, after = model.step(state, u1[k], u2[k], k, t[k])
            assert (bool(lost[k, code]), names[nxt[k, code]]) == (verdict, after)


@pytest.mark.parametrize("model", [Pattern(3, 1, ((0.5, 0.7),)), Pattern(0, 0, ((0.1, 0.2), (1.0, 1.5)))])
def test_pattern_tables_mark_the_pattern(model):
    seq = np.arange(200)
    t = seq * 0.0625  # exact times: windows hold whole messages
    _, lost = model.tables(np.zeros(200), np.zeros(200), seq, t)
    np.testing.assert_array_equal(lost[:, 0], [model.step(None, 0.0, 0.0, int(s), float(x))[0] for s, x in zip(seq, t)])
    # every third from 1 (67) and 8..11 (10 in both); 2..3 and 16..23
    assert lost[:, 0].sum() == (67 + 4 - 1 if model.every else 2 + 8)


def test_a_chain_restarts_when_another_loss_rule_takes_over():
    # Gilbert with a Bad state that is never left, then Bernoulli(0), then the same Gilbert
    # again: the second phase starts in Good (a message lost only after a new transition)
    gilbert = {"model": "gilbert", "p": 1.0, "r": 0.0}
    rules = [{"loss": gilbert, "until": 0.5}, {"loss": {"model": "bernoulli", "p": 0.0}, "from": 0.5, "until": 1.0},
             {"loss": gilbert, "from": 1.0}]
    faults = Faults(parse_fault_table({"link": rules}, "restart", N), DT, 1)
    table = fate_table(faults, LINKS, 150)
    causes = [fate_of(table, LINKS.index(("est", 1, 2)), s)[1] for s in range(150)]
    # message 0 meets Good, every later one of the phase Bad; phase 2 loses nothing
    assert causes[:50] == [""] + ["loss"] * 49
    assert causes[50:100] == [""] * 50
    assert causes[100:] == [""] + ["loss"] * 49
