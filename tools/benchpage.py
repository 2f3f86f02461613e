"""The benchmark page: one bench result (:func:`zflock.tools.bench.run_bench`, or its JSON)
written as Markdown, every table of that one run side by side with the machine, the date,
the commit, the versions and the command that made it.

The page holds figures only; what they mean and where the time goes is explained in
docs/benchmark-notes.md, which refers to the page instead of repeating its numbers.
"""

from __future__ import annotations

from pathlib import Path

NOTES = "benchmark-notes.md"


def _cell(value) -> str:
    # a pipe would end the cell early
    return str(value).replace("|", "\\|")


def markdown_table(headers: list[str], rows: list[list]) -> list[str]:
    """A GitHub-flavoured Markdown table: one line per row, cells as given (numbers
    already formatted), the first column left-aligned and the others right-aligned."""
    align = [":---"] + ["---:"] * (len(headers) - 1)
    lines = ["| " + " | ".join(_cell(h) for h in headers) + " |", "| " + " | ".join(align) + " |"]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return lines


def _facts(result: dict) -> list[str]:
    m, v, s = result["machine"], result["versions"], result["settings"]
    load = result["load_average"]
    facts = [
        ("command", f"`{result.get('command', 'not recorded')}`"),
        ("date", result["date"]),
        ("commit", result.get("commit", "not recorded")),
        ("machine", f"{m['cpu_model']}, {m['cpu_count']} CPUs ({m['cpus_usable']} usable); {m['platform']}"),
        ("Python", f"{m['python']} ({m['python_implementation']})"),
        ("numpy, eclipse-zenoh, msgpack", f"{v.get('numpy')}, {v.get('eclipse-zenoh')}, {v.get('msgpack')}"),
        ("zflock", v.get("zflock", "not installed")),
        ("load average at start, end", f"{load['start']}, {load['end']}"),
        ("repetitions", f"{s['repeat']}{' (--quick)' if s['quick'] else ''}; {s['statistic']}"),
        ("scenarios", s["scenarios"]),
        ("bench wall time", f"{result['bench_wall_s']:.0f} s"),
    ]
    return [f"- {name}: {value}" for name, value in facts]


def _lockstep(result: dict) -> list[str]:
    rows = []
    for r in result["results"]:
        step = r["control_step_cpu_us"]
        pss = "-" if r.get("agent_pss_mb") is None else f"{r['agent_pss_mb']:.1f}"
        alone = r.get("standalone_agent_peak_rss_mb")
        standalone = "-" if alone is None else f"{alone:.1f}"
        rows.append([
            r["n"], r["edges"], r["ticks"],
            f"{r['bare']['ticks_per_s']:.0f}", f"{r['ceiling']['ticks_per_s']:.0f}", f"{r['real']['ticks_per_s']:.0f}",
            f"{r['real_over_ceiling']:.2f}", ", ".join(f"{x:.2f}" for x in r["real_over_ceiling_per_repeat"]),
            f"{r['real_over_bare']:.2f}", f"{r['ceiling_over_bare']:.2f}",
            f"{r['reference']['ticks_per_s']:.0f}", f"{r['vectorised']['ticks_per_s']:.0f}",
            f"{step['median_us']:.0f} / {step['p99_us']:.0f}",
            f"{r['agent_peak_rss_mb']:.1f} / {pss}", standalone,
            f"{r['startup_to_ready_s']:.2f}", r["realtime_20hz"],
        ])
    headers = [
        "N", "edges", "ticks", "bare ticks/s", "ceiling ticks/s", "real ticks/s", "real/ceiling",
        "real/ceiling per repetition", "real/bare", "ceiling/bare",
        "reference ticks/s", "vectorised ticks/s", "control step CPU us median / p99",
        "agent MB peak RSS / PSS", "standalone agent MB peak RSS", "ready s from launch", "realtime 20 Hz",
    ]
    lines = ["## Lockstep", "", *markdown_table(headers, rows)]
    alone = result.get("standalone_agents")
    if alone:
        lines += ["", (
            f"Agent MB: the forked agents' largest peak RSS (VmHWM) and median PSS. Standalone: a run at N = "
            f"{alone['n']} whose agents are `zflock agent` processes of their own, as on a robot; the largest peak "
            f"RSS of such a process, of its command line's parse before the exec and of the agent's image after it, "
            f"{alone['peak_rss_mb']['max']:.1f} MB (median {alone['peak_rss_mb']['median']:.1f}); of the parse "
            f"alone {alone['parse_peak_rss_mb']['max']:.1f} MB, of the image alone "
            f"{alone['image_peak_rss_mb']['max']:.1f} MB; PSS median {alone['pss_mb']['median']:.1f} MB. Agents "
            f"with numpy in their image: {alone.get('agents_with_numpy', 'not measured')} (an agent imports it "
            f"only for a fault plan's random fates)." + _realtime_alone(alone.get("realtime"))
        )]
    return lines


