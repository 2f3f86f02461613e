"""``python -m zflock.agent`` (and ``zflock agent``): one agent process, what ``zflock run``
starts once per agent and the systemd unit of deploy/ starts on a robot.

Light on purpose: the parse (agent.cli) imports neither Zenoh nor the agent's loops, and the
process that runs the agent (agent.runner, after the exec of agent.options) imports no
parser, so the peak memory of the process is the agent's own.
"""

from __future__ import annotations

import sys

from zflock.agent.options import OptionsError, take_checked


def main(argv: list[str] | None = None, prog: str = "python -m zflock.agent") -> int:
    """Parse ``argv`` (``zflock agent --help`` lists the options), check them, and start this
    process over with them checked (agent.options: the same PID, no parser in its memory),
    where they run: the exit code."""
    try:
        checked = take_checked()
    except OptionsError as exc:
        print(f"error: agent: {exc}", file=sys.stderr)
        return 2
    if checked is not None:
        from zflock.agent.runner import run_process

        return run_process(checked)
    from zflock.agent.cli import agent_app
    from zflock.tools.cliargs import run_app

    return run_app(agent_app, argv, prog, "agent")


if __name__ == "__main__":
    sys.exit(main())
