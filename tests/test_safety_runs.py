"""Whole runs with the safety filter (in-process reference): safe, still converging, frame-free.

Paper-flocking with robots of 3 cm radius (GRITSbot size, D_s = 6 cm), seeds whose
unfiltered run brings two robots closer than D_s; paper-target with robots of 10 cm radius
(with 3 cm robots its jittered start never brings two robots within 17 cm). The unfiltered
runs of all seeds are one batch of the batched engine (tested equal to the reference). The
O(dt) margin of docs/safety.md is about 0.5 mm here; MARGIN allows 1 mm.
"""

import math
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np
import pytest

from zflock.agent.faults import parse_fault_table
from zflock.tools.batched import run_batch
from zflock.tools.reference import run_reference
from zflock.world.scenario_file import load_scenario, parse_scenario, resolve_source
from zflock.world.signals import ConstantVelocity

MARGIN = 1e-3  # m
FLOCKING_SAFETY = "\n[safety]\nrobot_radius = 0.03\nsensing_radius = 0.3\nprojection = 0.002\ngain = 20.0\n"
# seeds 0..9 of paper-flocking whose unfiltered run comes closer than 6 cm (seed 6 does not)
FLOCKING_SEEDS = (0, 1, 2, 3, 4, 5, 7, 8, 9)


def with_safety(name: str, table: str, seed: int, duration: float | None = None):
    """(the built-in scenario, the same with ``table`` appended) for ``seed``."""
    _, text = resolve_source(name)
    plain, safe = load_scenario(name).with_seed(seed), parse_scenario(text + table, name).with_seed(seed)
    if duration is not None:
        plain, safe = replace(plain, duration=duration), replace(safe, duration=duration)
    return plain, safe


def initial_min_distance(s, ahead: float = 0.0) -> float:
    """The closest pair at t = 0: of the centres, or of the points ``ahead`` m in front, m."""
    p = s.resolved_initial_poses()
    xy = p[:, :2] + ahead * np.column_stack([np.cos(p[:, 2]), np.sin(p[:, 2])])
    i, j = np.triu_indices(s.n, 1)
    return float(np.hypot(*(xy[i] - xy[j]).T).min())


def assert_safe(s, series):
    """No pair closer than D_s - MARGIN; for a start inside the barrier (two robots' points
    closer than D_b), from one second on: the filter pushes them out first."""
    b = s.safety.barrier
    nearest = series["min_pairwise_distance"]
    assert np.all(np.isfinite(series["inputs"]))
    start = 0
    if initial_min_distance(s, b.projection) < b.point_distance:
        start = int(np.searchsorted(series["t"], 1.0))
    assert nearest[start:].min() >= b.distance - MARGIN, f"seed {s.seed}: {nearest[start:].min():.4f} m < D_s"


def _filtered(scenario):
    metrics, recorder = run_reference(scenario, None)
    return metrics, recorder.series()


def _unfiltered(scenarios):
    return [metrics for metrics, _ in run_batch(scenarios)]


def side_by_side(pairs) -> tuple[list, list]:
    """For (plain, filtered) scenario pairs: the plain runs' metrics (one batch) and each
    filtered reference run's (metrics, series), on every core (spawned workers: the test
    process may hold Zenoh's threads, which a fork would copy mid-flight)."""
    workers = min(len(pairs) + 1, os.cpu_count() or 1)
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        unfiltered = pool.submit(_unfiltered, [plain for plain, _ in pairs])
        filtered = pool.map(_filtered, [safe for _, safe in pairs])
        return unfiltered.result(), list(filtered)


@pytest.fixture(scope="module")
def flocking_runs():
    pairs = [with_safety("paper-flocking", FLOCKING_SAFETY, seed) for seed in FLOCKING_SEEDS]
    unfiltered, filtered = side_by_side(pairs)
    return {seed: (safe, m_plain, m_safe, series)
            for seed, (_, safe), m_plain, (m_safe, series) in zip(FLOCKING_SEEDS, pairs, unfiltered, filtered)}


@pytest.mark.processes
def test_paper_flocking_seeds_come_too_close_without_the_filter_and_never_with_it(flocking_runs):
    for seed, (s, m_plain, m_safe, series) in flocking_runs.items():
        assert m_plain["min_pairwise_distance_m"] < 0.06, seed
        assert_safe(s, series)
        safety = m_safe["safety"]
        assert safety["filter_changed_ticks"] > 0
        assert safety["min_pairwise_distance_m"] == pytest.approx(series["min_pairwise_distance"].min())


