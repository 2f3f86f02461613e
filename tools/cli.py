"""``zflock``: the command line. Thin: every command calls a library function."""

from __future__ import annotations

import signal
import sys
from contextlib import contextmanager
from dataclasses import fields
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from tools.bench import bench
from tools.report import report_app, report_or_exit, summary
from world.scenario import Scenario, ScenarioError, builtin_names, load_scenario

DEFAULT_SCENARIO = "paper-flocking"

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Distributed formation control over Zenoh.")
app.add_typer(report_app)  # report, export, view
console = Console(highlight=False)

ScenarioArg = Annotated[
    str, typer.Argument(help=f"built-in scenario ({', '.join(builtin_names())}) or a TOML file")
]
OutOpt = Annotated[Optional[Path], typer.Option("--out", "-o", help="run folder (default runs/<name>-<seed>)")]
SeedOpt = Annotated[Optional[int], typer.Option("--seed", help="override the scenario's seed")]
ReportOpt = Annotated[bool, typer.Option("--report", help="draw the run's figures at the end (zflock report)")]


def _load(source: str, seed: int | None) -> Scenario:
    try:
        scenario = load_scenario(source)
    except ScenarioError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    for warning in scenario.warnings:
        typer.echo(f"warning: {warning}", err=True)
    return scenario if seed is None else scenario.with_seed(seed)


def _out(out: Path | None, scenario: Scenario, suffix: str = "") -> Path:
    return out or Path("runs") / f"{scenario.name}-seed{scenario.seed}{suffix}"


@app.command()
def check(scenario: ScenarioArg = DEFAULT_SCENARIO) -> None:
    """Validate a scenario without running it and print what was found."""
    s = _load(scenario, None)
    table = Table(show_header=False, box=None)
    table.add_row("scenario", f"{s.name} ({s.source})")
    table.add_row("law / clock", f"{s.law} / {s.clock}")
    table.add_row("agents n", str(s.n))
    table.add_row("edges a", f"{s.a} (2n - 3 = {2 * s.n - 3})")
    table.add_row("rank R(p*)", f"{s.rigidity_rank} (2n - 3 = {2 * s.n - 3}): infinitesimally rigid")
    if s.law == "flocking":
        table.add_row("knows v0", ", ".join(map(str, s.pinned)))
        cond = "holds" if s.gains.alpha[0] > s.gamma0 else "FAILS"
        table.add_row("gamma0 = sup|dv0/dt|", f"{s.gamma0:.6g} m/s^2 vs alpha = {s.gains.alpha[0]:g}: alpha > gamma0 {cond}")
    else:
        _target_rows(table, s)
    table.add_row("observer", f"{s.observer} (compass {'on' if s.compass else 'off'}), theta_d rate: {s.theta_d_rate}")
    table.add_row("dt / duration", f"{s.dt:g} s / {s.duration:g} s ({s.ticks} ticks)")
    r = s.realtime
    table.add_row("realtime rates", f"agents {r.control_hz:g} Hz, world {r.world_hz:g} Hz, watchdog {r.watchdog_s:g} s")
    console.print(table)
    console.print("ok" + (f" with {len(s.warnings)} warning(s)" if s.warnings else ""))


def _target_rows(table: Table, s: Scenario) -> None:
    alpha1, alpha2 = s.gains.alpha
    model = ", ".join(f"{f.name} = {getattr(s.target, f.name):g}" for f in fields(s.target))
    table.add_row("leader (measures the target)", f"agent {s.leader}; sends its {s.leader_estimates} v_T, e_T")
    table.add_row("target model", f"{s.target_model} ({model})")
    table.add_row("p*_leader in conv(p*_followers)", f"strictly inside, {s.leader_hull_depth():.4g} m from the boundary")
    cond = "holds" if alpha1 > s.gamma_t1 else "FAILS"
    table.add_row("gamma_T1 = sup|p_T''|", f"{s.gamma_t1:.6g} m/s^2 vs alpha1 = {alpha1:g}: alpha1 > gamma_T1 {cond}")
    bound = s.gamma_t2_bound()
    if bound is None:
        table.add_row("bound on sup|de_T/dt|", f"none with w_max alone: alpha2 = {alpha2:g} not verified")
    else:
        cond = "holds" if alpha2 > bound else "NOT GUARANTEED"
        table.add_row("bound on sup|de_T/dt|", f"{bound:.4g} m/s vs alpha2 = {alpha2:g}: alpha2 > bound {cond}")


def _progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} ticks"),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        console=console,
        transient=True,
    )


ClockOpt = Annotated[Optional[str], typer.Option("--clock", help="lockstep | realtime (default: the scenario's)")]


@app.command()
def run(
    scenario: ScenarioArg = DEFAULT_SCENARIO,
    out: OutOpt = None,
    seed: SeedOpt = None,
    clock: ClockOpt = None,
    tracker: Annotated[bool, typer.Option("--tracker", help="world in tracker mode, fed by the pose-feed simulator")] = False,
    hosts: Annotated[Optional[Path], typer.Option("--hosts", help="spread the processes over hosts (HOSTS.toml)")] = None,
    print_only: Annotated[bool, typer.Option("--print", help="with --hosts: print each host's commands, run nothing")] = False,
    report: ReportOpt = False,
    live: Annotated[bool, typer.Option("--live", help="show live errors, tick rate and process health")] = False,
) -> None:
    """Run a scenario as separate processes (one world, one per agent) over Zenoh on loopback.

    With --hosts the processes go to the hosts of the file: network namespaces on this
    machine (as root), or, with --print, the commands to run on real machines.
    """
    from tools.launcher import launch_run

    s = _load(scenario, seed)
    if clock is not None:
        try:
            s = s.with_clock(clock)
        except ScenarioError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2)
    folder = _out(out, s)
    if hosts is not None:
        if tracker:
            typer.echo("error: --tracker runs on this host only (not with --hosts)", err=True)
            raise typer.Exit(2)
        _run_on_hosts(s, scenario, folder, hosts, print_only)
        return
    signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    with _status_display(s, live) as on_status:
        result = launch_run(s, scenario, folder, on_status=on_status, tracker=tracker)
    if not result.ok:
        typer.echo(f"error: run failed: {result.failure}", err=True)
        typer.echo(f"logs: {folder / 'logs'}", err=True)
        raise typer.Exit(1)
    console.print(summary(result.metrics, folder))
    if report:
        report_or_exit(folder, show_summary=False)


