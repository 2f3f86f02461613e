"""The receiver's side of the fault plan in lockstep: which message each process uses.

In lockstep every message is physically sent and received (the lockstep beat needs the
world's sensing and every agent's command of each tick); the fault plan decides which of
them the receiver may *use*. For each link the receiver uses the newest message delivered so
far (hold-last, :class:`agent.faults.HoldLast`) and knows its age; because every fate is
computable, it knows exactly which physical messages it must wait for, so a run under faults
is as deterministic as one without. The agent process, the world process and the in-process
reference all decide through this module, which is what keeps them bit for bit equal.

Decisions, per channel:

* ``est``: a neighbour with nothing delivered yet, or (``staleness = "max_age"``) whose
  newest estimate is older than the maximum age, is left out of the observer sum; its
  held velocity (zero before its first delivery) still enters the theta_d rate term.
* ``sense``: the agent computes with its newest delivered sensing as if it were current
  (stale relative positions, headings and v0); the first sensing is never impaired.
* ``cmd``: the world applies each agent's newest delivered command; before the first one
  it applies (v, w) = (0, 0). A dropped command therefore means the robot keeps its last
  inputs (no watchdog in simulation).
* freeze: a frozen agent does not compute; it sends its last command and estimate again as
  the lockstep beat, and the plan drops them (it neither sends nor receives).

Before any of that, every receiver of both clocks takes a payload through :func:`accept`
(decoded, from the expected sender, or counted as rejected), and agents of both clocks
account what they saw in a :class:`Received`.
"""

from __future__ import annotations

from collections import Counter
from contextlib import nullcontext
from dataclasses import dataclass, field, replace

from zflock.agent.config import AgentConfig
from zflock.agent.faults import WORLD, Faults, HoldLast
from zflock.agent.messages import Array, Command, Estimate, Sensing, as_list
from zflock.agent.wire import Codec, WireError


def accept(codec: Codec, payload: bytes, sender: int | None, rejected: Counter, lock=None):
    """``(kind, sender, tick, body)`` of a valid message from ``sender`` (None: anyone), or
    None: a payload that does not decode is counted in ``rejected`` under its reason, one
    from another sender under ``"sender"`` (holding ``lock``, when given, to count)."""
    try:
        kind, origin, tick, body = codec.decode(payload)
    except WireError as exc:
        reason = exc.reason
    else:
        if sender is None or origin == sender:
            return kind, origin, tick, body
        reason = "sender"
    with lock or nullcontext():
        rejected[reason] += 1
    return None


@dataclass
class Received:
    """What an agent process saw, in either clock; ``references_received`` counts sensing
    messages that carried reference signals (v0, or the target's), which only pinned agents
    may get."""

    agent_id: int
    stop_reason: str = ""
    keys_received: set[str] = field(default_factory=set)
    references_received: int = 0
    rejected: Counter = field(default_factory=Counter)


@dataclass(frozen=True)
class TickInputs:
    """What agent i uses at one tick.

    Attributes
    ----------
    sense : int
        Tick of the sensing it uses.
    estimates : tuple of (int or None)
        Per neighbour (config order), the tick of the estimate it uses; None: nothing yet.
    ages : (m,) int
        ``tick - estimates[j]`` (-1 where nothing was delivered yet), ticks.
    observed : (m,) bool or None
        Neighbours in the observer sum; None means all of them.
    frozen : bool
    present : (m,) bool or None
        Neighbours in the formation sums; None means all of them (lost ones are not).
    """

    sense: int
    estimates: tuple[int | None, ...]
    ages: list[int]
    observed: list[bool] | None
    frozen: bool
    present: list[bool] | None = None


