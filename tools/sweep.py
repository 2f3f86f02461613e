"""Observer studies: a scenario run over a grid of fault parameters and seeds.

Every cell of the grid is one fault plan (the scenario's own plan, if any, plus one rule for
every estimate link built from the cell's values); every (cell, seed) is one run. By
default runs go in chunks through the batched engine (:mod:`tools.batched`: one chunk is one
batch, each run equal to the per-agent reference of that run to rounding); ``engine =
"per-agent"`` runs each one as an in-process reference run, which equals a distributed
lockstep run bit for bit. Chunks go in parallel up to the core count, or to a Dask cluster
(:mod:`tools.cluster`); each run's result is a JSON file under ``DIR/runs/``, written when
its chunk finishes, so an interrupted sweep resumes where it stopped. ``DIR/cells.csv`` (one
row per cell, means over seeds), ``DIR/runs.csv`` (one row per run), ``DIR/heatmap.png`` and
the observer study figures (:mod:`tools.sweep_plots`) are written at the end.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from zflock.agent.faults import FaultPlanError, parse_fault_table
from zflock.agent.laws import OBSERVER_KINDS
from zflock.world.scenario import Scenario

AXES = {
    "loss": "Bernoulli loss probability on every estimate link",
    "burst": "mean loss-burst length (messages) of a Gilbert chain with the cell's loss rate",
    "delay_ticks": "constant estimate delay, whole ticks",
    "jitter_ticks": "uniform estimate delay on [0, J] ticks (reordering)",
    "duplicate": "duplication probability of estimates",
    "max_age": "staleness = max_age with this age (s); 0 means hold-last",
    "observer": f"observer kind ({', '.join(OBSERVER_KINDS)}; sign runs with a compass)",
}
RUN_METRICS = (
    "settle_time_s",
    "final_max_abs_distance_error_m",
    "final_max_abs_all_pairs_error_m",
    "final_max_observer_error_mps",
    "observer_rms_mps",
    "chatter_mps",
    "est_loss_realised",
)


class SweepError(ValueError):
    """A bad grid; the message is one line."""


@dataclass(frozen=True)
class Grid:
    """Named axes, each a tuple of values (floats, or strings for ``observer``)."""

    axes: tuple[tuple[str, tuple], ...]

    def cells(self) -> list[dict]:
        names = [a for a, _ in self.axes]
        return [dict(zip(names, values)) for values in itertools.product(*(v for _, v in self.axes))]


def parse_grid(specs: list[str]) -> Grid:
    """``["loss=0,0.1", "delay_ticks=0,2"]`` -> Grid. Raises SweepError."""
    axes = []
    for spec in specs:
        name, sep, values = spec.partition("=")
        name = name.strip()
        if not sep or not values.strip():
            raise SweepError(f"--grid {spec!r}: expected NAME=v1,v2,...")
        if name not in AXES:
            raise SweepError(f"--grid {spec!r}: unknown axis {name!r} (axes: {', '.join(AXES)})")
        if name in (a for a, _ in axes):
            raise SweepError(f"--grid {spec!r}: axis {name!r} given twice")
        items = [v.strip() for v in values.split(",")]
        if name == "observer":
            bad = [v for v in items if v not in OBSERVER_KINDS]
            if bad:
                raise SweepError(f"--grid {spec!r}: {bad[0]!r} is not one of {', '.join(OBSERVER_KINDS)}")
            axes.append((name, tuple(items)))
            continue
        try:
            numbers = tuple(float(v) for v in items)
        except ValueError:
            raise SweepError(f"--grid {spec!r}: values must be numbers") from None
        if any(not math.isfinite(x) or x < 0 for x in numbers):
            raise SweepError(f"--grid {spec!r}: values must be finite and >= 0")
        if name in ("loss", "duplicate") and any(x > 1 for x in numbers):
            raise SweepError(f"--grid {spec!r}: a probability must be <= 1")
        if name == "burst" and any(x < 1 for x in numbers):
            raise SweepError(f"--grid {spec!r}: a mean burst is at least 1 message")
        if name in ("delay_ticks", "jitter_ticks") and any(x != int(x) for x in numbers):
            raise SweepError(f"--grid {spec!r}: ticks are whole numbers")
        axes.append((name, numbers))
    if not axes:
        raise SweepError("give at least one --grid NAME=v1,v2,...")
    return Grid(tuple(axes))


def cell_scenario(base: Scenario, cell: dict, seed: int) -> Scenario:
    """The scenario of one (cell, seed): its fault plan and, for ``observer``, its observer."""
    rule: dict = {"channels": ["est"]}
    loss = float(cell.get("loss", 0.0))
    if loss > 0:
        burst = float(cell.get("burst", 1.0))
        if burst > 1.0 and loss < 1.0:
            # Gilbert chain losing everything in Bad: P(lost) = p / (p + r), mean burst 1 / r
            r = 1.0 / burst
            rule["loss"] = {"model": "gilbert", "p": min(1.0, loss * r / (1.0 - loss)), "r": r}
        else:
            rule["loss"] = {"model": "bernoulli", "p": loss}
    dt = base.dt
    if cell.get("jitter_ticks", 0):
        low = float(cell.get("delay_ticks", 0)) * dt
        rule["delay"] = {"model": "uniform", "low": low, "high": low + float(cell["jitter_ticks"]) * dt}
        rule["order"] = "reorder"
    elif cell.get("delay_ticks", 0):
        rule["delay"] = {"model": "constant", "value": float(cell["delay_ticks"]) * dt}
    if cell.get("duplicate", 0):
        rule["duplicate"] = float(cell["duplicate"])
    table = dict(base.faults.table) if base.faults is not None else {}
    if len(rule) > 1:  # a rule that impairs nothing would only make every message's fate be worked out
        table["link"] = list(table.get("link", [])) + [rule]
    if cell.get("max_age", 0):
        table["staleness"], table["max_age"] = "max_age", float(cell["max_age"])
    try:
        plan = parse_fault_table(table, "sweep cell", base.n)
    except FaultPlanError as exc:
        raise SweepError(str(exc)) from None
    scenario = base.with_faults(plan).with_seed(seed)
    if "observer" in cell:
        kind = cell["observer"]
        scenario = replace(scenario, observer=kind, compass=kind == "sign")
    return scenario


def run_metrics(metrics: dict, series: dict) -> dict:
    """The sweep's numbers of one run.

    ``observer_rms_mps``: RMS over agents and ticks of ||v^_i - v0|| in the second half of
    the run. ``chatter_mps``: the largest, over agents, RMS of the tick-to-tick change of
    v^_i in the last quarter of the run (the sign observer's switching shows up here).
    """
    t = series["t"]
    second_half = t >= t[-1] / 2
    obs = np.linalg.norm(series["observer_errors"][second_half], axis=-1)
    last = series["estimates"][t >= t[-1] * 0.75]
    steps = np.linalg.norm(np.diff(last, axis=0), axis=-1)
    est = metrics.get("faults", {}).get("totals", {}).get("est")
    out = {k: metrics[k] for k in RUN_METRICS[:4]}
    out["observer_rms_mps"] = float(np.sqrt(np.mean(obs**2)))
    out["chatter_mps"] = float(np.sqrt(np.mean(steps**2, axis=0)).max()) if steps.size else 0.0
    out["est_loss_realised"] = est["dropped"] / est["sent"] if est else 0.0
    out["flipped_framework"] = metrics["flipped_framework"]
    return out


ENGINES = ("batched", "per-agent")
CHUNK = 128  # runs per batch at most: a 32 s paper-flocking batch keeps about 0.5 GB (series, schedules)


def run_chunk(base: Scenario, items: list[tuple[dict, int]], engine: str = "batched",
              memory_budget: int | None = None) -> tuple[list[dict], str]:
    """The rows of the runs ``items`` ((cell, seed), ...) and a note ('' or why the batched
    engine could not take them: they ran on the per-agent engine instead). ``memory_budget``
    (bytes) as for :func:`tools.batched.batch_recorders`."""
    from zflock.tools.batched import MEMORY_BUDGET, BatchError, run_batch
    from zflock.tools.reference import run_reference

    scenarios = [cell_scenario(base, cell, seed) for cell, seed in items]
    note = ""
    if engine == "batched":
        try:
            results = run_batch(scenarios, memory_budget=memory_budget or MEMORY_BUDGET)
        except BatchError as exc:
            note, results = str(exc), None
        if results is not None:
            return [{"cell": cell, "seed": seed, "engine": "batched", **run_metrics(m, rec.series())}
                    for (cell, seed), (m, rec) in zip(items, results)], ""
    rows = []
    for (cell, seed), scenario in zip(items, scenarios):
        metrics, recorder = run_reference(scenario, None)
        rows.append({"cell": cell, "seed": seed, "engine": "per-agent", **run_metrics(metrics, recorder.series())})
    return rows, note


def plan_chunks(base: Scenario, todo: list[tuple[dict, int]], engine: str, workers: int,
                chunk: int | None = None) -> list[list[tuple[dict, int]]]:
    """``todo`` cut into work units: per-agent runs one by one; batched runs grouped by what
    a batch must share (see :func:`tools.batched.batch_key`), each group cut into about
    ``workers`` chunks of at most ``chunk`` (default ``CHUNK``) runs."""
    if engine == "per-agent":
        return [[item] for item in todo]
    from zflock.tools.batched import batch_key

    groups: dict[str, list] = {}
    keys: dict[str, str] = {}  # what a batch shares depends on the cell, not on the seed
    for cell, seed in todo:
        text = json.dumps(cell, sort_keys=True)
        if text not in keys:
            keys[text] = batch_key(cell_scenario(base, cell, seed))
        groups.setdefault(keys[text], []).append((cell, seed))
    out = []
    for items in groups.values():
        size = min(chunk or CHUNK, max(1, math.ceil(len(items) / workers)))
        out += [items[i : i + size] for i in range(0, len(items), size)]
    return out


def _key(cell: dict, seed: int) -> str:
    text = json.dumps({"cell": cell, "seed": seed}, sort_keys=True)
    slug = "_".join(f"{k}-{v}" for k, v in cell.items()) + f"_seed-{seed}"
    return f"{slug}-{hashlib.sha1(text.encode()).hexdigest()[:8]}"


def run_path(out: Path, cell: dict, seed: int) -> Path:
    """The finished-run file of (cell, seed) in sweep folder ``out``."""
    return out / "runs" / f"{_key(cell, seed)}.json"


def _local_results(base: Scenario, chunks: list, engine: str, workers: int) -> Iterator[tuple[list, list[dict], str]]:
    """(chunk, rows, note) of every chunk, as they finish, from a pool of ``workers`` processes."""
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(run_chunk, base, items, engine): items for items in chunks}
        for future in as_completed(futures):
            rows, note = future.result()
            yield futures[future], rows, note


def run_sweep(
    base: Scenario,
    grid: Grid,
    seeds: int,
    out: Path,
    *,
    jobs: int | None = None,
    engine: str = "batched",
    scheduler: str | None = None,
    chunk: int | None = None,
    on_done: Callable[[int, int, dict], None] | None = None,
    on_note: Callable[[str], None] | None = None,
) -> list[dict]:
    """Run every (cell, seed) not already in ``out/runs`` and write the tables and figures.

    Seeds are ``base.seed, base.seed + 1, ...``. ``engine`` is ``batched`` (chunks of runs
    as one batch each, :mod:`tools.batched`) or ``per-agent`` (one reference run per
    task). Chunks go to a pool of ``jobs`` processes, or with ``scheduler`` (a Dask
    scheduler address, e.g. ``tcp://host:8786``) to that cluster (:mod:`tools.cluster`).
    Returns one row per cell (see :func:`cell_rows`); ``on_done(done, total, row)`` reports
    each finished run, ``on_note(text)`` runs that fell back to the per-agent engine.
    """
    if engine not in ENGINES:
        raise SweepError(f"--engine {engine!r}: expected one of {', '.join(ENGINES)}")
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps(
        {"scenario": base.name, "source": base.source, "grid": [[a, list(v)] for a, v in grid.axes],
         "seeds": [base.seed + s for s in range(seeds)]}, indent=1))
    todo, results = [], []
    for cell in grid.cells():
        for s in range(seeds):
            path = run_path(out, cell, base.seed + s)
            if path.exists():
                results.append({"engine": "per-agent", **json.loads(path.read_text())})  # older files: per-agent
            else:
                todo.append((cell, base.seed + s))
    total, done = len(todo) + len(results), len(results)
    if todo:
        if scheduler is not None:
            from zflock.tools.cluster import cluster_results

            finished = cluster_results(scheduler, base, lambda workers: plan_chunks(base, todo, engine, workers, chunk),
                                       engine, jobs)
        else:
            workers = max(1, min(jobs or os.cpu_count() or 1, len(todo)))
            chunks = plan_chunks(base, todo, engine, workers, chunk)
            finished = _local_results(base, chunks, engine, min(workers, len(chunks)))
        for _, rows, note in finished:
            if note and on_note is not None:
                on_note(f"{len(rows)} run(s) on the per-agent engine: {note}")
            for row in rows:
                # write then rename: a killed sweep never leaves half a result behind
                path = run_path(out, row["cell"], row["seed"])
                tmp = path.with_suffix(".part")
                tmp.write_text(json.dumps(row))
                tmp.replace(path)
                results.append(row)
                done += 1
                if on_done is not None:
                    on_done(done, total, row)
    rows = cell_rows(grid, results)
    write_tables(out, grid, results, rows)
    from zflock.tools.sweep_plots import plot_heatmaps, plot_observer_study

    plot_heatmaps(out / "heatmap.png", grid, rows)
    plot_observer_study(out, grid, results, base.observer)
    return rows


def cell_rows(grid: Grid, results: list[dict]) -> list[dict]:
    """Per cell: its values, ``seeds``, ``settled`` (runs with a settle time), the mean settle
    time of those, and the mean over seeds of every other run metric."""
    rows = []
    for cell in grid.cells():
        mine = [r for r in results if r["cell"] == cell]
        settled = [r["settle_time_s"] for r in mine if r["settle_time_s"] is not None]
        row = dict(cell)
        row["seeds"] = len(mine)
        row["settled"] = len(settled)
        row["settle_time_s"] = float(np.mean(settled)) if settled else None
        for key in RUN_METRICS[1:]:
            row[key] = float(np.mean([r[key] for r in mine])) if mine else None
        row["flipped"] = sum(bool(r["flipped_framework"]) for r in mine)
        rows.append(row)
    return rows


def write_tables(out: Path, grid: Grid, results: list[dict], rows: list[dict]) -> None:
    names = [a for a, _ in grid.axes]
    with open(out / "cells.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    ordered = sorted(results, key=lambda r: ([str(r["cell"][n]) for n in names], r["seed"]))
    with open(out / "runs.csv", "w", newline="") as f:
        fields = names + ["seed", *RUN_METRICS, "flipped_framework", "engine"]
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        for r in ordered:
            writer.writerow({**r["cell"], **{k: r[k] for k in fields if k not in r["cell"]}})