def _realtime_alone(rt: dict | None) -> str:
    if not rt:
        return ""
    return (f" The same on the realtime clock (what the systemd unit runs), N = {rt['n']}: peak RSS "
            f"{rt['peak_rss_mb']['max']:.1f} MB (median {rt['peak_rss_mb']['median']:.1f}), agents with numpy: "
            f"{rt['agents_with_numpy']}.")


def _realtime(result: dict) -> list[str]:
    rt = result["realtime"]
    head = [
        "## Realtime",
        "",
        f"Agents at {rt['control_hz']:g} Hz, each sent its measurement at {rt.get('sense_hz') or rt['world_hz']:g} Hz, "
        f"the world at {rt['world_hz']:g} Hz, {rt['seconds']:g} s per run, in ascending N up to the first run "
        f"missing {rt['missed_limit']:.0%} or more of its deadlines. Largest N under {rt['missed_limit']:.0%}: "
        f"**{rt['largest_n_at_20hz_under_1pct_missed']}**.",
        "",
    ]
    if not rt["runs"]:
        return head[:-1]
    rows = [
        [
            r["n"], f"{r['missed_deadlines']} ({r['missed_share']:.2%})", f"{r['worst_agent_missed_share']:.1%}",
            r["missed_after_end"], r["halts"], f"{r['world_missed_deadlines']} of {r['world_steps']}",
            f"{r['ready_s']:.2f}", f"{r['agent_step_cpu_us']:.0f}", f"{r['agent_process_cpu_per_step_us']:.0f}",
        ]
        for r in rt["runs"]
    ]
    headers = [
        "N", "missed deadlines", "worst agent", "missed after the end", "halts", "world late",
        "ready s", "control step CPU us", "agent process CPU us per step",
    ]
    return head + markdown_table(headers, rows)


def _large(result: dict) -> list[str]:
    large = result["large_reference"]
    if not large:
        return []
    v, p = large["vectorised"], large["per_agent"]
    rows = [
        ["vectorised", v["ticks"], f"{v['ticks_per_s']:.0f}", f"median of {len(v['runs'])}"],
        ["per agent", p["ticks"], f"{p['ticks_per_s']:.1f}", "one run"],
    ]
    return [
        f"## Reference at N = {large['n']}",
        "",
        f"{large['edges']} edges, each agent within a few cm of its place.",
        "",
        *markdown_table(["reference", "ticks", "steps/s", ""], rows),
    ]


def _cpu(result: dict) -> list[str]:
    rows = []
    for r in result["results"]:
        for kind in ("ceiling", "real"):
            c = r[kind]["cpu_per_tick"]
            rows.append([
                r["n"], kind, f"{c['wall_ms']:.2f}", f"{c['world_ms']:.2f} / {c['world_main_thread_ms']:.2f}",
                f"{c['agent_ms']:.2f} / {c['agent_main_thread_ms']:.2f}", f"{c['all_processes_ms']:.1f}",
                f"{c['machine_share']:.0%}",
            ])
    headers = ["N", "kind", "wall ms", "world ms", "agent ms (median)", "all processes ms", "machine share"]
    return [
        "## Where the time goes",
        "",
        "Lockstep-loop CPU per tick (all threads / the loop's own thread); machine share: all processes' CPU "
        "over wall time times CPUs.",
        "",
        *markdown_table(headers, rows),
    ]


def _codec(result: dict) -> list[str]:
    rows = []
    for r in result["results"]:
        codec, size = r["codec_cpu_us"], r["message_bytes"]["real"]
        for kind in ("sense", "estimate", "command"):
            rows.append([
                r["n"], kind, f"{size[kind]:.0f}", f"{codec[kind]['encode']['median_us']:.1f}",
                f"{codec[kind]['decode']['median_us']:.1f}",
            ])
        world = r["world_tick_cpu_us"]
        rows.append([r["n"], "world model, one tick", "", "", f"{world['median_us']:.0f} (median)"])
    return [
        "## Codec and world model",
        "",
        "Thread CPU time per call, us (medians), on the messages of an in-process run of the same scenario.",
        "",
        *markdown_table(["N", "message", "bytes", "encode us", "decode us"], rows),
    ]


