"""An agent's checked options, as JSON both ways, and the hand-over of a parsed command line
to the agent process: the same PID and command line, no parser in the agent's image."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import pytest

from tests.support import tcp_sockets, with_ctrl_c
from zflock.agent.config import BodyConfig
from zflock.agent.gpio import MotorWiring
from zflock.agent.options import CHECKED_OPTIONS, options_from_json, options_json
from zflock.tools.launcher import free_port

PARSERS = ("typer", "click", "rich", "shellingham")


def test_options_cross_as_json_with_their_dataclasses_rebuilt():
    wiring = MotorWiring("h_bridge", (17, 18), (22, 23), 20.0, 0.15, 1000.0)
    options = SimpleNamespace(config=None, id=3, connect=["tls/127.0.0.1:7447"], parse_peak_kb=None,
                              body_config=BodyConfig(kind="gpio", connect=("tcp/127.0.0.1:7447",), gpio=wiring))
    again = options_from_json(options_json(options))
    assert again == options and isinstance(again.body_config.gpio, MotorWiring)
    assert again.body_config.gpio.left == (17, 18) and again.body_config.connect == ("tcp/127.0.0.1:7447",)


def images(stderr: str) -> list[set[str]]:
    """The modules each interpreter image of one process imported, from ``-X importtime``."""
    found = []
    for line in stderr.splitlines():
        if "imported package" in line:
            found.append(set())
        elif line.startswith("import time:"):
            found[-1].add(line.rsplit("|", 1)[1].strip())
    return found


@pytest.mark.processes
@pytest.mark.parametrize("entry", [["-m", "zflock.agent"], ["-m", "zflock.tools.cli", "agent"]])
def test_the_parsed_command_line_starts_over_as_the_agent_with_no_parser(entry):
    # nobody listens on the port: the agent gives up after its --wait, with its one line
    port = free_port()
    proc = subprocess.run([sys.executable, "-X", "importtime", *entry, "--id", "1", "--connect",
                           f"tcp/127.0.0.1:{port}", "--mode", "client", "--wait", "1"],
                          capture_output=True, text=True, timeout=60)
    parse, agent = images(proc.stderr)  # one process, two images: the exec kept the interpreter options
    assert {"typer", "zflock.agent.cli"} <= parse and "zenoh" not in parse and "zflock.agent.runner" not in parse
    assert {"zenoh", "zflock.agent.runner"} <= agent and not agent & set(PARSERS) and "zflock.agent.cli" not in agent
    assert "importlib.metadata" in parse and "importlib.metadata" not in agent  # the version, looked up once
    said = [ln for ln in proc.stderr.splitlines() if not ln.startswith("import time:")]
    assert proc.returncode == 2
    assert said == [f"agent 1: cannot reach tcp/127.0.0.1:{port} within 1 s (is the router or world running there?)"]


@pytest.mark.processes
def test_options_checked_for_another_command_line_are_refused_in_one_line():
    stale = json.dumps({"argv": ["-m", "zflock.agent", "--id", "2"], "options": "{}"})
    proc = subprocess.run([sys.executable, "-m", "zflock.agent", "--id", "1"], capture_output=True, text=True,
                          timeout=60, env=os.environ | {CHECKED_OPTIONS: stale})
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr == (f"error: agent: {CHECKED_OPTIONS} holds the options of another command line "
                           "('-m zflock.agent --id 2'): unset it\n")


@pytest.mark.processes
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_the_agent_keeps_the_pid_it_was_started_with_and_ends_on_signals_as_before(sig):
    port = free_port()
    proc = subprocess.Popen(with_ctrl_c([sys.executable, "-m", "zflock.tools.cli", "agent", "--id", "1",
                                         "--listen", f"tcp/127.0.0.1:{port}", "--wait", "60"]),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # the agent's own session listens in the process started here: the exec kept its PID
        deadline = time.monotonic() + 60.0
        while port not in tcp_sockets(proc.pid)["listen"]:
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.05)
        proc.send_signal(sig)
        assert proc.wait(30) == 128 + sig
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
