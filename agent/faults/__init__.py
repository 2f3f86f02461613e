"""Network faults: plans, the fate of every message, and their injection in both clocks.

A fault plan (a ``[faults]`` TOML table) says how messages are delayed, lost, duplicated
and rate limited per link and channel on a timeline, which links a partition cuts and which
agents are frozen; every fate is a pure function of ``(seed, channel, src, dst, seq)``.

Modules: :mod:`.models` (ramps, loss and delay models), :mod:`.plan` (the plan),
:mod:`.files` (reading and writing plan TOML), :mod:`.fates` (the fates of one link),
:mod:`.fate_tables` (the fates of all links x ticks of a lockstep run as arrays),
:mod:`.epochs` (the plans of a run over time, live changes), :mod:`.lockstep` (ticks),
:mod:`.ledger` (what was injected), :mod:`.realtime` (wall-clock delivery at the transport
seam) and :mod:`.control` (realtime live control and ledgers). The names callers use are
importable from the package itself.
"""

from zflock.agent.faults.epochs import Epoch, Epochs, apply_change, describe, requested_plan
from zflock.agent.faults.fates import ON_TIME, Fate, LinkFates
from zflock.agent.faults.files import load_fault_plan, parse_fault_table, parse_fault_text, plan_to_toml, plan_warnings
from zflock.agent.faults.ledger import AGE_BINS, delay_histogram, fault_ledger, run_links
from zflock.agent.faults.lockstep import Faults, HoldLast, LockstepLink, late_ticks
from zflock.agent.faults.models import (
    Bernoulli, BoundedPareto, Constant, Empirical, FourState, GilbertElliott, Pattern, Ramp, Rate, TruncatedNormal,
    Uniform,
)
from zflock.agent.faults.plan import (
    CHANNELS, NO_FAULTS, WORLD, FaultPlan, FaultPlanError, Freeze, LinkConfig, LinkRule, Partition,
)

__all__ = [
    "AGE_BINS", "CHANNELS", "NO_FAULTS", "ON_TIME", "WORLD", "Bernoulli", "BoundedPareto", "Constant", "Empirical",
    "Epoch", "Epochs", "Fate", "FaultPlan", "FaultPlanError", "Faults", "FourState", "Freeze", "GilbertElliott",
    "HoldLast", "LinkConfig", "LinkFates", "LinkRule", "LockstepLink", "Partition", "Pattern", "Ramp", "Rate",
    "TruncatedNormal", "Uniform", "apply_change", "delay_histogram", "describe", "fault_ledger", "late_ticks",
    "load_fault_plan", "parse_fault_table", "parse_fault_text", "plan_to_toml", "plan_warnings", "requested_plan",
    "run_links",
]
