"""An agent process's checked options as JSON, both ways, and the hand-over of a parsed
command line to a parser-free agent process.

The options are parsed and checked once, by typer (:func:`zflock.agent.cli.agent_options`),
and then cross to a process that imports no parser: an agent the zygote forks gets them as
its one argument (:mod:`zflock.agent.forked`), and ``zflock agent ...`` / ``python -m
zflock.agent ...`` replace themselves (``exec``: the same PID, so systemd's and the
launcher's process stays the agent) by ``python -m zflock.agent WORDS`` with the options in
the environment variable :data:`CHECKED_OPTIONS`. That process runs the agent at once: its
image holds none of typer, click or their imports (about 6 MB of resident memory), and
``ps`` still shows the words it was started with.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from types import SimpleNamespace

from zflock.agent.config import BodyConfig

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


def exec_checked(options: SimpleNamespace, words: list[str]) -> None:
    """Replace this process by ``python -m zflock.agent WORDS`` running ``options``; returns
    only when the interpreter cannot be started (OSError)."""
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    env = os.environ | {CHECKED_OPTIONS: json.dumps({"words": words, "options": options_json(options)})}
    os.execve(sys.executable, [sys.executable, "-m", "zflock.agent", *words], env)


def take_checked(words: list[str]) -> SimpleNamespace | None:
    """The options handed over by :func:`exec_checked` to this process, started with
    ``words``, removed from the environment (no child inherits them); None when there are
    none. OptionsError when they were checked for other words (a stale variable)."""
    text = os.environ.pop(CHECKED_OPTIONS, None)
    if text is None:
        return None
    handed = json.loads(text)
    if handed["words"] != words:
        raise OptionsError(f"{CHECKED_OPTIONS} holds the options of another command line "
                           f"({' '.join(handed['words'])!r}): unset it")
    return options_from_json(handed["options"])