def ablation_rows(ablation: dict) -> list[list[str]]:
    """One row per ablation step: its name, the step it is compared with, and per N
    "ticks/s (x bare, x that step)"."""
    rows = []
    for step in ablation["steps"]:
        cells = [step["step"], step["against"] or "-"]
        for n in ablation["ns"]:
            c = step["by_n"][str(n)]
            against = "" if c["over_against"] is None else f", x{c['over_against']:.2f}"
            cells.append(f"{c['ticks_per_s']:.0f} (x{c['over_bare']:.2f}{against})")
        rows.append(cells)
    return rows


def _ablation(result: dict) -> list[str]:
    ablation = result.get("ablation")
    if not ablation:
        return []
    return [
        "## Ablation: from bare Zenoh to a real run",
        "",
        "Lockstep ticks/s, medians; in brackets the medians of the per-repetition ratios to bare and to the "
        "step compared with (the runs of one repetition back to back). Each `+` step adds one switch of "
        "`tools/bare.py` to the step above it.",
        "",
        *markdown_table(["step", "against", *(f"N = {n}" for n in ablation["ns"])], ablation_rows(ablation)),
    ]


def _sweeps(result: dict) -> list[str]:
    sweeps = result.get("sweeps")
    if not sweeps:
        return []
    rows = [[r["sweep"], f"{r['runs']} x {r['ticks']}", r["jobs"], f"{r['batched_runs_per_s']:.2f}",
             f"{r['per_agent_runs_per_s']:.2f}", f"{r['per_agent_runs']} runs", f"{r['speedup']:.1f}x",
             f"{r['batched_s']:.1f}"] for r in sweeps]
    return [
        "## Sweeps: batched engine against the per-agent pool",
        "",
        "paper-flocking under the grid's estimate-channel faults, both engines on the same worker processes "
        "and the sweep's own work units; time of computing the runs (no files, no figures). The batched "
        "engine runs the whole grid, the per-agent pool the runs named, spread over the same grid.",
        "",
        *markdown_table(["sweep", "runs x ticks", "workers", "batched runs/s", "per-agent runs/s",
                         "per-agent measured on", "batched / per-agent", "batched s"], rows),
    ]


def _failed(result: dict) -> list[str]:
    failed = result["failed_runs"]
    if not failed:
        return ["No run failed."]
    return [f"{len(failed)} run(s) failed and were run again:", ""] + [
        f"- {f['run']} (attempt {f['attempt']}): {f['failure']}" for f in failed
    ]


def _profile(result: dict) -> list[str]:
    profile = result.get("profile")
    if not profile:
        return []
    rows = [
        [f"`{row['function']}`", row["calls"], f"{row['tottime_us_per_tick']:.1f}", f"{row['cumtime_us_per_tick']:.1f}"]
        for row in profile["top_tottime"]
    ]
    return [
        f"## Profile: agent {profile['agent']} of N = {profile['n']}",
        "",
        f"Main-thread CPU {profile['main_thread_cpu_us_per_tick']:.0f} us per tick (cProfile, own time).",
        "",
        *markdown_table(["function", "calls", "own us/tick", "cumulative us/tick"], rows),
    ]


def bench_markdown(result: dict) -> str:
    """The page for one bench ``result`` (the dict :func:`run_bench` returns, or its JSON)."""
    parts = [
        ["# Benchmark"],
        [
            "Written by `zflock bench --markdown` from one run of the benchmark: every figure on this page "
            "comes from that run, on the machine below. Regenerate it rather than edit it. What each "
            f"measurement is and where the time goes: [{NOTES}]({NOTES})."
        ],
        _facts(result),
        _lockstep(result),
        _realtime(result),
        _large(result),
        _ablation(result),
        _sweeps(result),
        _cpu(result),
        _codec(result),
        _profile(result),
        ["## Failed runs", "", *_failed(result)],
    ]
    return "\n\n".join("\n".join(p) for p in parts if p) + "\n"


def write_bench_markdown(result: dict, path: Path) -> None:
    """Write the page for ``result`` to ``path`` (its folder made if missing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(bench_markdown(result))