@contextmanager
def _status_display(s: Scenario, live: bool):
    """The ``on_status`` callback of a run: the live panel, or a progress bar."""
    if live:
        from tools.live import live_view

        with live_view(console, f"zflock run {s.name} ({s.n} agents + world)") as on_status:
            yield on_status
        return
    with _progress() as progress:
        task = progress.add_task(f"{s.name} ({s.n} agents + world)", total=s.ticks, info="starting")

        def on_status(status: dict) -> None:
            info = (
                f"t={status['t']:.1f}s  max|e|={status['max_distance_error_m'] * 1000:.1f}mm  "
                f"{status['ticks_per_s']:.0f} ticks/s"
            )
            progress.update(task, completed=status["tick"] + 1, info=info)

        yield on_status


@app.command()
def reference(
    scenario: ScenarioArg = DEFAULT_SCENARIO,
    out: OutOpt = None,
    seed: SeedOpt = None,
    report: ReportOpt = False,
) -> None:
    """Run a scenario in this one process with the same agent and world functions, no Zenoh."""
    from tools.reference import run_reference

    s = _load(scenario, seed)
    folder = _out(out, s, "-reference")
    with _progress() as progress:
        task = progress.add_task(f"{s.name} (reference)", total=s.ticks, info="")
        metrics, _ = run_reference(s, folder, progress=lambda tick, total: progress.update(task, completed=tick))
    console.print(summary(metrics, folder))
    if report:
        report_or_exit(folder, show_summary=False)


@app.command("scenarios")
def list_scenarios() -> None:
    """List the built-in scenarios."""
    for name in builtin_names():
        console.print(name)


def _run_on_hosts(s: Scenario, source: str, folder: Path, hosts_file: Path, print_only: bool) -> None:
    from tools.hosts import HostsError, launch_hosts, load_hosts, print_commands
    from tools.launcher import new_run_id

    try:
        plan = load_hosts(hosts_file)
        plan.check_agents(s.n)
    except HostsError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    if print_only:
        typer.echo(print_commands(plan, source, new_run_id(), s), nl=False)
        return
    signal.signal(signal.SIGTERM, _sigterm_as_interrupt)
    with console.status(f"{s.name}: {s.n} agents + world + router on {len(plan.hosts)} hosts (network namespaces)"):
        result = launch_hosts(s, source, folder, plan)
    if not result.ok:
        typer.echo(f"error: run failed: {result.failure}", err=True)
        typer.echo(f"logs: {folder / 'logs'}", err=True)
        raise typer.Exit(1)
    console.print(summary(result.metrics, folder))


PASS_THROUGH = {"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []}


@app.command(context_settings=PASS_THROUGH)
def router(ctx: typer.Context) -> None:
    """A Zenoh router: --listen tcp/HOST:PORT [--config deploy/router.json5] (--help for all)."""
    from tools.router import main as router_main

    raise typer.Exit(router_main(ctx.args))


@app.command(context_settings=PASS_THROUGH)
def world(ctx: typer.Context) -> None:
    """The world of a run: SCENARIO --listen ENDPOINT [--clock realtime] [--tracker] (--help for all)."""
    from world.__main__ import main as world_main

    args = ctx.args
    if args and not args[0].startswith("-"):
        args = ["--scenario", *args]
    raise typer.Exit(world_main(args))


@app.command(context_settings=PASS_THROUGH)
def agent(ctx: typer.Context) -> None:
    """One agent: --id I --connect tcp/ROUTER:PORT; fetches its config from the world (--help for all)."""
    from agent.__main__ import main as agent_main

    raise typer.Exit(agent_main(ctx.args))


@app.command(context_settings=PASS_THROUGH)
def posefeed(ctx: typer.Context) -> None:
    """The pose-feed simulator for tracker mode: --scenario S --run-id R --connect E (--help for all)."""
    from world.tracker import main as feed_main

    raise typer.Exit(feed_main(ctx.args))


@app.command()
def secure(
    directory: Annotated[Path, typer.Argument(help="where certificates and json5 files go")],
    agents: Annotated[int, typer.Option("--agents", help="number of agents")] = 5,
    address: Annotated[list[str], typer.Option("--address", help="router address (repeatable)")] = ["127.0.0.1"],
    port: Annotated[int, typer.Option("--port")] = 7447,
) -> None:
    """Write a CA, one certificate per process and the TLS + ACL json5 files (needs openssl)."""
    from tools.secure import SecureError, write_secure_setup

    try:
        files = write_secure_setup(directory, agents, address, port)
    except SecureError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1)
    for name, path in files.items():
        console.print(f"{name}: {path}")


app.command("bench")(bench)


def _sigterm_as_interrupt(signum, frame):
    raise KeyboardInterrupt


def main() -> None:
    app()


if __name__ == "__main__":
    sys.exit(main())
