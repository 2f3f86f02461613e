"""The zygote forks real processes: pids, sessions, exit codes as Popen's, no orphans."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from zflock.agent.zygote import SpawnError, Zygote, ZygoteError, parse_request
from tests.support import children_of

CHILD = "tests.zygote_child"
DEADLINE_S = 30.0


@pytest.fixture
def zygote(tmp_path):
    z = Zygote(["zflock.agent.__main__", CHILD], tmp_path / "zygote.log")
    yield z
    z.close()


def spawn(z: Zygote, tmp_path: Path, *argv: str):
    name = "_".join(argv)
    return z.spawn(CHILD, list(argv), tmp_path / f"{name}.out", tmp_path / f"{name}.log", name=name)


def popen_code(*argv: str) -> int:
    """The return code of the same child started as ``python -m tests.zygote_child``."""
    return subprocess.run([sys.executable, "-m", CHILD, *argv], capture_output=True).returncode


def ended(pid: int) -> bool:
    """Whether ``pid`` is gone or a zombie (its new parent may not reap it at once)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except OSError:
        return True


def wait_ended(pids, what: str) -> None:
    deadline = time.monotonic() + DEADLINE_S
    while not all(ended(p) for p in pids):
        assert time.monotonic() < deadline, f"{what}: still running: {[p for p in pids if not ended(p)]}"
        time.sleep(0.02)


def wait_for_line(path: Path, text: str) -> None:
    deadline = time.monotonic() + DEADLINE_S
    while text not in (path.read_text() if path.exists() else ""):
        assert time.monotonic() < deadline, f"{path} never said {text!r}"
        time.sleep(0.02)


@pytest.mark.processes
def test_a_child_is_its_own_process_in_its_own_session_with_its_own_logs(zygote, tmp_path):
    a, b = spawn(zygote, tmp_path, "info"), spawn(zygote, tmp_path, "info", "again")
    assert a.wait(DEADLINE_S) == 0 and b.wait(DEADLINE_S) == 0
    info = json.loads((tmp_path / "info.out").read_text())
    assert info["pid"] == a.pid != b.pid
    assert a.pid != zygote.popen.pid and info["ppid"] == zygote.popen.pid
    assert info["sid"] == info["pgid"] == a.pid  # setsid: os.killpg(pid, sig) reaches it alone
    assert info["argv"] == ["info"] and info["stdin"] == os.devnull
    assert info["comm"] == "info"  # the name in the request: ps -o comm shows the role
    # forked from a single-threaded process (no BLAS or Zenoh thread) after the agent's imports
    assert info["threads"] == 1 and info["openblas_threads"] == "1"
    # its proportional share of memory is less than what it has resident: pages shared with the zygote
    assert 0 < info["usage"]["pss_kb"] < info["usage"]["vm_rss_kb"]
    assert (tmp_path / "info.log").read_text() == "to stderr\n"
    assert json.loads((tmp_path / "info_again.out").read_text())["argv"] == ["info", "again"]


@pytest.mark.parametrize(
    "argv", [("exit", "0"), ("exit", "1"), ("systemexit", "3"), ("raise",), ("kill", "KILL"), ("kill", "TERM")]
)
@pytest.mark.processes
def test_exit_codes_are_those_popen_reports(zygote, tmp_path, argv):
    child = spawn(zygote, tmp_path, *argv)
    assert child.wait(DEADLINE_S) == popen_code(*argv)
    assert child.poll() == child.returncode == popen_code(*argv)


@pytest.mark.processes
def test_the_expected_codes(zygote, tmp_path):
    """Hand-written: 1 for an uncaught exception (with its traceback), -9 for SIGKILL."""
    raised, killed = spawn(zygote, tmp_path, "raise"), spawn(zygote, tmp_path, "kill", "KILL")
    assert raised.wait(DEADLINE_S) == 1 and killed.wait(DEADLINE_S) == -signal.SIGKILL
    assert "RuntimeError: raised on purpose" in (tmp_path / "raise.log").read_text()


@pytest.mark.processes
def test_wait_times_out_as_popen_does_and_a_group_signal_ends_the_child(zygote, tmp_path):
    child = spawn(zygote, tmp_path, "pause")
    wait_for_line(tmp_path / "pause.out", "paused")
    with pytest.raises(subprocess.TimeoutExpired):
        child.wait(timeout=0.05)
    assert child.poll() is None and child.returncode is None
    os.killpg(child.pid, signal.SIGTERM)
    assert child.wait(DEADLINE_S) == -signal.SIGTERM


