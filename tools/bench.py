"""``zflock bench``: lockstep throughput side by side with its bare-Zenoh ceiling.

In one invocation on one machine, for each N (generated triangulated-lattice scenarios,
2N - 3 edges, see :mod:`zflock.tools.lattice`) and each repetition, back to back:

- ceiling: the run's processes and lockstep message pattern with no control law
  (:mod:`zflock.tools.ceiling`);
- real: ``zflock run`` in lockstep (:func:`tools.launcher.launch_run`); ticks/s from the
  run's metrics.json, the time from the launch to proven readiness from the world's clock
  reading at readiness, each agent's peak RSS (VmHWM) and its PSS (proportional share of
  resident memory: the pages forked agents share with their zygote count divided among
  their sharers) from the summary it prints while still alive;
- reference: the in-process reference (:func:`tools.reference.run_reference`), and the
  vectorised one (:func:`tools.vectorised.run_vectorised`).

Then two real runs at the smallest N, one lockstep and one realtime, whose agents are
started as on a robot, ``zflock agent`` processes of their own
(:func:`tools.bench_probes.standalone_agents`): their peak resident memory, of the whole
process (the command line's parse before its exec included) and of the agent's image, and
whether numpy came into it.

Then realtime runs (agents at ``REALTIME_HZ``) in ascending N up to the first that misses
``REALTIME_MISSED_LIMIT`` of its deadlines, and the vectorised reference at
``VECTORISED_N`` agents next to the per-agent one.

Every process also reports the CPU its lockstep loop used (all threads, and the loop's own
thread), so the bench shows per tick where the time goes: world, agents, Zenoh's threads.
Then, per N, the control step's CPU time: the step of :func:`agent.step.create_agent_step` timed with the
calling thread's CPU clock on the inputs of a reference run of the same scenario, and, on
the same messages, the wire codec's encode and decode. ``--profile N`` adds a real run with
the busiest agent's loop under cProfile (:mod:`zflock.tools.cpuprof`).

The table shows medians over ``--repeat`` runs; the ratio real/ceiling is the median of the
per-repetition ratios (each pair ran back to back, alternating which went first). A run that
fails is run again (``--attempts``) and listed in ``failed_runs``. ``--json`` writes
everything, with the machine and the date. ``python tools/bench.py`` runs it as a script.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from zflock.tools.lattice import lattice_scenario

SCHEMA = "zflock-bench/1"
DEFAULT_NS = (5, 20, 50)
DEFAULT_REPEAT = 3
QUICK_TICKS = 40
REALTIME_HZ = 20.0  # agents' control rate of the realtime measurement
# each agent is sent its measurement at its control rate (realtime.sense_hz): a robot that
# samples its sensors when it steps needs no more
REALTIME_SENSE_HZ = REALTIME_HZ
REALTIME_NS = (5, 10, 20, 30, 40, 50)
REALTIME_S = 3.0  # wall seconds of each realtime run (after readiness)
REALTIME_MISSED_LIMIT = 0.01  # a realtime run passes with fewer missed deadlines than this share
REALTIME_NOT_RUN = "not measured"
VECTORISED_N = 1000
VECTORISED_TICKS = 300
PER_AGENT_TICKS_LARGE = 20  # the per-agent reference at VECTORISED_N: a few ticks suffice for a rate
LARGE_JITTER = 0.02  # m: a 1000-agent patch starts near its shape (see tools.lattice)
DEFAULT_ATTEMPTS = 3
PROFILE_TICKS = 500  # a longer run than the bench's, so that start-up weighs little
class BenchError(RuntimeError):
    """A run of the benchmark failed; the message names it and where its logs are."""


def default_ticks(n: int) -> int:
    """Lockstep rounds per run: fewer for more agents, so that every run takes seconds."""
    return int(min(300, max(100, 4000 // n)))


# --------------------------------------------------------------------------------------
# The machine


def machine_info() -> dict:
    model = ""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            model = next((ln.split(":", 1)[1].strip() for ln in cpuinfo if ln.startswith("model name")), "")
    except OSError:
        pass
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "cpu_count": os.cpu_count(),
        "cpus_usable": usable,
        "cpu_model": model or platform.processor() or "unknown",
        "python": platform.python_version(),
        "python_implementation": platform.python_implementation(),
        "platform": platform.platform(),
        "host": platform.node(),
    }


def source_commit() -> str:
    """The git commit of the source this bench runs (``-dirty`` with uncommitted changes to
    tracked files), or ``unknown`` when it is not a git checkout's (an installed wheel)."""
    root = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    top = git("rev-parse", "--show-toplevel")
    if top is None or Path(top).resolve() != root:  # a folder inside some other repository
        return "unknown"
    head = git("rev-parse", "--short=12", "HEAD") or "unknown"
    return head + ("-dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def _load() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


# --------------------------------------------------------------------------------------
# CPU time of the control step and of the codec, on real inputs


def _agent_summaries(logs: Path) -> list[dict]:
    out = []
    for path in sorted(logs.glob("agent_*.out")):
        lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
        if lines:
            out.append(json.loads(lines[-1]))
    return out


def _peak_rss_mb(summaries: list[dict]) -> list[float]:
    return [s["usage"]["vm_hwm_kb"] / 1024.0 for s in summaries if s.get("usage", {}).get("vm_hwm_kb")]


def _pss_mb(summaries: list[dict]) -> dict | None:
    """Median and max of the agents' PSS, MB; None where the kernel does not report it."""
    pss = [s["usage"]["pss_kb"] / 1024.0 for s in summaries if (s.get("usage") or {}).get("pss_kb")]
    return {"median": statistics.median(pss), "max": max(pss)} if pss else None


def _cpu_per_tick(world: dict, agents: list[dict], ticks: int, loop_wall_s: float) -> dict:
    """Lockstep-loop CPU per tick, ms: the world, the median agent, every process together
    (``process`` = all threads; ``main_thread`` = the loop's own thread), and the share of
    the machine's CPUs the run kept busy."""
    ms = 1000.0 / ticks
    total = world["process"] + sum(a["process"] for a in agents)
    return {
        "wall_ms": loop_wall_s * ms,
        "world_ms": world["process"] * ms,
        "world_main_thread_ms": world["main_thread"] * ms,
        "agent_ms": statistics.median(a["process"] for a in agents) * ms,
        "agent_main_thread_ms": statistics.median(a["main_thread"] for a in agents) * ms,
        "all_processes_ms": total * ms,
        "machine_share": total / (loop_wall_s * (os.cpu_count() or 1)),
    }


def ceiling_once(scenario, source: Path, folder: Path) -> dict:
    from zflock.tools.ceiling import CeilingError, run_ceiling

    launched = time.time()
    try:
        r = run_ceiling(scenario, str(source), folder)
    except CeilingError as exc:
        raise BenchError(f"{exc} (logs: {folder / 'logs'})") from None
    rss = _peak_rss_mb(r["agents"])
    return {
        "ticks_per_s": r["ticks_per_s"],
        "ready_s": r["ready_s"],
        "launch_to_ready_s": r["ready_at_unix_s"] - launched,
        "loop_wall_s": r["loop_wall_s"],
        "wall_s": r["wall_s"],
        "agent_peak_rss_mb": {"median": statistics.median(rss), "max": max(rss)},
        "agent_pss_mb": _pss_mb(r["agents"]),
        "cpu_per_tick": _cpu_per_tick(
            r["loop_cpu_s"], [a["lockstep_cpu_s"] for a in r["agents"]], scenario.ticks, r["loop_wall_s"]
        ),
        "message_bytes": {
            "sense": r["sense_bytes_per_tick"] / scenario.n,
            "estimate": statistics.mean(a["estimate_bytes_per_tick"] for a in r["agents"]),
            "command": r["command_bytes_per_tick"] / scenario.n,
        },
    }


def bare_once(scenario, source: Path, folder: Path, stack=None) -> dict:
    """A run of the bare-Zenoh pattern (:mod:`zflock.tools.bare`), with ``stack`` switched on."""
    from zflock.tools.bare import Stack, run_bare
    from zflock.tools.ceiling import CeilingError

    try:
        r = run_bare(scenario, str(source), folder, stack or Stack())
    except CeilingError as exc:
        raise BenchError(f"{exc} (logs: {folder / 'logs'})") from None
    return {"ticks_per_s": r["ticks_per_s"], "loop_wall_s": r["loop_wall_s"], "wall_s": r["wall_s"]}


def real_once(scenario, source: Path, folder: Path, python: str = sys.executable, fork_agents: bool = True) -> dict:
    from zflock.tools.launcher import launch_run

    launched = time.time()
    result = launch_run(scenario, str(source), folder, python=python, fork_agents=fork_agents)
    if not result.ok:
        raise BenchError(f"run {folder}: {result.failure} (logs: {folder / 'logs'})")
    m = result.metrics
    summaries = _agent_summaries(folder / "logs")
    rss = _peak_rss_mb(summaries)
    if len(rss) != scenario.n:
        raise BenchError(f"run {folder}: {len(rss)} of {scenario.n} agents reported their memory")
    return {
        "ticks_per_s": m["ticks_per_s"],
        "ready_s": m["ready_s"],
        "launch_to_ready_s": m["ready_at_unix_s"] - launched,
        "loop_wall_s": m["loop_wall_s"],
        "wall_s": m["wall_s"],
        "agent_peak_rss_mb": {"median": statistics.median(rss), "max": max(rss)},
        "agent_pss_mb": _pss_mb(summaries),
        "cpu_per_tick": _cpu_per_tick(
            m["loop_cpu_s"], [a["lockstep_cpu_s"] for a in summaries], scenario.ticks, m["loop_wall_s"]
        ),
    }


def reference_once(scenario) -> dict:
    from zflock.tools.reference import run_reference

    metrics, _ = run_reference(scenario, None)
    return {"ticks_per_s": scenario.ticks / metrics["wall_s"], "wall_s": metrics["wall_s"]}


def vectorised_once(scenario) -> dict:
    from zflock.tools.vectorised import run_vectorised

    metrics, _ = run_vectorised(scenario)
    return {"ticks_per_s": scenario.ticks / metrics["wall_s"], "wall_s": metrics["wall_s"]}


def large_reference(n: int, ticks: int, repeat: int, log: Callable[[str], None]) -> dict:
    """Steps/s of the vectorised reference at ``n`` agents (``ticks`` per run, ``repeat``
    runs, median) next to the per-agent reference on the first ``PER_AGENT_TICKS_LARGE``
    ticks of the same scenario (one run)."""
    scenario, _ = lattice_scenario(n, ticks=ticks, jitter=LARGE_JITTER)
    vec = [vectorised_once(scenario) for _ in range(repeat)]
    short = min(ticks, PER_AGENT_TICKS_LARGE)
    per_agent = reference_once(scenario.with_changes(duration=(short - 1) * scenario.dt))
    out = {
        "n": n,
        "edges": scenario.a,
        "vectorised": {"ticks": ticks, "ticks_per_s": _median([v["ticks_per_s"] for v in vec]), "runs": vec},
        "per_agent": {"ticks": short, **per_agent},
    }
    log(
        f"N={n}: vectorised reference {out['vectorised']['ticks_per_s']:.0f} steps/s, "
        f"per-agent reference {per_agent['ticks_per_s']:.1f} steps/s"
    )
    return out


def realtime_once(scenario, source: Path, folder: Path) -> dict:
    """A realtime run: the agents' missed deadlines from their REPORTs (metrics.json)."""
    from zflock.tools.launcher import launch_run

    result = launch_run(scenario, str(source), folder)
    if not result.ok:
        raise BenchError(f"run {folder}: {result.failure} (logs: {folder / 'logs'})")
    rt = result.metrics["realtime"]
    agents = list(rt["agents"].values())
    reports = [a["report"] for a in agents if a.get("report")]
    if len(reports) != scenario.n:
        raise BenchError(f"run {folder}: {len(reports)} of {scenario.n} agents sent their REPORT")
    steps = sum(a["steps"] for a in agents)
    missed = sum(a["missed_deadlines"] for a in agents)
    # a missed deadline is a control slot that went by without a step of its own
    shares = [a["missed_deadlines"] / max(1, a["steps"] + a["missed_deadlines"]) for a in agents]
    return {
        "n": scenario.n,
        "control_hz": rt["control_hz"],
        "world_hz": rt["world_hz"],
        "wall_s": result.metrics["loop_wall_s"],
        "ready_s": result.metrics["ready_s"],
        "agent_steps": steps,
        "missed_deadlines": missed,
        "missed_share": missed / max(1, steps + missed),
        # slots gone by while the agents held the world's last measurement (the run's end)
        "missed_after_end": sum(a.get("missed_after_end", 0) for a in agents),
        "worst_agent_missed_share": max(shares),
        "halts": sum(a["halts"] for a in agents),
        "world_steps": rt["world"]["steps"],
        "world_missed_deadlines": rt["world"]["missed_deadlines"],
        "agent_step_cpu_us": statistics.median(r["step_cpu_us"] for r in reports),
        "agent_process_cpu_per_step_us": statistics.median(r["process_cpu_per_step_us"] for r in reports),
        "passed": missed / max(1, steps + missed) < REALTIME_MISSED_LIMIT,
    }


def largest_realtime_n(runs: list[dict]) -> int | None:
    """The largest N whose realtime run passed, every smaller N measured having passed too."""
    best = None
    for r in sorted(runs, key=lambda r: r["n"]):
        if not r["passed"]:
            break
        best = r["n"]
    return best


# --------------------------------------------------------------------------------------
# Profile of one agent process


def _median(values: list[float]) -> float:
    return float(statistics.median(values))


def _summary(runs: list[dict]) -> dict:
    out = {"ticks_per_s": _median([r["ticks_per_s"] for r in runs])}
    if "ready_s" in runs[0]:
        out["ready_s"] = _median([r["ready_s"] for r in runs])
        out["launch_to_ready_s"] = _median([r["launch_to_ready_s"] for r in runs])
        out["agent_peak_rss_mb"] = {
            "median": _median([r["agent_peak_rss_mb"]["median"] for r in runs]),
            "max": max(r["agent_peak_rss_mb"]["max"] for r in runs),
        }
        pss = [r["agent_pss_mb"]["median"] for r in runs if r.get("agent_pss_mb")]
        out["agent_pss_mb"] = {"median": _median(pss)} if pss else None
        out["cpu_per_tick"] = {key: _median([r["cpu_per_tick"][key] for r in runs]) for key in runs[0]["cpu_per_tick"]}
    out["runs"] = runs
    return out


def run_bench(
    ns: tuple[int, ...] = DEFAULT_NS,
    *,
    repeat: int = DEFAULT_REPEAT,
    ticks: int | None = None,
    quick: bool = False,
    workdir: Path | None = None,
    profile_n: int | None = None,
    attempts: int = DEFAULT_ATTEMPTS,
    realtime_ns: tuple[int, ...] = REALTIME_NS,
    realtime_s: float = REALTIME_S,
    large_n: int | None = VECTORISED_N,
    ablation_ns: tuple[int, ...] = (),
    log: Callable[[str], None] = lambda line: None,
) -> dict:
    """Run the benchmark; returns the JSON-ready result.

    ``ticks`` overrides :func:`default_ticks` for every N. Run folders go under ``workdir``
    (kept), or under a temporary directory that is removed afterwards. ``profile_n`` adds a
    profiled real run of that N (see :func:`profile_agent`). A run that fails is run again,
    up to ``attempts`` times in all; every failure is logged and listed in ``failed_runs``
    (a failure is a finding, never a measurement).

    ``realtime_ns``: realtime runs of ``realtime_s`` wall seconds with agents at
    ``REALTIME_HZ``, in ascending N, up to the first whose agents miss
    ``REALTIME_MISSED_LIMIT`` or more of their deadlines (empty: none). ``large_n``: the
    vectorised reference at that N against the per-agent one (None: skipped).
    ``ablation_ns``: the N (of ``ns``) at which every step of :func:`tools.bare.ablation_steps`
    runs too, in the same repetitions as bare, ceiling and real (see
    :func:`tools.bare.ablation_summary`).
    """
    from zflock.tools.bare import ablation_steps, ablation_summary, paired_ratios

    if repeat < 1 or attempts < 1:
        raise ValueError(f"repeat and attempts must be >= 1, got {repeat} and {attempts}")
    failed_runs: list[dict] = []

    def attempt(label: str, folder: Path, run: Callable[[Path], dict]) -> dict:
        for k in range(1, attempts + 1):
            try:
                return run(folder if k == 1 else folder.with_name(f"{folder.name}-attempt{k}"))
            except BenchError as exc:
                failed_runs.append({"run": label, "attempt": k, "failure": str(exc)})
                log(f"{label}: attempt {k} of {attempts} failed: {exc}")
        raise BenchError(f"{label}: all {attempts} attempts failed; the last: {failed_runs[-1]['failure']}")

    started = time.perf_counter()
    date = datetime.datetime.now(datetime.timezone.utc).astimezone().isoformat(timespec="seconds")
    load_start = _load()
    temporary = workdir is None
    root = Path(tempfile.mkdtemp(prefix="zflock-bench-")) if temporary else workdir
    root.mkdir(parents=True, exist_ok=True)
    try:
        scenarios = {n: _lattice_file(root, n, ticks or default_ticks(n), "bench") for n in ns}
        steps = dict(ablation_steps()[1:])
        runs = {n: {kind: [] for kind in ("bare", "ceiling", "real", "reference", "vectorised")} for n in ns}
        for r in range(repeat):
            for n in ns:
                scenario, source = scenarios[n]
                kinds = ["bare", "ceiling", "real", *(steps if n in ablation_ns else ())]
                for kind in kinds if r % 2 == 0 else kinds[::-1]:  # back to back, the order alternating
                    once = {"ceiling": ceiling_once, "real": real_once}.get(kind)
                    stack = steps.get(kind)
                    runs[n].setdefault(kind, []).append(
                        attempt(
                            f"{kind} N={n} repeat {r + 1}",
                            root / f"{kind.replace('+ ', 'plus-')}-n{n}-r{r + 1}",
                            lambda folder: once(scenario, source, folder) if once else
                            bare_once(scenario, source, folder, stack),
                        )
                    )
                runs[n]["reference"].append(reference_once(scenario))
                runs[n]["vectorised"].append(vectorised_once(scenario))
                b, c, x, f, v = (
                    runs[n][k][-1]["ticks_per_s"] for k in ("bare", "ceiling", "real", "reference", "vectorised")
                )
                log(
                    f"repeat {r + 1}/{repeat}  N={n:<3d} bare {b:7.1f}  ceiling {c:7.1f}  real {x:7.1f}  "
                    f"reference {f:7.1f}  vectorised {v:7.0f} ticks/s  (real/ceiling {x / c:.2f}, real/bare {x / b:.2f})"
                )
        from zflock.tools import bench_probes

        scenario, source = scenarios[min(ns)]
        log(f"standalone agents (zflock agent, as on a robot; not forked), N={min(ns)}, lockstep and realtime")
        rt_alone = _lattice_file(root, min(ns), int(round(realtime_s / 0.01)) + 1, "standalone-realtime",
                                 control_hz=REALTIME_HZ, sense_hz=REALTIME_SENSE_HZ)
        standalone = attempt(f"standalone N={min(ns)}", root / f"standalone-n{min(ns)}",
                             lambda folder: bench_probes.standalone_agents(scenario, source, folder, rt_alone))
        realtime_runs = []
        for n in sorted(realtime_ns):
            rt_ticks = int(round(realtime_s / 0.01)) + 1
            scenario, source = _lattice_file(root, n, rt_ticks, "realtime", control_hz=REALTIME_HZ,
                                           sense_hz=REALTIME_SENSE_HZ)
            run = attempt(
                f"realtime N={n}", root / f"realtime-n{n}", lambda folder: realtime_once(scenario, source, folder)
            )
            realtime_runs.append(run)
            log(
                f"realtime N={n:<3d} {REALTIME_HZ:g} Hz: {run['missed_deadlines']} of "
                f"{run['agent_steps'] + run['missed_deadlines']} deadlines missed ({run['missed_share']:.2%}), "
                f"world late {run['world_missed_deadlines']} of {run['world_steps']}"
            )
            if not run["passed"]:
                break
        realtime_by_n = {r["n"]: r for r in realtime_runs}
        results = []
        for n in ns:
            scenario, _ = scenarios[n]
            log(f"control step CPU time, N={n}")
            from zflock.tools.bench_probes import control_step_cpu

            cpu = control_step_cpu(scenario)
            ceiling, real = _summary(runs[n]["ceiling"]), _summary(runs[n]["real"])
            paired = [x["ticks_per_s"] / c["ticks_per_s"] for x, c in zip(runs[n]["real"], runs[n]["ceiling"])]
            over_bare = {kind: paired_ratios(runs[n], kind, "bare") for kind in ("real", "ceiling")}
            degrees = [len(scenario.neighbours(i)) for i in range(n)]
            results.append(
                {
                    "n": n,
                    "edges": scenario.a,
                    "ticks": scenario.ticks,
                    "dt": scenario.dt,
                    "neighbours": {"min": min(degrees), "max": max(degrees), "mean": float(np.mean(degrees))},
                    "bare": _summary(runs[n]["bare"]),
                    "ceiling": ceiling,
                    "real": real,
                    "reference": _summary(runs[n]["reference"]),
                    "vectorised": _summary(runs[n]["vectorised"]),
                    "real_over_ceiling": _median(paired),
                    "real_over_ceiling_per_repeat": paired,
                    "real_over_ceiling_of_medians": real["ticks_per_s"] / ceiling["ticks_per_s"],
                    "real_over_bare": _median(over_bare["real"]),
                    "real_over_bare_per_repeat": over_bare["real"],
                    "ceiling_over_bare": _median(over_bare["ceiling"]),
                    "ceiling_over_bare_per_repeat": over_bare["ceiling"],
                    "control_step_cpu_us": cpu["agent_step"],
                    "world_tick_cpu_us": cpu["world_tick"],
                    "world_parts_cpu_us": cpu["world_parts"],
                    "codec_cpu_us": cpu["codec"],
                    "message_bytes": {"real": cpu["message_bytes"], "ceiling": runs[n]["ceiling"][0]["message_bytes"]},
                    "startup_to_ready_s": real["launch_to_ready_s"],
                    "world_ready_s": real["ready_s"],
                    "agent_peak_rss_mb": real["agent_peak_rss_mb"]["max"],
                    "agent_pss_mb": real["agent_pss_mb"]["median"] if real.get("agent_pss_mb") else None,
                    "standalone_agent_peak_rss_mb": standalone["peak_rss_mb"]["max"] if n == standalone["n"] else None,
                    "realtime_20hz": (
                        f"{realtime_by_n[n]['missed_share']:.1%} missed" if n in realtime_by_n else REALTIME_NOT_RUN
                    ),
                }
            )
        large = None
        if large_n is not None:
            log(f"vectorised reference, N={large_n}")
            large = large_reference(large_n, ticks or VECTORISED_TICKS, repeat, log)
        profile = None
        if profile_n is not None:
            from zflock.tools.bench_probes import profile_agent

            scenario, source = _lattice_file(root, profile_n, ticks or PROFILE_TICKS, "profile")
            log(f"profiling the busiest agent of a real run, N={profile_n}")
            profile = attempt(
                f"profile N={profile_n}",
                root / f"profile-n{profile_n}",
                lambda folder: profile_agent(scenario, source, folder),
            )
    finally:
        if temporary:
            shutil.rmtree(root, ignore_errors=True)
    return {
        "schema": SCHEMA,
        "date": date,
        "machine": machine_info(),
        "versions": _versions(),
        "settings": {
            "ns": list(ns),
            "repeat": repeat,
            "quick": quick,
            "ticks": {str(n): scenarios[n][0].ticks for n in ns},
            "statistic": f"median over {repeat} run(s) of each kind; real/ceiling and x/bare are medians of the "
            "per-repetition ratios (the runs of one repetition back to back, their order alternating)",
            "scenarios": "triangulated lattice, 2N - 3 edges, flocking, sign observer with compass, dt = 0.01 s",
            "attempts": attempts,
        },
        "load_average": {"start": load_start, "end": _load()},
        "results": results,
        "realtime": {
            "control_hz": REALTIME_HZ,
            "world_hz": 100.0,
            "sense_hz": REALTIME_SENSE_HZ,
            "seconds": realtime_s,
            "missed_limit": REALTIME_MISSED_LIMIT,
            "ns": sorted(realtime_ns),
            "runs": realtime_runs,
            "largest_n_at_20hz_under_1pct_missed": (
                largest_realtime_n(realtime_runs) if realtime_runs else REALTIME_NOT_RUN
            ),
        },
        "standalone_agents": standalone,
        "large_reference": large,
        "ablation": ablation_summary({n: runs[n] for n in ns if n in ablation_ns}) if ablation_ns else None,
        "failed_runs": failed_runs,
        "profile": profile,
        "bench_wall_s": time.perf_counter() - started,
    }


def _lattice_file(root: Path, n: int, ticks: int, prefix: str, control_hz: float | None = None,
                  sense_hz: float | None = None):
    scenario, text = lattice_scenario(n, ticks=ticks, control_hz=control_hz, sense_hz=sense_hz)
    source = root / f"{prefix}-lattice-{n}.toml"
    source.write_text(text)
    return scenario, source


def _versions() -> dict:
    from zflock.world.record import package_versions

    return package_versions()


# --------------------------------------------------------------------------------------
# Presentation
