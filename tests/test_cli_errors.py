"""Bad invocations of every command, as a user types them: one line, the exit code, no
traceback, no process left, nothing written (docs/cli.md)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.support import with_ctrl_c

pytestmark = pytest.mark.processes

ZFLOCK = shutil.which("zflock", path=str(Path(sys.executable).parent)) or "zflock"
SHORT = str(Path(__file__).with_name("short.toml"))
TAG = "ZFLOCK_CLI_ERRORS_TAG"

# (argv, exit code); names in braces are files and folders of the `place` fixture
BAD = [
    # run
    (["run", SHORT, "--seed", "-3"], 2),
    (["run", "nonexistent.toml"], 2),
    (["run", SHORT, "--out", "{afile}"], 2),
    (["run", SHORT, "--out", "{earlier}"], 2),
    (["run", SHORT, "--out", "/proc/zflock-run"], 2),
    (["run", SHORT, "--clock", "sundial"], 2),
    (["run", SHORT, "--faults", "nonexistent.toml"], 2),
    (["run", SHORT, "--faults", "{afile}"], 2),
    (["run", SHORT, "--hosts", "nonexistent.toml"], 2),
    (["run", SHORT, "--print"], 2),
    (["run", SHORT, "--tracker", "--hosts", "{afile}"], 2),
    (["run", SHORT, "--out", "{notrun}", "--overwrite"], 2),
    (["run", SHORT, "--bogus-option"], 2),
    # reference, check, sweep
    (["reference", SHORT, "--seed", "-1"], 2),
    (["reference", SHORT, "--out", "{earlier}"], 2),
    (["reference", SHORT, "--out", "{afile}"], 2),
    (["check", "nonexistent"], 2),
    (["sweep", SHORT, "--grid", "loss=abc", "--out", "{new}"], 2),
    # world
    (["world", "nonexistent.toml"], 2),
    (["world", SHORT, "--seed", "-3"], 2),
    (["world", SHORT, "--connect", "nonsense"], 2),
    (["world", SHORT, "--listen", "tcp/127.0.0.1:99999"], 2),
    (["world", SHORT, "--out", "{afile}"], 2),
    (["world", SHORT, "--out", "{earlier}"], 2),
    (["world"], 2),
    (["world", SHORT, "--scenario", SHORT], 2),
    (["world", SHORT, "--mode", "satellite"], 2),
    (["world", SHORT, "--agent-links", "nonexistent.json"], 2),
    # agent
    (["agent", "--id", "0"], 2),
    (["agent", "--id", "1", "--connect", "nonsense"], 2),
    (["agent", "--id", "1", "--connect", "bluetooth/robot:1"], 2),
    (["agent"], 2),
    (["agent", "--id", "1", "--reliable-links", "--best-effort"], 2),
    (["agent", "--id", "1", "--config", "{afile}"], 2),
    (["agent", "--id", "1", "--body", "diffdrive"], 2),
    (["agent", "--id", "1", "--body", "diffdrive", "--serial", "/dev/nonexistent"], 2),
    (["agent", "--id", "1", "--body", "diffdrive", "--serial", "{afile}"], 2),
    (["agent", "--id", "1", "--baud", "12345"], 2),
    (["agent", "--id", "1", "--body", "teleport"], 2),
    (["agent", "--config", "{afile}"], 2),
    (["agent", "--id", "1", "--wait", "-5"], 2),
    # router, posefeed
    (["router", "--config", "/nonexistent.json5"], 2),
    (["router", "--config", "{badjson5}"], 2),
    (["router", "--listen", "nonsense"], 2),
    (["posefeed"], 2),
    (["posefeed", "--scenario", SHORT, "--run-id", "r", "--noise", "1", "-1"], 2),
    (["posefeed", "--scenario", "nonexistent", "--run-id", "r"], 2),
    # view, fault, report, export
    (["view", "--connect", "nonsense", "--run-id", "r"], 2),
    (["view", "--connect", "tcp/127.0.0.1:1", "--run-id", "r", "--mode", "router"], 2),
    (["view", "--connect", "tcp/127.0.0.1:1", "--run-id", "r", "--wait", "1"], 2),
    (["fault", "show", "nonexistent_dir"], 2),
    (["fault", "show", "{afile}"], 2),
    (["fault", "show", "{earlier}"], 1),
    (["fault", "set", "{earlier}", "nonexistent.toml"], 2),
    (["fault", "show", "{earlier}", "--connect", "nonsense"], 2),
    (["report", "nonexistent"], 2),
    (["export", "{earlier}", "--format", "xls"], 2),
    # proxy, secure, the top level
    (["proxy", "--listen", "tcp/127.0.0.1:0", "--to", "tcp/127.0.0.1:9", "--direction", "sideways"], 2),
    (["proxy", "--listen", "x", "--to", "y"], 2),
    (["proxy", "--listen", "udp/127.0.0.1:0", "--to", "udp/127.0.0.1:9", "--stats-json", "{new}/s.json"], 2),
    (["secure", "{afile}"], 2),
    (["secure", "{new}", "--agents", "0"], 2),
    (["nonexistent-command"], 2),
    (["--bogus"], 2),
]


@pytest.fixture
def place(tmp_path):
    """A working folder with a file, an earlier run's folder, a folder of other files and
    a bad json5 file; the command runs in ``cwd``."""
    (tmp_path / "cwd").mkdir()
    (tmp_path / "afile").write_text("not a scenario, a plan, a config or a device\n")
    earlier = tmp_path / "earlier"
    earlier.mkdir()
    (earlier / "metrics.json").write_text(json.dumps({"status": "ok", "run_id": "r1234"}))
    (earlier / "run.json").write_text(json.dumps({"run_id": "r1234"}))
    (earlier / "scenario.toml").write_text(Path(SHORT).read_text())
    (tmp_path / "notrun").mkdir()
    (tmp_path / "notrun" / "thesis.tex").write_text("keep me\n")
    (tmp_path / "badjson5").write_text("{bad")
    return tmp_path


def tree(root: Path) -> dict[str, str]:
    """Every file and folder under ``root`` with a hash of its bytes."""
    out = {}
    for path in sorted(root.rglob("*")):
        key = str(path.relative_to(root))
        out[key] = "dir" if path.is_dir() else hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def tagged_processes(tag: str) -> list[int]:
    """Live processes whose environment carries ``TAG=tag``: whatever a command started."""
    found = []
    needle = f"{TAG}={tag}".encode()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if needle in (entry / "environ").read_bytes().split(b"\0"):
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


@pytest.mark.parametrize("argv, code", BAD, ids=[" ".join(a)[:60] for a, _ in BAD])
def test_a_bad_invocation_is_one_line_and_its_exit_code_and_nothing_else(place, argv, code):
    argv = [a.format(**{name: str(place / name) for name in ("afile", "earlier", "notrun", "badjson5", "new")})
            for a in argv]
    before = tree(place)
    tag = os.urandom(6).hex()
    proc = subprocess.run([ZFLOCK, *argv], cwd=place / "cwd", capture_output=True, text=True, timeout=60,
                          env={**os.environ, TAG: tag, "COLUMNS": "200"})
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == code, (proc.returncode, proc.stderr)
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert proc.stdout == ""
    assert tagged_processes(tag) == []
    assert tree(place) == before  # nothing written, nothing emptied, no run folder claimed


def folder_digest(folder: Path) -> dict[str, str]:
    return tree(folder)


def test_no_rerun_changes_a_byte_of_an_earlier_run(tmp_path):
    """Reruns with the default folder get -2, -3; an explicit --out of an earlier run is
    refused; a distributed rerun beside them too: the first folder never changes."""
    cwd = tmp_path / "cwd"
    cwd.mkdir()

    def zflock(*argv):
        return subprocess.run([ZFLOCK, *argv], cwd=cwd, capture_output=True, text=True, timeout=180)

    assert zflock("reference", SHORT).returncode == 0
    first = cwd / "runs" / "short-seed6-reference"
    digest = folder_digest(first)
    assert json.loads((first / "metrics.json").read_text())["status"] == "ok"
    assert zflock("reference", SHORT).returncode == 0
    second = cwd / "runs" / "short-seed6-reference-2"
    assert json.loads((second / "metrics.json").read_text())["status"] == "ok"
    refused = zflock("reference", SHORT, "--out", str(first))
    assert refused.returncode == 2 and "holds" in refused.stderr and "--overwrite" in refused.stderr
    assert zflock("run", SHORT).returncode == 0
    assert zflock("run", SHORT).returncode == 0
    distributed = [cwd / "runs" / "short-seed6", cwd / "runs" / "short-seed6-2"]
    assert all(json.loads((d / "metrics.json").read_text())["status"] == "ok" for d in distributed)
    assert (distributed[0] / "connect.json").read_text() != (distributed[1] / "connect.json").read_text()
    assert folder_digest(first) == digest
    # --overwrite empties the folder first: nothing of the earlier run stays beside the new
    (second / "stale.txt").write_text("from before")
    assert zflock("reference", SHORT, "--out", str(second), "--overwrite").returncode == 0
    assert not (second / "stale.txt").exists() and (second / "series.npz").exists()
    assert folder_digest(first) == digest


def test_an_interrupted_reference_run_says_so_in_its_folder(tmp_path):
    """SIGTERM ends `zflock reference` as Ctrl-C does: exit 130, metrics.json status
    interrupted, and no series.npz that would look like a whole run."""
    long_run = tmp_path / "long.toml"
    long_run.write_text(Path(SHORT).read_text().replace("duration = 2.0", "duration = 600.0"))
    out = tmp_path / "run"
    proc = subprocess.Popen([ZFLOCK, "reference", str(long_run), "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (out / "run.json").exists() and time.monotonic() < deadline:
        time.sleep(0.05)  # polls for the run to have started; the signal's timing does not matter
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert json.loads((out / "metrics.json").read_text())["status"] == "interrupted"
    assert not (out / "series.npz").exists()
    assert [ln for ln in err.splitlines() if ln.strip()][-1].startswith("error: interrupted")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_proxy_ends_with_its_final_statistics_on_sigint_and_sigterm(sig):
    proc = subprocess.Popen(with_ctrl_c([ZFLOCK, "proxy", "--listen", "udp/127.0.0.1:0", "--to", "udp/127.0.0.1:9",
                                         "--stats-every", "60s"]), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = proc.stdout.readline()  # the proxy says it is bound: the handlers are in place
    assert first.startswith("proxy udp/127.0.0.1:")
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert " up: 0 in, 0 out" in out and " down: 0 in, 0 out" in out


def test_view_of_a_run_id_nobody_publishes_ends_after_its_wait_saying_so():
    from zflock.tools.launcher import free_port

    port = free_port()
    router = subprocess.Popen([ZFLOCK, "router", "--listen", f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    try:
        assert router.stdout.readline().startswith("zflock router: listening on")  # the endpoint answers
        proc = subprocess.run([ZFLOCK, "view", "--connect", f"tcp/127.0.0.1:{port}", "--run-id", "nobody", "--wait", "1"],
                              capture_output=True, text=True, timeout=60)
    finally:
        router.terminate()
        router.communicate(timeout=30)
    assert proc.returncode == 1, proc.stderr
    assert [ln for ln in proc.stderr.splitlines() if ln.strip()] == [
        "error: run nobody: no status within 1 s (is the run id right? it is run_id in the run folder's run.json; "
        "has the run ended?)"]
    assert router.returncode == 0