@pytest.mark.processes
def test_a_killed_zygote_ends_every_child_even_a_stopped_one(zygote, tmp_path):
    children = [spawn(zygote, tmp_path, "pause", str(i)) for i in range(3)]
    for i in range(3):
        wait_for_line(tmp_path / f"pause_{i}.out", "paused")
    os.kill(children[0].pid, signal.SIGSTOP)  # would ignore the SIGTERM of PDEATHSIG until continued
    zygote.popen.kill()
    wait_ended([c.pid for c in children], "after kill -9 of the zygote")
    # nobody could report how they ended: counted as killed (the parent's side killed them)
    assert [c.wait(DEADLINE_S) for c in children] == [-signal.SIGKILL] * 3
    with pytest.raises(ZygoteError, match=r"^zygote \(pid \d+\) was killed by SIGKILL$"):
        spawn(zygote, tmp_path, "info")


PARENT = """
import sys, time
from pathlib import Path
from zflock.agent.zygote import Zygote
out = Path(sys.argv[1])
z = Zygote(["tests.zygote_child"], out / "zygote.log")
for i in range(3):
    z.spawn("tests.zygote_child", ["pause"], out / f"{i}.out", out / f"{i}.log")
print("spawned", flush=True)
time.sleep(600)
"""


@pytest.mark.processes
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_the_death_of_the_parent_ends_the_zygote_and_every_child(tmp_path, sig):
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        assert parent.stdout.readline() == "spawned\n", "the parent did not start its children"
        for i in range(3):
            wait_for_line(tmp_path / f"{i}.out", "paused")
        # the zygote and its three children carry the parent's --parent-pid
        kids = children_of(parent.pid)
        assert len(kids) == 4
        parent.send_signal(sig)
        parent.wait(DEADLINE_S)
        wait_ended(kids, f"after {sig.name} to the parent")
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        parent.stdout.close()
    assert children_of(parent.pid) == []


@pytest.mark.processes
def test_bad_spawn_requests_get_one_line_and_the_zygote_goes_on(zygote, tmp_path):
    with pytest.raises(ZygoteError, match=r"spawn request: module: 'zflock.world' is not served here \(served: tests.zygote_child, zflock.agent.__main__\)$"):
        zygote.spawn("zflock.world", [], tmp_path / "w.out", tmp_path / "w.log")
    with pytest.raises(ZygoteError, match=r"spawn request: stdout: cannot open .*/missing/x.out: No such file or directory$"):
        zygote.spawn(CHILD, ["info"], tmp_path / "missing" / "x.out", tmp_path / "x.log")
    assert spawn(zygote, tmp_path, "exit", "0").wait(DEADLINE_S) == 0


@pytest.mark.parametrize(
    "line, message",
    [
        (b"{not json", r"^spawn request: not JSON: "),
        (b"[1, 2]", r"^spawn request: expected an object with module, argv, stdout, stderr, name, got b'\[1, 2\]'$"),
        (b'{"module": "m", "argv": []}', r"^spawn request: stdout: missing$"),
        (b'{"module": "m", "argv": "info", "stdout": "o", "stderr": "e", "name": ""}',
         r"^spawn request: argv: expected a list of strings, got 'info'$"),
        (b'{"module": "m", "argv": [1], "stdout": "o", "stderr": "e", "name": ""}',
         r"^spawn request: argv: expected a list of strings, got \[1\]$"),
        (b'{"module": "m", "argv": [], "stdout": 3, "stderr": "e", "name": ""}',
         r"^spawn request: stdout: expected a string, got 3$"),
    ],
)
def test_parse_request_names_the_bad_field(line, message):
    with pytest.raises(SpawnError, match=message):
        parse_request(line, {"m": lambda argv: 0})


