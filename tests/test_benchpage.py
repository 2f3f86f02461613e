"""The benchmark page: Markdown tables, a page from a bench result (and from its JSON), and
``zflock bench --markdown`` refusing a bad path before it measures anything. The runs are
replaced by fixed numbers here; the quick bench of real processes writes a page in
tests/test_bench.py."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

import zflock.tools.bench as bench
from tests.support import fixed_bench_runs
from zflock.tools.benchpage import bench_markdown, markdown_table, write_bench_markdown
from zflock.tools.cli import app


def test_markdown_table_aligns_and_escapes_pipes():
    lines = markdown_table(["N", "a|b"], [[5, "1 | 2"], [20, 3.5]])
    assert lines == [
        "| N | a\\|b |",
        "| :--- | ---: |",
        "| 5 | 1 \\| 2 |",
        "| 20 | 3.5 |",
    ]


REALTIME_RUN = {
    "n": 5, "control_hz": 20.0, "world_hz": 100.0, "wall_s": 1.0, "ready_s": 0.4, "agent_steps": 98,
    "missed_deadlines": 2, "missed_share": 0.02, "missed_after_end": 3, "worst_agent_missed_share": 0.05,
    "halts": 1, "world_steps": 101, "world_missed_deadlines": 4, "agent_step_cpu_us": 101.4,
    "agent_process_cpu_per_step_us": 1234.6, "passed": False,
}
LARGE = {
    "n": 100, "edges": 197,
    "vectorised": {"ticks": 30, "ticks_per_s": 2468.2, "runs": [{}, {}, {}]},
    "per_agent": {"ticks": 20, "ticks_per_s": 55.55, "wall_s": 0.36},
}


@pytest.fixture
def result(monkeypatch) -> dict:
    """run_bench's own aggregation over fixed runs (ceiling 100, 200, 300 and real 50, 60, 240
    ticks/s, the first real attempt failing), with a realtime run and a large reference."""
    fixed_bench_runs(monkeypatch)
    out = bench.run_bench((5,), repeat=3, ticks=5, realtime_ns=(), large_n=None)
    out["realtime"]["runs"] = [REALTIME_RUN]
    out["realtime"]["largest_n_at_20hz_under_1pct_missed"] = None
    out["large_reference"] = LARGE
    out["command"], out["commit"] = "zflock bench --n 5 --repeat 3", "0123456789ab"
    return out


def test_the_page_holds_every_table_of_the_run_with_its_facts(result):
    page = bench_markdown(result)
    m, v = result["machine"], result["versions"]
    assert page.startswith("# Benchmark\n")
    assert "[benchmark-notes.md](benchmark-notes.md)" in page
    assert "\n- command: `zflock bench --n 5 --repeat 3`\n" in page
    assert "\n- commit: 0123456789ab\n" in page
    assert f"\n- date: {result['date']}\n" in page
    assert f"{m['cpu_model']}, {m['cpu_count']} CPUs ({m['cpus_usable']} usable)" in page
    assert f"\n- numpy, eclipse-zenoh, msgpack: {v['numpy']}, {v['eclipse-zenoh']}, {v['msgpack']}\n" in page
    assert f"\n- Python: {m['python']} ({m['python_implementation']})\n" in page
    # lockstep: medians 200 and 60 ticks/s, the median of the paired ratios 0.5, each ratio
    (row,) = [ln for ln in page.splitlines() if ln.startswith("| 5 | 7 | 5 |")]
    # bare 400, 500, 600: real/bare 0.125, 0.12, 0.4 and ceiling/bare 0.25, 0.4, 0.5 per repetition
    assert row.startswith("| 5 | 7 | 5 | 500 | 200 | 60 | 0.50 | 0.50, 0.30, 0.80 | 0.12 | 0.40 | 1000 | 5000 | ")
    step = result["results"][0]["control_step_cpu_us"]
    # the fixed standalone agents: 45 MB at the smallest N
    assert row.endswith(f" | {step['median_us']:.0f} / {step['p99_us']:.0f} | 41.0 / - | 45.0 | 2.00 | not measured |")
    assert "Standalone: a run at N = 5 whose agents are `zflock agent` processes of their own" in page
    # realtime, the large reference, the CPU per tick of both kinds, the failed attempt
    assert "Largest N under 1%: **None**" in page
    assert "| 5 | 2 (2.00%) | 5.0% | 3 | 1 | 4 of 101 | 0.40 | 101 | 1235 |" in page
    assert "## Reference at N = 100" in page and "197 edges" in page
    assert "| vectorised | 30 | 2468 | median of 3 |" in page and "| per agent | 20 | 55.5 | one run |" in page
    assert "| 5 | ceiling | 1.00 | 1.00 / 1.00 | 1.00 / 1.00 | 1.0 | 100% |" in page
    assert "| 5 | real | 1.00 | 1.00 / 1.00 | 1.00 / 1.00 | 1.0 | 100% |" in page
    assert "- real N=5 repeat 1 (attempt 1): spurious failure" in page
    codec = result["results"][0]["codec_cpu_us"]["estimate"]
    assert "| estimate | " in page and f"| {codec['decode']['median_us']:.1f} |" in page


def test_the_page_from_the_json_is_the_same_page(result, tmp_path):
    stored = json.loads(json.dumps(result))
    page = tmp_path / "docs" / "benchmark.md"
    write_bench_markdown(stored, page)
    assert page.read_text() == bench_markdown(result)


def test_a_run_without_realtime_large_reference_or_failures_says_so(result):
    result["realtime"]["runs"], result["large_reference"], result["failed_runs"] = [], None, []
    result["realtime"]["largest_n_at_20hz_under_1pct_missed"] = "not measured"
    page = bench_markdown(result)
    assert "Largest N under 1%: **not measured**" in page
    assert "missed deadlines |" not in page and "## Reference at N" not in page
    assert page.rstrip().endswith("## Failed runs\n\nNo run failed.")


def test_bench_writes_the_page_with_the_command_as_given(result, monkeypatch, tmp_path):
    monkeypatch.setattr(bench, "run_bench", lambda *args, **kwargs: dict(result))
    monkeypatch.setattr(bench, "source_commit", lambda: "fedcba987654")
    page = tmp_path / "page.md"
    done = CliRunner().invoke(app, ["bench", "--n", "5", "--n", "7", "--quick", "--no-large", "--markdown", str(page)])
    assert done.exit_code == 0, done.output
    text = page.read_text()
    assert f"\n- command: `zflock bench --n 5 --n 7 --quick --markdown {page} --no-large`\n" in text
    assert "\n- commit: fedcba987654\n" in text


@pytest.mark.parametrize("option", ["--markdown", "--json"])
def test_an_output_path_that_is_a_directory_is_refused_before_the_bench(option, monkeypatch, tmp_path):
    def never(*args, **kwargs):
        raise AssertionError("the bench ran")

    monkeypatch.setattr(bench, "run_bench", never)
    done = CliRunner().invoke(app, ["bench", "--quick", option, str(tmp_path)])
    assert done.exit_code == 2
    assert done.output.strip() == f"error: {option}: {tmp_path} is a directory"
    assert list(tmp_path.iterdir()) == []


def test_the_page_holds_the_sweeps_when_the_bench_timed_them(result):
    assert "## Sweeps" not in bench_markdown(result)
    result["sweeps"] = [{"sweep": "4x4x2", "runs": 32, "ticks": 3201, "jobs": 2, "batched_s": 2.5,
                         "batched_runs_per_s": 12.8, "per_agent_runs": 32, "per_agent_s": 40.0,
                         "per_agent_runs_per_s": 0.8, "speedup": 16.0}]
    page = bench_markdown(result)
    assert "## Sweeps: batched engine against the per-agent pool" in page
    assert "| 4x4x2 | 32 x 3201 | 2 | 12.80 | 0.80 | 32 runs | 16.0x | 2.5 |" in page
