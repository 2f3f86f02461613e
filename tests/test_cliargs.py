"""The shared command-line parts: locator syntax, the checks, one style of help."""

from __future__ import annotations

import os
import subprocess
import sys
from importlib import metadata

import pytest
import typer
from typer.testing import CliRunner

from zflock.tools.cli_areas import AREAS, app
from zflock.tools.cliargs import check_serial, locator_problem


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "udp/[::1]:0", "tls/robot-3.local:7447",
                                      "quic/10.0.0.1:7447?prio=1", "unixsock-stream//tmp/z.sock", "serial//dev/ttyACM0"])
def test_zenoh_locators_pass(endpoint):
    assert locator_problem(endpoint) is None


@pytest.mark.parametrize("endpoint, problem", [
    ("nonsense", "expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447"),
    ("tcp/", "expected PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447"),
    ("bluetooth/robot:1", "unknown protocol 'bluetooth' (one of tcp, udp, tls, quic, ws, unixsock-stream, "
                          "unixpipe, serial, vsock)"),
    ("tcp/127.0.0.1", "expected tcp/HOST:PORT"),
    ("udp/127.0.0.1:70000", "port 70000 is above 65535"),
])
def test_bad_locators_say_what_is_wrong(endpoint, problem):
    assert locator_problem(endpoint) == problem


def test_a_serial_device_is_a_character_device(tmp_path):
    assert check_serial("/dev/null") == "/dev/null"
    (tmp_path / "f").write_text("")
    with pytest.raises(typer.BadParameter, match="not a serial"):
        check_serial(str(tmp_path / "f"))
    with pytest.raises(typer.BadParameter, match="No such file or directory"):
        check_serial(str(tmp_path / "none"))


runner = CliRunner()


def test_dash_h_and_plain_help_everywhere():
    """-h on every command; help renders as written: [faults] stays, no <bool> on flags,
    the choices of enumerated options listed, no raw numpydoc."""
    for name in AREAS:
        result = runner.invoke(app, [name, "-h"])
        assert result.exit_code == 0 and "Usage:" in result.output, (name, result.output)
        assert "<bool>" not in result.output and "Parameters\n" not in result.output, name
    assert "([faults] table)" in runner.invoke(app, ["run", "-h"]).output
    for command, choices in [("run", "<lockstep|realtime>"), ("agent", "<sim|diffdrive|ros2|gpio>"), ("world", "<peer|client|router>"),
                             ("proxy", "<both|up|down>"), ("view", "<client|peer>")]:
        assert choices in runner.invoke(app, [command, "-h"]).output, command
    for sub in ("set", "clear", "show"):
        assert runner.invoke(app, ["fault", sub, "-h"]).exit_code == 0


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output == f"zflock {metadata.version('zflock')}\n"


@pytest.mark.processes
@pytest.mark.parametrize("module", ["zflock.agent", "zflock.world", "zflock.world.tracker", "zflock.tools.router"])
def test_the_process_entry_points_take_dash_h(module):
    proc = subprocess.run([sys.executable, "-m", module, "-h"], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "COLUMNS": "100"})
    assert proc.returncode == 0 and proc.stdout.startswith(f"Usage: python -m {module} [OPTIONS]"), proc.stderr
