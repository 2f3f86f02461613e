"""``zflock.agent.forked``: the entry point the zygote calls in each agent it forks.

Its ``argv`` is one JSON object: the agent's options as the launcher parsed and checked them
(:func:`zflock.agent.cli.parse_agent_argv`, the parser of ``python -m zflock.agent``;
:mod:`zflock.agent.options`, the JSON). So a forked agent needs no command-line parser of
its own: typer and the validation library it loads would cost every agent about 14 MB of
private memory and a fifth of a second of CPU, which the zygote exists to save.
"""

from __future__ import annotations

from zflock.agent.runner import run_process
from zflock.agent.options import options_from_json


def main(argv: list[str]) -> int:
    return run_process(options_from_json(argv[0]))
