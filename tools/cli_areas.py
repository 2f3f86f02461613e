"""The ``zflock`` typer app: one app per area, composed here: the runs (tools/cli_runs.py),
``fault`` (tools/cli_fault.py), ``proxy`` (tools/cli_proxy.py), ``router`` (tools/router.py),
``world`` and ``posefeed`` (world/cli.py), ``agent`` (agent/cli.py), ``report``, ``export``,
``view`` (tools/report.py) and ``bench`` (tools/bench.py). :class:`Areas` imports and builds
an area's commands only when they are run or listed. :mod:`zflock.tools.cli` is the program.
Conventions (exit codes, run folders, checks, waits, signals): docs/cli.md.
"""

from __future__ import annotations

import importlib
import sys
from typing import Annotated

import typer
from typer.core import TyperGroup

from zflock.tools.cliargs import new_app

# command -> (module, its typer app, whether the app is the command itself: a group)
AREAS = {
    **{name: ("zflock.tools.cli_runs", "runs_app", False)
       for name in ("check", "scenarios", "run", "reference", "sweep", "secure")},
    "fault": ("zflock.tools.cli_fault", "fault_app", True),
    "proxy": ("zflock.tools.cli_proxy", "proxy_app", False),
    "router": ("zflock.tools.router", "router_app", False),
    "world": ("zflock.world.cli", "world_app", False),
    "posefeed": ("zflock.world.cli", "world_app", False),
    "agent": ("zflock.agent.cli", "agent_app", False),
    **{name: ("zflock.tools.report", "report_app", False) for name in ("report", "export", "view")},
    "bench": ("zflock.tools.cli_bench", "bench_app", False),
    "wheels": ("zflock.tools.wheels", "wheels_app", False),
    **{name: ("zflock.tools.estopctl", "estop_app", False) for name in ("stop", "resume")},
    "ps": ("zflock.tools.ps", "ps_app", False),
}


class Areas(TyperGroup):
    """The top-level group: an area's module is imported when one of its commands is needed."""

    def list_commands(self, ctx):
        return sorted(AREAS)

    def get_command(self, ctx, name):
        if name not in AREAS:
            return None
        module, attr, is_group = AREAS[name]
        command = typer.main.get_command(getattr(importlib.import_module(module), attr))
        if is_group:
            command.name = name
            return command
        return command.commands[name] if hasattr(command, "commands") else command


def _version(value: bool) -> None:
    if value:
        from importlib import metadata

        typer.echo(f"zflock {metadata.version('zflock')}")
        raise typer.Exit(0)


app = new_app(help="Distributed formation control over Zenoh.", cls=Areas, no_args_is_help=True)


@app.callback()
def _root(version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                                help="print the version and exit")] = False) -> None:
    """Distributed formation control over Zenoh (docs/cli.md: exit codes, run folders, signals)."""
