"""``zflock``: the command line. Thin: every command calls a library function.

The commands are composed in :mod:`zflock.tools.cli_areas` (``app``), whose typer and click
this module imports only when a command other than ``zflock agent`` runs: that one is an
agent process (what the systemd unit of deploy/ runs), handled as ``python -m zflock.agent``
is, so that its process carries no more than that one does (agent.options).
Conventions (exit codes, run folders, checks, waits, signals): docs/cli.md.
"""

from __future__ import annotations

import importlib
import sys


def __getattr__(name: str):
    if name == "app":
        return importlib.import_module("zflock.tools.cli_areas").app
    # the runs area's console and summaries, for importers of this module's former contents
    if name in ("console", "_liveness_summary", "_fault_summary"):
        return getattr(importlib.import_module("zflock.tools.cli_runs"), name)
    raise AttributeError(name)


def main() -> None:
    argv = sys.argv[1:]
    if argv[:1] == ["agent"]:
        from zflock.agent.__main__ import main as agent_main

        sys.exit(agent_main(argv[1:], "zflock agent"))
    from zflock.tools.cli_areas import app
    from zflock.tools.cliargs import run_app

    sys.exit(run_app(app, argv, "zflock"))


if __name__ == "__main__":
    main()
