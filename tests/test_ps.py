"""``zflock ps``: the processes of two concurrent runs, seen from their Zenoh networks."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from typer.testing import CliRunner

from tests.support import children_of, role_of
from zflock.agent.wire import WIRE_VERSION
from zflock.agent.status import zflock_version
from zflock.tools.cli import app
from zflock.tools.ps import survey_endpoints

pytestmark = pytest.mark.processes

ZFLOCK = str(Path(sys.executable).parent / "zflock")


def _start_run(tmp_path: Path, name: str) -> subprocess.Popen:
    long = tmp_path / "long.toml"
    long.write_text(Path("tests/short.toml").read_text().replace("duration = 2.0", "duration = 60.0"))
    return subprocess.Popen([ZFLOCK, "run", str(long), "--out", str(tmp_path / name)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def _expected(launcher: subprocess.Popen) -> set[tuple[str, int]]:
    """(role, pid) of the world and the agents a launcher started (its zygote not)."""
    return {(role_of(pid), pid) for pid in children_of(launcher.pid) if role_of(pid) not in (None, "zygote")}


def test_ps_lists_exactly_the_processes_of_two_concurrent_runs(tmp_path):
    runs = {name: _start_run(tmp_path, name) for name in ("one", "two")}
    try:
        deadline = time.monotonic() + 120
        while True:  # until both runs go: every process up and each world's tick known
            assert all(p.poll() is None for p in runs.values()), [p.communicate()[1] for p in runs.values()]
            infos = {n: tmp_path / n / "connect.json" for n in runs}
            if all(f.exists() for f in infos.values()):
                infos = {n: json.loads(f.read_text()) for n, f in infos.items()}
                try:
                    rows = survey_endpoints([infos[n]["connect"][0] for n in runs])
                except zenoh.ZError:  # connect.json is written before the world listens
                    rows = []
                if len(rows) == 12 and all(r["tick"] is not None for r in rows):
                    break
            assert time.monotonic() < deadline, "the runs did not go"
            time.sleep(0.2)
        for name, launcher in runs.items():
            mine = [r for r in rows if r["run_id"] == infos[name]["run_id"]]
            assert {(r["role"], r["pid"]) for r in mine} == _expected(launcher)
            assert [r["role"] for r in mine] == ["world"] + [f"agent {i}" for i in range(1, 6)]
            for r in mine:
                assert (r["version"], r["clock"], r["state"], r["wire"]) == (zflock_version(), "lockstep", "alive", WIRE_VERSION)
                assert r["host"] == os.uname().nodename
        result = CliRunner().invoke(app, ["ps", "--connect", infos["one"]["connect"][0], "--json"])
        assert result.exit_code == 0, result.output
        assert {json.loads(line)["run_id"] for line in result.output.splitlines()} == {infos["one"]["run_id"]}
        table = CliRunner().invoke(app, ["ps", "--connect", infos["two"]["connect"][0]])
        assert table.exit_code == 0, table.output
        world = next(r for r in rows if r["run_id"] == infos["two"]["run_id"] and r["role"] == "world")
        header, first, *rest = table.output.splitlines()
        assert header.split() == ["run_id", "role", "host", "pid", "version", "clock", "tick", "state"]
        assert first.split()[:4] == [world["run_id"], "world", world["host"], str(world["pid"])] and len(rest) == 5
    finally:
        for launcher in runs.values():
            launcher.terminate()
            launcher.communicate(timeout=60)


def test_ps_of_an_endpoint_where_nothing_listens_is_one_error_line():
    result = subprocess.run([ZFLOCK, "ps", "--connect", "tcp/127.0.0.1:9"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --connect tcp/127.0.0.1:9: ")


@pytest.mark.processes
def test_a_process_given_its_version_serves_it_without_importlib_metadata():
    """An agent's version is looked up where its command line was parsed (agent.cli):
    importlib.metadata (and what it imports) stays out of the agent's process."""
    probe = (
        "import sys, zenoh\n"
        "from zflock.agent.status import serve_process_status\n"
        "from zflock.agent.transport import zenoh_config\n"
        "from zflock.agent.wire import Codec, Keys\n"
        "with zenoh.open(zenoh_config('peer', listen=[], connect=[])) as session:\n"
        "    status = serve_process_status(session, 'rps', 'agent 1', 'lockstep', '9.9')\n"
        "    (reply,) = session.get(Keys('rps').process_status('agent 1'), timeout=10.0)\n"
        "    _, _, _, body = Codec('rps', 1).decode(reply.ok.payload.to_bytes())\n"
        "    status.undeclare()\n"
        "print(body['version'], 'importlib.metadata' in sys.modules)\n"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert (done.returncode, done.stdout.split()) == (0, ["9.9", "False"]), done.stderr
