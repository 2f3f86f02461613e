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
importable from the package itself; each is imported with its module when first asked for,
so an agent process that applies no plan never loads the array modules (nor numpy).
"""

from __future__ import annotations

import importlib

_HOMES = {
    "epochs": ("Epoch", "Epochs", "apply_change", "describe", "requested_plan"),
    "fates": ("ON_TIME", "Fate", "LinkFates"),
    "files": ("load_fault_plan", "parse_fault_table", "parse_fault_text", "plan_to_toml", "plan_warnings"),
    "ledger": ("AGE_BINS", "delay_histogram", "fault_ledger", "run_links"),
    "lockstep": ("Faults", "HoldLast", "LockstepLink", "late_ticks"),
    "models": ("Bernoulli", "BoundedPareto", "Constant", "Empirical", "FourState", "GilbertElliott", "Pattern", "Ramp",
               "Rate", "TruncatedNormal", "Uniform"),
    "plan": ("CHANNELS", "NO_FAULTS", "WORLD", "FaultPlan", "FaultPlanError", "Freeze", "LinkConfig", "LinkRule",
             "Partition"),
}
_MODULE_OF = {name: module for module, names in _HOMES.items() for name in names}
__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
