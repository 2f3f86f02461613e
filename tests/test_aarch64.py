"""aarch64 proven: the project installed into an arm64 Debian root from wheels only (nothing
compiled), and one aarch64 ``zflock agent`` (under qemu-user emulation) joining a realtime
run whose world and other agents run natively; the run converges.

Slow (a new root takes about ten minutes, the install several): deselected by default, run
with ``python -m pytest -m slow tests/test_aarch64.py``. The root is kept in
``$ZFLOCK_ARM64_ROOT`` (default /var/tmp/zflock-arm64) and reused. Timing under emulation
is not a Pi's: this proves that it installs and works, nothing about speed.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tests.debian_root import REPO, VENV, copy_in_install, fresh_venv, in_root, root_env
from tests.deploy_procs import end_all, log_tail, spawn
from zflock.tools.launcher import free_port
from zflock.world.scenario_file import load_scenario, scenario_to_toml

ROOT = Path(os.environ.get("ZFLOCK_ARM64_ROOT", "/var/tmp/zflock-arm64"))


def missing() -> str:
    if platform.machine() != "x86_64" or os.geteuid() != 0:
        return "needs root on an x86_64 host"
    for tool in ("debootstrap", "qemu-aarch64-static", "chroot"):
        if shutil.which(tool) is None:
            return f"needs {tool} (Debian packages debootstrap, qemu-user-static)"
    return ""


pytestmark = [pytest.mark.slow, pytest.mark.processes, pytest.mark.skipif(bool(missing()), reason=missing())]


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> dict:
    """The root, made by deploy/aarch64/make-root.sh, with the project installed as the
    deploy guide says (a venv, pip install of the built wheel, binary wheels only)."""
    subprocess.run(["sh", str(REPO / "deploy" / "aarch64" / "make-root.sh"), str(ROOT)], check=True,
                   capture_output=True, timeout=3600)
    wheel = copy_in_install(ROOT, tmp_path_factory.mktemp("wheel"))
    fresh_venv(ROOT)
    in_root(ROOT, f"{VENV}/bin/pip", "install", "--only-binary", ":all:", wheel)
    listed = in_root(ROOT, f"{VENV}/bin/pip", "list", "--format", "json")
    machine = in_root(ROOT, f"{VENV}/bin/python", "-c", "import platform; print(platform.machine())").stdout.strip()
    return {"packages": {p["name"]: p["version"] for p in json.loads(listed.stdout)}, "machine": machine}


def test_the_project_installs_from_wheels_only(installed):
    assert installed["machine"] == "aarch64"
    assert {"zflock", "eclipse-zenoh", "numpy", "msgpack", "typer"} <= set(installed["packages"])
    print("installed in the arm64 root:", json.dumps(installed["packages"], sort_keys=True))


def test_an_aarch64_agent_joins_a_native_realtime_run_and_it_converges(installed, tmp_path):
    paper = load_scenario("paper-flocking")
    source = tmp_path / "s.toml"
    # 10 Hz agents: an emulated interpreter is ten or more times slower than a native one
    slow = replace(paper, duration=20.0, clock="realtime", realtime=replace(paper.realtime, control_hz=10.0))
    source.write_text(scenario_to_toml(slow))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    logs, out = tmp_path / "logs", tmp_path / "run"
    for mount in ("proc", "dev", "sys"):
        subprocess.run(["mount", "--bind", f"/{mount}", str(ROOT / mount)], check=True)
    procs = []
    try:
        procs.append(spawn(["-m", "zflock.world", "--scenario", str(source), "--clock", "realtime", "--out", str(out),
                            "--run-id", "rarm", "--listen", endpoint, "--wait", "600"], logs, "world"))
        for i in range(1, 5):
            procs.append(spawn(["-m", "zflock.agent", "--id", str(i), "--connect", endpoint,
                                "--listen", "tcp/127.0.0.1:0", "--wait", "600"], logs, f"agent_{i}"))
        with open(logs / "agent_5.log", "wb") as err, open(logs / "agent_5.out", "wb") as said:
            procs.append(subprocess.Popen(
                ["chroot", str(ROOT), f"{VENV}/bin/python", "-m", "zflock.agent", "--id", "5", "--connect", endpoint,
                 "--listen", "tcp/127.0.0.1:0", "--wait", "600", "--parent-pid", str(os.getpid())],
                stdout=said, stderr=err, start_new_session=True, env=root_env()))
        assert procs[0].wait(900) == 0, log_tail(logs)
        assert [p.wait(120) for p in procs[1:]] == [0] * 5, log_tail(logs)
    finally:
        end_all(procs)
        for mount in ("sys", "dev", "proc"):
            subprocess.run(["umount", "-l", str(ROOT / mount)], check=False)
    errors = np.abs(np.load(out / "series.npz")["distance_errors"]).max(axis=1)
    assert errors[-1] < 0.05 * errors[0], f"no convergence: {errors[0]:.4f} m -> {errors[-1]:.4f} m"
    report = json.loads((out / "metrics.json").read_text())["realtime"]["agents"]["5"]
    print("aarch64 agent 5:", json.dumps(report, sort_keys=True)[:600])
