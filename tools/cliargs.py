"""The command line's shared parts: one typer style, one-line errors, the checks made before
anything starts, and one way to end on a signal.

Every command of zflock (and every ``python -m`` process entry point) is a typer app made by
:func:`new_app` and run by :func:`run_app`: ``-h``/``--help`` everywhere, plain help text
(no markup: ``[faults]`` stays ``[faults]``), and every user mistake one line ``error: ...``
with exit code 2. The checks here are typer callbacks: they run while the arguments are
parsed, so a bad value ends the command before a file is written or a process started.
This module stays light (typer only): the agent's entry point imports it.
"""

from __future__ import annotations

import os
import re
import signal
import stat
import sys
from typing import Annotated, Literal, Optional

import typer

CONTEXT = {"help_option_names": ["-h", "--help"]}
USAGE_EXIT = 2
# Zenoh's locator protocols (zenoh 1.x); those of the IP family take HOST:PORT
IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
_HOST_PORT = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})$")


class ArgError(typer.BadParameter):
    """A bad argument found after parsing (a file's content, a folder's state): a usage
    error (exit 2) whose message is the whole line."""

    def format_message(self) -> str:
        return self.message


def new_app(help: str | None = None, **kwargs) -> typer.Typer:
    """A typer app in the house style (``-h``, plain help, no completion, no pretty tracebacks)."""
    return typer.Typer(help=help, context_settings=CONTEXT, rich_markup_mode=None, add_completion=False,
                       pretty_exceptions_enable=False, **kwargs)


def run_app(app: typer.Typer, argv: list[str] | None, prog: str, command_name: str | None = None) -> int:
    """Run ``app`` (its command ``command_name``: a process entry point) on ``argv`` and
    return its exit code; a usage error or :class:`ArgError` is one line on stderr, exit 2."""
    command = typer.main.get_command(app)
    if command_name is not None and command.name != command_name:
        command = command.commands[command_name]
        # run alone, the command has no parent context to inherit -h from
        command.context_settings = CONTEXT | command.context_settings
    try:
        code = command.main(args=argv, prog_name=prog, standalone_mode=False)
    except typer.Exit as exc:
        return exc.exit_code
    except typer.TyperException as exc:  # click's usage errors: bad option, bad value, missing
        print(f"error: {exc.format_message()}", file=sys.stderr)
        return getattr(exc, "exit_code", USAGE_EXIT)
    except typer.Abort:  # Ctrl-C at a prompt
        return 128 + signal.SIGINT
    return code if isinstance(code, int) else 0


def interrupt_on_sigterm() -> None:
    """Let SIGTERM end a long-running command as Ctrl-C does (KeyboardInterrupt): the same
    clean-up, the same last words."""

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)


# --------------------------------------------------------------------------------------
# Checks (typer callbacks: the value, or typer.BadParameter naming the value)


def locator_problem(endpoint: str) -> str | None:
    """Why ``endpoint`` is not a Zenoh locator (``tcp/127.0.0.1:7447``), or None."""
    proto, sep, address = endpoint.partition("/")
    if not sep or not address:
        return "expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447"
    if proto in OTHER_PROTOCOLS:
        return None
    if proto not in IP_PROTOCOLS:
        return f"unknown protocol {proto!r} (one of {', '.join(IP_PROTOCOLS + OTHER_PROTOCOLS)})"
    match = _HOST_PORT.match(address.split("?")[0].split("#")[0])
    if match is None:
        return f"expected {proto}/HOST:PORT"
    if int(match.group(2)) > 65535:
        return f"port {match.group(2)} is above 65535"
    return None


def check_endpoints(value: Optional[list[str]]) -> Optional[list[str]]:
    for endpoint in value or []:
        problem = locator_problem(endpoint)
        if problem is not None:
            raise typer.BadParameter(f"{endpoint!r}: {problem}")
    return value


def check_endpoint(value: Optional[str]) -> Optional[str]:
    if value is not None:
        check_endpoints([value])
    return value


def check_seed(value: Optional[int]) -> Optional[int]:
    if value is not None and not 0 <= value < 2**63:
        raise typer.BadParameter(f"{value}: a seed is a non-negative integer")
    return value


def check_agent_id(value: Optional[int]) -> Optional[int]:
    if value is not None and value < 1:
        raise typer.BadParameter(f"{value}: agent ids start at 1")
    return value


def check_positive(value: Optional[float]) -> Optional[float]:
    if value is not None and not value > 0:
        raise typer.BadParameter(f"{value:g}: must be positive")
    return value


def check_serial(value: Optional[str]) -> Optional[str]:
    """A serial device: it exists, is a character device (a UART, a USB adapter, a pty) and
    can be opened for writing."""
    if value is None:
        return value
    try:
        mode = os.stat(value).st_mode
    except OSError as exc:
        raise typer.BadParameter(f"{value}: {exc.strerror}") from None
    if not stat.S_ISCHR(mode):
        raise typer.BadParameter(f"{value}: not a serial (character) device")
    if not os.access(value, os.W_OK):
        raise typer.BadParameter(f"{value}: not writable by this user (the dialout group?)")
    return value


def check_readable_file(value):
    """An input file (a path or a str): it exists, is a file and can be read."""
    if value is None:
        return value
    path = os.fspath(value)
    if not os.path.exists(path):
        raise typer.BadParameter(f"{path}: no such file")
    if not os.path.isfile(path):
        raise typer.BadParameter(f"{path}: not a file")
    if not os.access(path, os.R_OK):
        raise typer.BadParameter(f"{path}: not readable")
    return value


def check_existing_folder(value):
    """An input folder (a run folder to read): it exists and is a folder."""
    if value is not None and not os.path.isdir(value):
        raise typer.BadParameter(f"{os.fspath(value)}: {'not a folder' if os.path.exists(value) else 'no such folder'}")
    return value


# --------------------------------------------------------------------------------------
# The Zenoh options every process takes (zflock.agent.transport.zenoh_config builds from them)

ConnectOpt = Annotated[Optional[list[str]], typer.Option(
    "--connect", metavar="ENDPOINT", callback=check_endpoints, help="Zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447")]
ListenOpt = Annotated[Optional[list[str]], typer.Option(
    "--listen", metavar="ENDPOINT", callback=check_endpoints, help="Zenoh endpoint to listen on (repeatable)")]
ZenohConfigOpt = Annotated[Optional[str], typer.Option(
    "--zenoh-config", metavar="FILE", callback=check_readable_file, help="Zenoh json5 config file to start from")]
NoGossipOpt = Annotated[bool, typer.Option(
    "--no-gossip", help="link only to the --connect endpoints and to who connects (no gossip scouting)")]
ReliableLinksOpt = Annotated[bool, typer.Option(
    "--reliable-links", help="lockstep: every link of the run is TCP or TLS with reliable publishers "
                             "(as zflock run links it): repeat nothing while waiting")]
PeerClientModeOpt = Annotated[Optional[Literal["peer", "client"]], typer.Option(
    "--mode", help="Zenoh mode (default: the config file's, else peer)")]
ParentPidOpt = Annotated[Optional[int], typer.Option("--parent-pid", metavar="PID", help="exit when this process dies")]
