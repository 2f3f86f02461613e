"""The benchmark: the lattice generator, and the quickest bench end to end (real processes,
real Zenoh on loopback). No speed is asserted anywhere: only that every number is there and
positive, and that no process outlives a run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tests.support import fake_bench_run, fixed_bench_runs, project_processes
from zflock.tools.cli import app
from zflock.tools.lattice import lattice_scenario, lattice_toml, triangulated_lattice
from zflock.world.scenario import ScenarioError
from zflock.world.scenario_file import parse_scenario, rigidity_matrix

REPO = Path(__file__).resolve().parents[1]


def _connected(n: int, edges: list[tuple[int, int]]) -> bool:
    adjacent = {i: set() for i in range(n)}
    for i, j in edges:
        adjacent[i].add(j)
        adjacent[j].add(i)
    seen, frontier = {0}, [0]
    while frontier:
        for j in adjacent[frontier.pop()] - seen:
            seen.add(j)
            frontier.append(j)
    return len(seen) == n


# --------------------------------------------------------------------------------------
# The lattice generator


@pytest.mark.parametrize("n", [2, 3, 4, 5, 7, 20, 50])
def test_lattice_has_2n_minus_3_edges_full_rank_and_is_connected(n):
    spacing = 0.1
    positions, edges = triangulated_lattice(n, spacing)
    assert positions.shape == (n, 2)
    assert len(edges) == 2 * n - 3
    assert len(set(edges)) == len(edges)
    assert all(0 <= i < j < n for i, j in edges)
    rank = np.linalg.matrix_rank(rigidity_matrix(positions, np.array(edges)))
    assert rank == 2 * n - 3
    assert _connected(n, edges)
    # every edge is a lattice edge, one spacing long; no two agents share a position
    lengths = [np.hypot(*(positions[i] - positions[j])) for i, j in edges]
    assert np.allclose(lengths, spacing)
    gaps = np.hypot(*(positions[:, None, :] - positions[None, :, :]).transpose(2, 0, 1))
    assert gaps[~np.eye(n, dtype=bool)].min() > 0.99 * spacing


@pytest.mark.parametrize("n", [5, 20, 50])
def test_lattice_scenario_passes_the_scenario_rigidity_check(n):
    scenario, text = lattice_scenario(n, ticks=50)
    assert scenario.n == n and scenario.a == 2 * n - 3 and scenario.rigidity_rank == 2 * n - 3
    assert scenario.ticks == 50 and not scenario.warnings
    again = parse_scenario(text, "again")
    assert np.array_equal(again.edges, scenario.edges)
    assert np.array_equal(again.desired, scenario.desired)


def test_a_lattice_with_an_edge_removed_is_rejected_by_the_rigidity_check():
    text = lattice_toml(20, ticks=10)
    scenario = parse_scenario(text)
    kept = (scenario.edges[1:] + 1).tolist()
    start = text.index("edges = ")
    end = text.index("\n", start)
    with pytest.raises(ScenarioError, match="rigid|connected"):
        parse_scenario(text[:start] + f"edges = {kept}" + text[end:])


def test_lattice_needs_two_agents_and_two_ticks():
    with pytest.raises(ValueError):
        triangulated_lattice(1)
    with pytest.raises(ValueError):
        lattice_toml(5, ticks=1)


# --------------------------------------------------------------------------------------
# End to end


def _positive(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0


@pytest.mark.processes
def test_quick_bench_end_to_end_writes_complete_json(tmp_path):
    out = tmp_path / "bench.json"
    page = tmp_path / "docs" / "benchmark.md"
    runs = tmp_path / "runs"
    # in the order of bench's parameters, as the recorded command lists them
    args = ["bench", "--ticks", "30", "--quick", "--json", str(out), "--markdown", str(page), "--keep", str(runs),
            "--profile", "5", "--ablation", "5"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "real/" in result.output and "vectorised" in result.output and "largest N under 1% missed" in result.output
    assert project_processes() == []

    data = json.loads(out.read_text())
    assert data["schema"] == "zflock-bench/1"
    assert data["date"]
    assert data["command"] == "zflock " + " ".join(args)
    assert data["commit"]
    machine = data["machine"]
    assert _positive(machine["cpu_count"]) and machine["cpu_model"] and machine["python"]
    assert data["settings"]["repeat"] == 1 and data["settings"]["quick"] is True
    assert data["settings"]["ns"] == [5]
    realtime = data["realtime"]
    assert realtime["control_hz"] == 20.0 and realtime["ns"] == [5]
    (rt,) = realtime["runs"]
    assert rt["n"] == 5 and rt["control_hz"] == 20.0
    # 1 s at 20 Hz: about 20 control slots per agent, each a step or a missed deadline
    assert 5 * 15 <= rt["agent_steps"] + rt["missed_deadlines"] <= 5 * 30
    assert rt["missed_share"] == pytest.approx(rt["missed_deadlines"] / (rt["agent_steps"] + rt["missed_deadlines"]))
    assert realtime["largest_n_at_20hz_under_1pct_missed"] == (5 if rt["passed"] else None)
    assert _positive(rt["agent_step_cpu_us"]) and rt["world_steps"] >= 90
    large = data["large_reference"]
    assert large["n"] == 100 and large["edges"] == 197
    assert _positive(large["vectorised"]["ticks_per_s"]) and _positive(large["per_agent"]["ticks_per_s"])
    assert large["vectorised"]["ticks"] == 30 and large["per_agent"]["ticks"] == 20
    assert isinstance(data["failed_runs"], list)
    (r,) = data["results"]
    assert r["n"] == 5 and r["edges"] == 7 and r["ticks"] == 30
    for kind in ("bare", "ceiling", "real", "reference", "vectorised"):
        assert _positive(r[kind]["ticks_per_s"]), kind
        assert len(r[kind]["runs"]) == 1
    for kind in ("ceiling", "real"):
        assert _positive(r[kind]["ready_s"]), kind
        # from the launch: the processes' start-up comes first
        assert r[kind]["launch_to_ready_s"] > r[kind]["ready_s"], kind
        assert _positive(r[kind]["agent_peak_rss_mb"]["max"]), kind
        cpu = r[kind]["cpu_per_tick"]
        for key in ("wall_ms", "world_ms", "world_main_thread_ms", "agent_ms", "agent_main_thread_ms",
                    "all_processes_ms", "machine_share"):
            assert _positive(cpu[key]), (kind, key)
    assert r["startup_to_ready_s"] == r["real"]["launch_to_ready_s"] and r["world_ready_s"] == r["real"]["ready_s"]
    for key in ("real_over_ceiling", "real_over_ceiling_of_medians", "real_over_bare", "ceiling_over_bare",
                "startup_to_ready_s", "agent_peak_rss_mb"):
        assert _positive(r[key]), key
    step = r["control_step_cpu_us"]
    assert _positive(step["median_us"]) and step["p99_us"] >= step["median_us"]
    assert step["samples"] == 5 * 30
    assert r["realtime_20hz"] == f"{rt['missed_share']:.1%} missed"
    # the standalone agents' memory is produced (not judged: a figure of the machine), from
    # agents that were processes of their own (no zygote), the process's peak covering both
    # its parse's and its image's
    alone = data["standalone_agents"]
    assert alone["n"] == 5 and r["standalone_agent_peak_rss_mb"] == alone["peak_rss_mb"]["max"]
    for key in ("peak_rss_mb", "image_peak_rss_mb", "parse_peak_rss_mb", "pss_mb"):
        assert _positive(alone[key]["median"]) and alone[key]["max"] >= alone[key]["median"], key
    assert alone["peak_rss_mb"]["max"] == max(alone["image_peak_rss_mb"]["max"], alone["parse_peak_rss_mb"]["max"])
    assert alone["agents_with_numpy"] == 0  # an agent process holds no numpy (its largest part)
    # ... also on the realtime clock, as the systemd unit runs it
    rt_alone = alone["realtime"]
    assert rt_alone["n"] == 5 and rt_alone["agents_with_numpy"] == 0 and _positive(rt_alone["peak_rss_mb"]["max"])
    assert len(list((runs / "standalone-n5" / "realtime" / "logs").glob("agent_*.out"))) == 5
    assert (f"The same on the realtime clock (what the systemd unit runs), N = 5: peak RSS "
            f"{rt_alone['peak_rss_mb']['max']:.1f} MB") in page.read_text()
    logs = runs / "standalone-n5" / "run" / "logs"
    assert len(list(logs.glob("agent_*.out"))) == 5 and not (logs / "zygote.log").exists()
    # the ceiling sends what a real run sends: same sizes per message kind
    sizes = r["message_bytes"]
    for kind in ("sense", "estimate", "command"):
        assert _positive(sizes["real"][kind])
        assert abs(sizes["ceiling"][kind] - sizes["real"][kind]) <= 0.05 * sizes["real"][kind], kind
    profile = data["profile"]
    assert profile["n"] == 5 and _positive(profile["main_thread_cpu_us_per_tick"])
    assert _positive(profile["cumtime_us_per_tick"]["agent_step"])
    assert profile["top_tottime"]
    # the page is this run's: its command, commit and measured figures, every section
    text = page.read_text()
    assert f"\n- command: `{data['command']}`\n" in text and f"\n- commit: {data['commit']}\n" in text
    assert f"| {r['standalone_agent_peak_rss_mb']:.1f} |" in text and "Standalone: a run at N = 5" in text
    assert (f"| 5 | 7 | 30 | {r['bare']['ticks_per_s']:.0f} | {r['ceiling']['ticks_per_s']:.0f} | "
            f"{r['real']['ticks_per_s']:.0f} | ") in text
    # the ablation: every step ran at N = 5, side by side with bare, ceiling and real
    ablation = data["ablation"]
    assert ablation["ns"] == [5] and len(ablation["steps"]) == 10  # bare, 7 switches, ceiling, real
    for step in ablation["steps"]:
        cell = step["by_n"]["5"]
        assert _positive(cell["ticks_per_s"]) and _positive(cell["over_bare"]), step["step"]
    by_step = {s["step"]: s["by_n"]["5"] for s in ablation["steps"]}
    assert by_step["bare"]["ticks_per_s"] == r["bare"]["ticks_per_s"]
    assert by_step["real"]["over_bare"] == pytest.approx(r["real_over_bare"])
    assert f"| + heartbeats | + zygote | {by_step['+ heartbeats']['ticks_per_s']:.0f} (x" in text
    assert f"| 5 | real | {r['real']['cpu_per_tick']['wall_ms']:.2f} | " in text
    assert f"| vectorised | 30 | {large['vectorised']['ticks_per_s']:.0f} | median of 1 |" in text
    assert f"| 5 | {rt['missed_deadlines']} ({rt['missed_share']:.2%}) | " in text
    assert "## Profile: agent" in text


def test_medians_paired_ratios_and_failed_runs_are_reported(monkeypatch):
    """The aggregation alone, with the runs replaced by fixed numbers."""
    import zflock.tools.bench as bench

    fixed_bench_runs(monkeypatch)
    lines = []
    result = bench.run_bench((5,), repeat=3, ticks=5, realtime_ns=(), large_n=None, log=lines.append)
    assert result["realtime"]["largest_n_at_20hz_under_1pct_missed"] == "not measured"
    assert r_vectorised(result) == 5000.0
    (r,) = result["results"]
    assert r["ceiling"]["ticks_per_s"] == 200.0 and r["real"]["ticks_per_s"] == 60.0
    assert r["real_over_ceiling_per_repeat"] == [0.5, 0.3, 0.8]
    assert r["real_over_ceiling"] == 0.5  # median of the paired ratios
    assert r["real_over_ceiling_of_medians"] == 0.3
    assert r["bare"]["ticks_per_s"] == 500.0
    np.testing.assert_allclose(r["real_over_bare_per_repeat"], [50 / 400, 60 / 500, 240 / 600])
    assert r["real_over_bare"] == pytest.approx(0.125)
    np.testing.assert_allclose(r["ceiling_over_bare_per_repeat"], [0.25, 0.4, 0.5])
    assert r["ceiling_over_bare"] == pytest.approx(0.4)
    assert result["ablation"] is None
    assert [f["run"] for f in result["failed_runs"]] == ["real N=5 repeat 1"]
    assert any("attempt 1 of 3 failed" in line for line in lines)
    from zflock.tools.bench_tables import bench_table

    assert "failed run(s) were run again" in str(bench_table(result).caption)

    def down(scenario, source, folder):
        raise bench.BenchError("down")

    monkeypatch.setattr(bench, "ceiling_once", lambda s, src, folder: fake_bench_run(100.0))
    monkeypatch.setattr(bench, "real_once", down)
    with pytest.raises(bench.BenchError, match="all 2 attempts failed"):
        bench.run_bench((5,), repeat=1, ticks=5, attempts=2, realtime_ns=(), large_n=None)


def r_vectorised(result: dict) -> float:
    (r,) = result["results"]
    return r["vectorised"]["ticks_per_s"]


def test_largest_realtime_n_stops_at_the_first_failure():
    from zflock.tools.bench import largest_realtime_n

    runs = [{"n": n, "passed": ok} for n, ok in ((20, False), (5, True), (10, True), (30, True))]
    assert largest_realtime_n(runs) == 10
    assert largest_realtime_n([{"n": 5, "passed": False}]) is None


@pytest.mark.processes
def test_a_failing_ceiling_run_ends_every_process(tmp_path):
    from zflock.tools.ceiling import CeilingError, run_ceiling

    scenario, _ = lattice_scenario(5, ticks=10)
    with pytest.raises(CeilingError, match="world"):
        run_ceiling(scenario, str(tmp_path / "missing.toml"), tmp_path / "run")
    assert project_processes() == []


@pytest.mark.processes
def test_bench_runs_as_a_module():
    done = subprocess.run(
        [sys.executable, "-m", "zflock.tools.cli_bench", "--help"], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert "--repeat" in done.stdout
