"""The benchmark's terminal tables (rich), from one result of :func:`zflock.tools.bench.run_bench`."""

from __future__ import annotations

from rich.table import Table

from zflock.tools.benchpage import ablation_rows


def bench_table(result: dict) -> Table:
    repeat = result["settings"]["repeat"]
    m = result["machine"]
    table = Table(
        title=f"zflock bench: lockstep ticks/s, medians of {repeat} run{'s' if repeat > 1 else ''} each",
        caption=(
            f"{result['date']} | {m['cpu_model']}, {m['cpu_count']} CPUs | Python {m['python']} | "
            f"load avg {result['load_average']['start']} -> {result['load_average']['end']}"
            + (
                f" | {len(result['failed_runs'])} failed run(s) were run again: see failed_runs"
                if result["failed_runs"]
                else ""
            )
        ),
    )
    for header in (
        "N", "edges", "ticks", "bare\nticks/s", "ceiling\nticks/s", "real\nticks/s", "real/\nceiling", "real/\nbare",
        "reference\nticks/s",
        "vectorised\nticks/s", "step CPU us\nmedian / p99", "agent MB\npeak RSS / PSS", "standalone\nagent MB", "ready s\nfrom launch", "realtime\n20 Hz",
    ):
        table.add_column(header, justify="right")
    for r in result["results"]:
        step = r["control_step_cpu_us"]
        table.add_row(
            str(r["n"]),
            str(r["edges"]),
            str(r["ticks"]),
            f"{r['bare']['ticks_per_s']:.0f}",
            f"{r['ceiling']['ticks_per_s']:.0f}",
            f"{r['real']['ticks_per_s']:.0f}",
            f"{r['real_over_ceiling']:.2f}",
            f"{r['real_over_bare']:.2f}",
            f"{r['reference']['ticks_per_s']:.0f}",
            f"{r['vectorised']['ticks_per_s']:.0f}",
            f"{step['median_us']:.0f} / {step['p99_us']:.0f}",
            f"{r['agent_peak_rss_mb']:.1f} / " + ("-" if r.get("agent_pss_mb") is None else f"{r['agent_pss_mb']:.1f}"),
            "-" if r.get("standalone_agent_peak_rss_mb") is None else f"{r['standalone_agent_peak_rss_mb']:.1f}",
            f"{r['startup_to_ready_s']:.2f}",
            r["realtime_20hz"],
        )
    return table


def realtime_table(result: dict) -> Table:
    rt = result["realtime"]
    table = Table(
        title=(
            f"realtime: agents at {rt['control_hz']:g} Hz, world at {rt['world_hz']:g} Hz, {rt['seconds']:g} s each; "
            f"largest N under {rt['missed_limit']:.0%} missed deadlines: {rt['largest_n_at_20hz_under_1pct_missed']}"
        ),
        caption=f"measurements at {rt.get('sense_hz') or rt['world_hz']:g} Hz; missed: control slots without a step "
        "of their own (the agents' REPORTs), of all agents' slots",
    )
    for header in ("N", "missed", "worst agent", "halts", "world late", "ready s", "step CPU us", "agent CPU us/step"):
        table.add_column(header, justify="right")
    for r in rt["runs"]:
        table.add_row(
            str(r["n"]),
            f"{r['missed_deadlines']} ({r['missed_share']:.2%})",
            f"{r['worst_agent_missed_share']:.1%}",
            str(r["halts"]),
            f"{r['world_missed_deadlines']} of {r['world_steps']}",
            f"{r['ready_s']:.2f}",
            f"{r['agent_step_cpu_us']:.0f}",
            f"{r['agent_process_cpu_per_step_us']:.0f}",
        )
    return table


def large_line(large: dict) -> str:
    v, p = large["vectorised"], large["per_agent"]
    return (
        f"reference at N = {large['n']} ({large['edges']} edges): vectorised {v['ticks_per_s']:.0f} steps/s "
        f"({v['ticks']} ticks, median of {len(v['runs'])}), per-agent {p['ticks_per_s']:.1f} steps/s ({p['ticks']} ticks)"
    )


def cpu_table(result: dict) -> Table:
    table = Table(
        title="where the time goes: lockstep-loop CPU per tick, ms (all threads / the loop's own thread)",
        caption="world and agent: CPU of one process per tick; all: every process of the run; "
        "share: all / (wall x CPUs)",
    )
    for header in ("N", "kind", "wall", "world", "agent (median)", "all", "share"):
        table.add_column(header, justify="right")
    for r in result["results"]:
        for kind in ("ceiling", "real"):
            c = r[kind]["cpu_per_tick"]
            table.add_row(
                str(r["n"]),
                kind,
                f"{c['wall_ms']:.2f}",
                f"{c['world_ms']:.2f} / {c['world_main_thread_ms']:.2f}",
                f"{c['agent_ms']:.2f} / {c['agent_main_thread_ms']:.2f}",
                f"{c['all_processes_ms']:.1f}",
                f"{c['machine_share']:.0%}",
            )
    return table


def ablation_table(ablation: dict) -> Table:
    table = Table(title="ablation: ticks/s (x bare; x the step it adds to), medians of paired ratios")
    table.add_column("step", justify="left")
    table.add_column("against", justify="left")
    for n in ablation["ns"]:
        table.add_column(f"N = {n}", justify="right")
    for row in ablation_rows(ablation):
        table.add_row(*row)
    return table


def profile_table(profile: dict) -> Table:
    table = Table(
        title=(
            f"agent {profile['agent']} of N={profile['n']}: main-thread CPU "
            f"{profile['main_thread_cpu_us_per_tick']:.0f} us/tick (cProfile, own time)"
        )
    )
    for header in ("function", "calls", "own us/tick", "cum us/tick"):
        table.add_column(header, justify="left" if header == "function" else "right")
    for row in profile["top_tottime"]:
        table.add_row(
            row["function"], str(row["calls"]), f"{row['tottime_us_per_tick']:.1f}", f"{row['cumtime_us_per_tick']:.1f}"
        )
    return table


# --------------------------------------------------------------------------------------
# Command line