@pytest.mark.processes
def test_paper_flocking_with_the_filter_still_converges_on_most_seeds(flocking_runs):
    """Final edge errors < 5 mm at 32 s on 8 of the 9 seeds; seed 2 is still converging (the
    filter held the non-edge pair (2, 4) at the barrier for seconds, docs/safety.md)."""
    final = {seed: m["final_max_abs_distance_error_m"] for seed, (_, _, m, _) in flocking_runs.items()}
    converged = sorted(seed for seed, e in final.items() if e < 5e-3)
    assert converged == [0, 1, 3, 4, 5, 7, 8, 9], final
    assert final[2] < 0.03


@pytest.mark.processes
def test_paper_target_with_the_filter_is_safe_and_intercepts():
    table = "\n[safety]\nrobot_radius = 0.1\nsensing_radius = 0.6\nprojection = 0.01\n"
    seeds = (0, 1, 13)
    pairs = [with_safety("paper-target", table, seed) for seed in seeds]
    unfiltered, filtered = side_by_side(pairs)
    for seed, (_, safe), m_plain, (m_safe, series) in zip(seeds, pairs, unfiltered, filtered):
        assert m_plain["min_pairwise_distance_m"] < 0.2, seed
        assert_safe(safe, series)
        assert m_safe["final_max_abs_distance_error_m"] < 5e-3 and m_safe["target_inside_hull"], seed


def test_lossy_estimate_links_do_not_make_the_filter_unsafe():
    """The filter uses only the agent's own measurements: lost estimates change nothing of it."""
    plain, safe = with_safety("paper-flocking", FLOCKING_SAFETY, 9, duration=12.0)
    plan = parse_fault_table({"staleness": "max_age", "max_age": 0.1, "link": [
        {"loss": {"model": "gilbert", "p": 0.03, "r": 0.3}, "delay": {"model": "uniform", "low": 0.01, "high": 0.03},
         "order": "reorder"}]}, "lossy", safe.n)
    m_plain, _ = run_reference(plain.with_faults(plan), None)
    m_safe, rec = run_reference(safe.with_faults(plan), None)
    assert m_safe["faults"]["links"]  # the plan did act
    assert m_plain["min_pairwise_distance_m"] < 0.06
    assert_safe(safe, rec.series())


def test_rotating_and_translating_the_world_changes_no_safety_metric():
    """A frame-free run (no compass, constant v0 turned with the world). The observer is the
    continuous boundary layer: the sliding mode of ``unit`` alone amplifies rounding to
    O(alpha dt), filter or not."""
    _, safe = with_safety("paper-flocking", FLOCKING_SAFETY, 0, duration=6.0)
    rng = np.random.default_rng(3)
    poses = np.column_stack([rng.uniform(-0.15, 0.15, size=(5, 2)), rng.uniform(-math.pi, math.pi, 5)])
    turn, shift = 2.0, np.array([5.0, -3.0])
    c, s = math.cos(turn), math.sin(turn)
    rot = np.array([[c, -s], [s, c]])
    moved = np.column_stack([poses[:, :2] @ rot.T + shift, poses[:, 2] + turn])
    v0 = np.array([0.02, 0.01])

    def scenario(p, v):
        return replace(safe, observer="boundary", observer_epsilon=0.01, compass=False, v0=ConstantVelocity(*v.tolist()), initial_poses=p)

    a, _ = run_reference(scenario(poses, v0), None)
    b, _ = run_reference(scenario(moved, rot @ v0), None)
    assert a["safety"]["filter_changed_ticks"] > 0
    for key in ("min_pairwise_distance_m", "min_pairwise_distance_time_s", "max_filter_change_v_mps",
                "max_filter_change_w_radps", "mean_filter_change_v_mps", "mean_filter_change_w_radps"):
        assert b["safety"][key] == pytest.approx(a["safety"][key], rel=1e-6, abs=1e-9), key
    for key in ("collision_ticks", "collision_pairs", "filter_changed_agent_ticks", "filter_stopped_agent_ticks"):
        assert b["safety"][key] == a["safety"][key], key


def test_arena_walls_keep_every_robot_inside():
    """Seed 9's flock climbs to y = 0.338 m in its first seconds: a wall at y = 0.32 m holds
    every centre D_s / 2 = 3 cm below it."""
    table = FLOCKING_SAFETY + "arena = [[-0.4, 0.4], [-0.4, 0.32]]\n"
    plain, safe = with_safety("paper-flocking", table, 9, duration=8.0)
    ((m_plain, r_plain),) = run_batch([plain])
    m_safe, r_safe = run_reference(safe, None)
    highest = [r.series()["poses"][..., 1].max() for r in (r_plain, r_safe)]
    assert highest[0] > 0.32 - 0.03 + 0.03  # without walls a robot's body crosses the wall line
    assert highest[1] <= 0.32 - 0.03 + MARGIN
    assert_safe(safe, r_safe.series())