@pytest.mark.processes
def test_the_protocol_on_the_pipes(tmp_path):
    """One JSON line each way; a bad line is answered and the next request is served."""
    proc = subprocess.Popen([sys.executable, "-m", "zflock.agent.zygote", CHILD, "--parent-pid", str(os.getpid())],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        request = {"module": CHILD, "argv": ["exit", "4"], "stdout": str(tmp_path / "o"),
                   "stderr": str(tmp_path / "e"), "name": "four"}
        proc.stdin.write(b"{oops\n" + json.dumps(request).encode() + b"\n")
        proc.stdin.flush()
        # stdin stays open until the child's end is reported: a closed stdin means the
        # launcher is gone, and the zygote then ends (SIGTERMs) the children it still has
        lines = [json.loads(proc.stdout.readline()) for _ in range(4)]
        proc.stdin.close()  # the zygote reports its usage and exits
        lines += [json.loads(line) for line in proc.stdout]
        assert proc.wait(DEADLINE_S) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert lines[0] == {"ready": proc.pid}
    assert lines[1]["error"].startswith("spawn request: not JSON: ")
    pid = lines[2]["pid"]
    assert lines[3] == {"exit": pid, "code": 4}
    assert set(lines[4]["usage"]) >= {"vm_hwm_kb", "pss_kb", "cpu_s"} and len(lines) == 5
    assert proc.stderr.read() == b""


@pytest.mark.processes
def test_a_zygote_that_cannot_import_says_so_in_one_line(tmp_path):
    z = Zygote(["no_such_module_here"], tmp_path / "zygote.log")
    try:
        with pytest.raises(ZygoteError, match=r"^zygote \(pid \d+\) exited with code 2: zygote: no_such_module_here: "
                                              r"cannot import: ModuleNotFoundError: No module named 'no_such_module_here'$"):
            z.spawn("no_such_module_here", [], tmp_path / "o", tmp_path / "e")
    finally:
        z.close()


@pytest.mark.processes
def test_what_the_zygote_preimports_leaves_out_what_a_lockstep_agent_never_runs():
    """Every forked agent carries the zygote's imports in its resident memory: the realtime
    loop, statistics (with decimal, fractions, random), tomllib, subprocess, pathlib (with
    urllib), socket and importlib.metadata are imported only where they are used, and no
    command-line parser at all."""
    probe = (
        "import sys; before = set(sys.modules); import zflock.agent.zygote, zflock.agent.forked; "
        "print(' '.join(sorted(set(sys.modules) - before)))"
    )
    loaded = set(subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout.split())
    assert "zflock.agent.process" in loaded  # the probe sees the agent's own imports
    unneeded = {"zflock.agent.realtime", "zflock.agent.faults.realtime", "zflock.agent.faults.control", "statistics", "decimal", "tomllib", "subprocess", "pathlib",
                "urllib.parse", "socket", "importlib.metadata", "typer", "click"}
    assert loaded & unneeded == set()


def _fake_zygote(tmp_path: Path, body: str) -> str:
    """An executable that stands in for the zygote's interpreter (it ignores its arguments)."""
    script = tmp_path / "fake-python"
    script.write_text(f"#!/bin/sh\n{body}\n")
    script.chmod(0o755)
    return str(script)


@pytest.mark.processes
def test_a_zygote_that_breaks_the_protocol_is_ended_and_named(tmp_path):
    z = Zygote([CHILD], tmp_path / "zygote.log", python=_fake_zygote(tmp_path, "echo 'not json'; exec sleep 600"))
    try:
        with pytest.raises(ZygoteError, match=r"^zygote \(pid \d+\): not a reply of the protocol: b'not json\\n'$"):
            spawn(z, tmp_path, "exit", "0")
        assert z.popen.wait(DEADLINE_S) == -signal.SIGKILL  # ended here, not left running
    finally:
        z.close()


@pytest.mark.processes
def test_a_zygote_that_reads_no_requests_fails_the_spawn_within_its_bound(tmp_path, monkeypatch):
    import zflock.agent.zygote as zygote_module

    monkeypatch.setattr(zygote_module, "SPAWN_TIMEOUT_S", 0.5)
    z = Zygote([CHILD], tmp_path / "zygote.log", python=_fake_zygote(tmp_path, "exec sleep 600"))
    try:
        with pytest.raises(ZygoteError, match=r"^zygote \(pid \d+\): no answer within 0.5 s$"):
            spawn(z, tmp_path, "exit", "0")  # the request fits in the pipe: the answer is waited for
        with pytest.raises(ZygoteError, match=r"^zygote \(pid \d+\): took no request within 0.5 s$"):
            spawn(z, tmp_path, "x" * (1 << 17))  # more than the pipe holds: the write is waited for
    finally:
        z.close()
    assert z.popen.returncode == -signal.SIGKILL
