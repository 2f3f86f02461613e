"""A Zenoh router for a run spread over machines: a zenoh-python session in router mode.

``python -m zflock.tools.router --listen tcp/0.0.0.0:7447`` (or ``zflock router``) opens the router,
prints one line ``zflock router: listening on <endpoints>`` once its endpoints are bound (the
proof a launcher waits for), and runs until SIGTERM or Ctrl-C. Start it from a json5 preset
with ``--config`` (deploy/router.json5, or deploy/router-tls-acl.json5 for TLS + access
control).
"""

from __future__ import annotations

import json
import signal
import sys
from typing import Annotated, Optional

import typer

from zflock.tools.cliargs import ConnectOpt, ListenOpt, ParentPidOpt, check_readable_file, new_app, run_app

READY_LINE = "zflock router: listening on"


def run_router(conf) -> None:
    """Run a router of Zenoh config ``conf`` until a signal ends the process (SystemExit
    from end_on_signals)."""
    import zenoh

    with zenoh.open(conf):
        endpoints = json.loads(conf.get_json("listen/endpoints"))
        print(f"{READY_LINE} {' '.join(endpoints)}", flush=True)
        while True:
            signal.pause()


router_app = new_app()


@router_app.command("router")
def router_command(
    listen: ListenOpt = None,
    connect: ConnectOpt = None,
    config: Annotated[Optional[str], typer.Option(
        "--config", metavar="FILE", callback=check_readable_file,
        help="Zenoh json5 preset to start from (deploy/router.json5, deploy/router-tls-acl.json5)")] = None,
    parent_pid: ParentPidOpt = None,
) -> int:
    """A Zenoh router for a run spread over machines: --listen tcp/HOST:PORT [--config PRESET];
    runs until SIGTERM or Ctrl-C."""
    import zenoh

    from zflock.agent.lifecycle import die_with_parent, end_on_signals
    from zflock.agent.transport import zenoh_config, zenoh_error_line

    try:
        # a router forwards for every link of a run, on a base station that may have cores to spare
        conf = zenoh_config("router", listen=listen or None, connect=connect or None, config_file=config,
                            runtime=None)
    except zenoh.ZError as exc:
        print(f"error: --config {config}: not a Zenoh config: {zenoh_error_line(exc)}", file=sys.stderr)
        return 2
    end_on_signals()
    die_with_parent(parent_pid)
    try:
        run_router(conf)
    except SystemExit:
        return 0
    except zenoh.ZError as exc:
        print(f"router: zenoh: {zenoh_error_line(exc)}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m zflock.tools.router``: the exit code."""
    return run_app(router_app, argv, "python -m zflock.tools.router", "router")


if __name__ == "__main__":
    sys.exit(main())