class AgentInbox:
    """The fault plan as agent ``cfg.agent_id`` receives it; ask tick by tick, in order."""

    def __init__(self, cfg: AgentConfig, faults: Faults):
        self.cfg = cfg
        self.faults = faults
        self._sense = HoldLast(faults.link("sense", WORLD, cfg.agent_id))
        self._est = [HoldLast(faults.link("est", j, cfg.agent_id)) for j in cfg.neighbours]
        self._zero_ages = [0] * len(cfg.neighbours)

    def at(self, tick: int) -> TickInputs:
        if not self.faults.active:  # everything on time: the messages of this tick
            return TickInputs(tick, (tick,) * len(self._est), self._zero_ages, None, False)
        seqs = tuple(h.at(tick) for h in self._est)
        ages = [-1 if s is None else tick - s for s in seqs]
        max_age = self.faults.max_age_ticks(tick)
        fresh = [a >= 0 for a in ages] if max_age is None else [0 <= a <= max_age for a in ages]
        return TickInputs(
            sense=self._sense.at(tick),
            estimates=seqs,
            ages=ages,
            observed=None if all(fresh) else fresh,
            frozen=self.faults.frozen(self.cfg.agent_id, tick),
        )


def neighbour_arrays(cfg: AgentConfig, messages: list[Estimate | None]) -> tuple[list, list]:
    """``(estimates (m, K, 2), velocities (m, 2))`` of the held neighbour messages, as lists;
    zeros where nothing was delivered yet (those rows are outside the observer sum)."""
    zeros = [(0.0, 0.0)] * cfg.n_estimates
    est = [zeros if m is None else as_list(m.estimates) for m in messages]
    vel = [(0.0, 0.0) if m is None else as_list(m.velocity) for m in messages]
    return est, vel


def sensing_for(sensing: Sensing, tick: int, dt: float) -> Sensing:
    """A held sensing used at ``tick`` (its measurements unchanged)."""
    return sensing if sensing.tick == tick else replace(sensing, tick=tick, t=tick * dt)


def frozen_beat(
    cfg: AgentConfig, estimate: Estimate, command: Command | None, tick: int
) -> tuple[Estimate, Command]:
    """What a frozen agent sends at ``tick``: its last estimate and command again (the
    plan drops both), or a still command if it never computed one."""
    est = replace(estimate, tick=tick + 1)
    if command is None:
        return est, still_command(cfg.agent_id, tick, estimate.estimates)
    return est, replace(command, tick=tick)


def still_command(sender: int, tick: int, estimates: Array) -> Command:
    """(v, w) = (0, 0): what the world applies before an agent's first delivered command."""
    return Command(sender=sender, tick=tick, v=0.0, w=0.0, theta_tilde=0.0, u=(0.0, 0.0), estimates=estimates)


class CommandInbox:
    """The fault plan as the world receives commands: per agent, the tick of the command
    to apply (None before the first delivered one)."""

    def __init__(self, n: int, faults: Faults):
        self.faults = faults
        self._cmd = [HoldLast(faults.link("cmd", i, WORLD)) for i in range(1, n + 1)]

    def at(self, tick: int) -> list[int | None]:
        if not self.faults.active:
            return [tick] * len(self._cmd)
        return [h.at(tick) for h in self._cmd]


def applied_commands(actual: list[Command], seqs: list[int | None], held: list[dict[int, Command]]) -> list[Command]:
    """The commands the world applies at one tick: per agent the held one of tick
    ``seqs[i]`` from ``held[i]`` (tick -> Command), or a still command."""
    out = []
    for cmd, seq, store in zip(actual, seqs, held):
        if seq is None:
            out.append(still_command(cmd.sender, cmd.tick, cmd.estimates))
        else:
            out.append(store[seq])
    return out


def without_lost(use: TickInputs, neighbours: tuple[int, ...], absent: dict[int, int], tick: int) -> TickInputs:
    """``use`` without the neighbours lost before ``tick``.

    A neighbour absent from tick L (``absent[j] = L``, announced by the world) last counted
    with its step L - 1, whose estimate is that of tick L: it is left out of the observer
    sum and of the formation sums (as in realtime runs) from tick L + 1 on."""
    gone = [k for k, j in enumerate(neighbours) if absent.get(j, tick) < tick]
    if not gone:
        return use
    seqs = list(use.estimates)
    observed = [True] * len(neighbours) if use.observed is None else list(use.observed)
    present = [True] * len(neighbours)
    ages = list(use.ages)
    for k in gone:
        seqs[k] = None
        observed[k] = present[k] = False
        ages[k] = -1
    return replace(use, estimates=tuple(seqs), ages=ages, observed=observed, present=present)

