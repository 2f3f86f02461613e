"""An agent process's checked options as JSON, both ways, and the hand-over of a parsed
command line to a parser-free agent process.

The options are parsed and checked once, by typer (:func:`zflock.agent.cli.agent_options`),
and then cross to a process that imports no parser: an agent the zygote forks gets them as
its one argument (:mod:`zflock.agent.forked`), and ``zflock agent ...`` / ``python -m
zflock.agent ...`` start themselves over (``exec``: the same PID, so systemd's and the
launcher's process stays the agent; the same command line, so ``ps`` shows what was typed)
with the options in the environment variable :data:`CHECKED_OPTIONS`. There they run at
once: the agent's image holds none of typer, click or their imports (about 6 MB of
resident memory). Nothing runs before the exec but the parse and its checks, so a bad
option is still one line and exit 2 before anything starts.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from types import SimpleNamespace

from zflock.agent.config import BodyConfig
from zflock.agent.lifecycle import peak_rss_kb

CHECKED_OPTIONS = "ZFLOCK_AGENT_CHECKED_OPTIONS"


class OptionsError(ValueError):
    """Checked options that do not belong to this process; one line."""


def options_json(options: SimpleNamespace) -> str:
    """The checked options as one JSON text."""
    return json.dumps(vars(options) | {"body_config": dataclasses.asdict(options.body_config)})


def options_from_json(text: str) -> SimpleNamespace:
    """The checked options of :func:`options_json`, with their dataclasses rebuilt."""
    options = json.loads(text)
    body = options["body_config"]
    wiring = body.pop("gpio")
    if wiring is not None:
        from zflock.agent.gpio import MotorWiring

        wiring = MotorWiring(**wiring | {"left": tuple(wiring["left"]), "right": tuple(wiring["right"])})
    options["body_config"] = BodyConfig(**body | {"connect": tuple(body["connect"]), "gpio": wiring})
    return SimpleNamespace(**options)


def exec_checked(options: SimpleNamespace) -> None:
    """Start this process over (exec: the same PID) with the command line it was started
    with, ``sys.orig_argv`` (interpreter options and wrappers such as a profiler included),
    and ``options`` in :data:`CHECKED_OPTIONS`; returns only when that fails (OSError)."""
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    # the parse's own peak, which the agent reports: after the exec nothing else keeps it
    # (getrusage's peak would also count the image this process was forked from)
    options = SimpleNamespace(**vars(options) | {"parse_peak_kb": peak_rss_kb()})
    handed = json.dumps({"argv": sys.orig_argv[1:], "options": options_json(options)})
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], os.environ | {CHECKED_OPTIONS: handed})


def take_checked() -> SimpleNamespace | None:
    """The options :func:`exec_checked` handed to this process, removed from the environment
    (no child inherits them); None when there are none. OptionsError when they were checked
    for another command line (a variable left over in the environment)."""
    text = os.environ.pop(CHECKED_OPTIONS, None)
    if text is None:
        return None
    handed = json.loads(text)
    if handed["argv"] != sys.orig_argv[1:]:
        raise OptionsError(f"{CHECKED_OPTIONS} holds the options of another command line "
                           f"({' '.join(handed['argv'])!r}): unset it")
    return options_from_json(handed["options"])
