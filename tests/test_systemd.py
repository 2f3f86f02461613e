"""The deploy guide's systemd lines under a real systemd: the unit of deploy/ run by systemd
as PID 1 of a booted Debian Bookworm root (its own PID and mount namespaces, the host's
network), with the install steps of deploy/README.md done in that root.

``systemctl daemon-reload && systemctl enable --now zflock-agent@robot`` starts agent 3 as
user zflock under the unit's sandboxing; it joins a realtime run whose world and other
agents run natively, exits 0 at its end, and ``Restart=always`` brings it back for a second
run, which it joins too.

Slow (a new root takes a minute or two, the install of the wheels one more): deselected by
default, run with ``python -m pytest -m slow tests/test_systemd.py`` as root. The root is
kept in ``$ZFLOCK_SYSTEMD_ROOT`` (default /var/tmp/zflock-systemd) and reused.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tests.debian_root import REPO, VENV, copy_in_install, fresh_venv, in_root, root_env
from tests.deploy_procs import end_all, log_tail, spawn
from zflock.tools.launcher import free_port
from zflock.world.scenario_file import load_scenario, scenario_to_toml

ROOT = Path(os.environ.get("ZFLOCK_SYSTEMD_ROOT", "/var/tmp/zflock-systemd"))
UNIT = "zflock-agent@robot.service"


def missing() -> str:
    if os.geteuid() != 0:
        return "needs root"
    for tool in ("debootstrap", "unshare", "nsenter", "chroot"):
        if shutil.which(tool) is None:
            return f"needs {tool} (Debian packages debootstrap, util-linux)"
    return ""


pytestmark = [pytest.mark.slow, pytest.mark.processes, pytest.mark.skipif(bool(missing()), reason=missing())]

# PID 1 of the root: the root made a mount point of its own and pivoted into (systemd's
# sandboxing sets up mount namespaces, which a chroot's root would refuse), the kernel's
# file systems mounted fresh, cgroup2 for systemd's own hierarchy.
BOOT = """set -e
R="$1"
mount --make-rprivate /
mount --bind "$R" "$R"
mount -t proc proc "$R/proc"
mount -t sysfs -o ro sysfs "$R/sys"
mount -t cgroup2 cgroup2 "$R/sys/fs/cgroup"
mount -t tmpfs -o mode=755 tmpfs "$R/dev"
for d in null zero full random urandom tty; do touch "$R/dev/$d"; mount --bind "/dev/$d" "$R/dev/$d"; done
mkdir -p "$R/dev/pts" "$R/dev/shm"
mount -t devpts -o newinstance,ptmxmode=0666 devpts "$R/dev/pts"
ln -sf pts/ptmx "$R/dev/ptmx"
mount -t tmpfs tmpfs "$R/dev/shm"
mount -t tmpfs tmpfs "$R/run"
mount -t tmpfs tmpfs "$R/tmp"
mkdir -p "$R/oldroot"
cd "$R"
pivot_root . oldroot
umount -l /oldroot
exec /usr/bin/env container=zflock-test /lib/systemd/systemd --system
"""


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """The root with the guide's install steps done in it: the gpio group and the zflock
    user, the venv and the wheel, /etc/zflock with the environment file, the unit."""
    if not (ROOT / "lib/systemd/systemd").exists():
        subprocess.run(["debootstrap", "--variant=minbase",
                        "--include=systemd,systemd-sysv,dbus,python3,python3-venv,ca-certificates", "bookworm",
                        str(ROOT), "http://deb.debian.org/debian"], check=True, capture_output=True, timeout=3600)
    wheel = copy_in_install(ROOT, tmp_path_factory.mktemp("wheel"))
    in_root(ROOT, "groupadd", "--force", "--system", "gpio")
    if subprocess.run(["chroot", str(ROOT), "id", "zflock"], capture_output=True).returncode != 0:
        in_root(ROOT, "useradd", "--system", "--groups", "dialout,gpio", "zflock")
    fresh_venv(ROOT)
    in_root(ROOT, f"{VENV}/bin/pip", "install", "--only-binary", ":all:", f"{wheel}[pi]")
    etc = ROOT / "etc/zflock"
    (etc / "tls").mkdir(parents=True, exist_ok=True)
    shutil.copy(REPO / "deploy/client-tls.json5", etc)
    shutil.copy(REPO / "deploy/zflock-agent@.service", ROOT / "etc/systemd/system/")
    # a root kept from an earlier run: its enablement undone, so that this run's enable starts the agent
    (ROOT / "etc/systemd/system/multi-user.target.wants" / UNIT).unlink(missing_ok=True)
    return etc


class Booted:
    """The root booted: systemd as PID 1 of its own PID and mount namespaces."""

    def __init__(self):
        self.unshare = subprocess.Popen(["unshare", "--pid", "--fork", "--kill-child", "--mount", "--uts", "--ipc",
                                         "sh", "-c", BOOT, "boot", str(ROOT)], start_new_session=True,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        self.pid, state = None, ""
        while time.monotonic() < deadline and self.unshare.poll() is None:
            children = Path(f"/proc/{self.unshare.pid}/task/{self.unshare.pid}/children").read_text().split()
            if children and Path(f"/proc/{children[0]}/exe").resolve().name == "systemd":
                self.pid = int(children[0])
                state = self.systemctl("is-system-running", check=False).stdout.strip()
                if state in ("running", "degraded"):  # degraded: units a container lacks (logind)
                    return
            time.sleep(0.2)
        self.close()
        raise AssertionError(f"systemd did not boot within 60 s (PID 1: {self.pid}, exit: {self.unshare.returncode})")

    def run(self, *command: str, check: bool = True) -> subprocess.CompletedProcess:
        """A command inside the booted root (its namespaces, its root directory)."""
        done = subprocess.run(["nsenter", "-t", str(self.pid), "-m", "-p", "-r", "-w", "--", *command],
                              capture_output=True, text=True, timeout=120, env=root_env())
        assert not check or done.returncode == 0, f"{command}: {done.stdout}{done.stderr}"
        return done

    def systemctl(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        return self.run("systemctl", *args, check=check)

    def show(self, *props: str) -> dict[str, str]:
        out = self.systemctl("show", UNIT, *(f"--property={p}" for p in props)).stdout
        return dict(line.split("=", 1) for line in out.splitlines() if "=" in line)

    def close(self) -> None:
        end_all([self.unshare])  # --kill-child: PID 1 and everything under it goes with it


def native_run(tmp_path: Path, name: str, endpoint: str) -> list[subprocess.Popen]:
    """A realtime paper-flocking world listening on ``endpoint`` and agents 1, 2, 4 and 5."""
    paper = load_scenario("paper-flocking")
    source = tmp_path / f"{name}.toml"
    source.write_text(scenario_to_toml(replace(paper, duration=6.0, clock="realtime")))
    logs = tmp_path / name
    procs = [spawn(["-m", "zflock.world", "--scenario", str(source), "--clock", "realtime", "--out",
                    str(tmp_path / f"{name}-run"), "--run-id", name, "--listen", endpoint, "--wait", "120"],
                   logs, "world")]
    for i in (1, 2, 4, 5):
        procs.append(spawn(["-m", "zflock.agent", "--id", str(i), "--connect", endpoint, "--listen",
                            "tcp/127.0.0.1:0", "--wait", "120"], logs, f"agent_{i}"))
    return procs


def converged(tmp_path: Path, name: str) -> dict:
    out = tmp_path / f"{name}-run"
    errors = np.abs(np.load(out / "series.npz")["distance_errors"]).max(axis=1)
    assert errors[-1] < 0.3 * errors[0], f"{name}: no convergence: {errors[0]:.4f} m -> {errors[-1]:.4f} m"
    return json.loads((out / "metrics.json").read_text())


def test_the_unit_runs_the_agent_sandboxed_and_brings_it_back_for_the_next_run(installed, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = (REPO / "deploy/agent.env.example").read_text()
    env = env.replace("ZFLOCK_ROUTER=tls/192.0.2.10:7447", f"ZFLOCK_ROUTER={endpoint}")
    env = "\n".join(line if not line.startswith("ZFLOCK_ARGS=") else "ZFLOCK_ARGS=--mode client"
                    for line in env.splitlines())  # no TLS, no motor board: the run's own world routes
    (installed / "robot.env").write_text(env + "\n")
    booted = Booted()
    procs: list[subprocess.Popen] = []
    try:
        assert booted.systemctl("is-enabled", UNIT, check=False).stdout.strip() == "disabled"
        booted.run("sh", "-c", "systemctl daemon-reload && systemctl enable --now zflock-agent@robot")
        assert booted.systemctl("is-enabled", UNIT).stdout.strip() == "enabled"
        first = booted.show("MainPID", "ActiveState")
        assert first["ActiveState"] == "active", first
        pid = first["MainPID"]
        # the sandbox, read from the running agent's own process
        status = booted.run("cat", f"/proc/{pid}/status").stdout
        uid = booted.run("id", "-u", "zflock").stdout.strip()
        assert f"Uid:\t{uid}\t" in status and "NoNewPrivs:\t1" in status, status
        # mountinfo: field 4 the mount's root in its file system, 5 the mount point, 6 its options
        mounts = [m.split() for m in booted.run("cat", f"/proc/{pid}/mountinfo").stdout.splitlines()]
        top = {m[4]: m for m in mounts}  # the last mount on each point is the one seen
        assert "ro" in top["/"][5].split(","), f"ProtectSystem=strict: / is not read-only: {top['/']}"
        assert "systemd-private-" in top["/tmp"][3], f"PrivateTmp: /tmp is the root's: {top['/tmp']}"

        procs = native_run(tmp_path, "first", endpoint)
        assert procs[0].wait(180) == 0, log_tail(tmp_path / "first")
        assert [p.wait(60) for p in procs[1:]] == [0] * 4, log_tail(tmp_path / "first")
        report = converged(tmp_path, "first")["realtime"]["agents"]["3"]["report"]
        assert report is not None and report["steps"] > 0

        # the agent's clean end, then Restart=always: a new process waits for the next world
        deadline = time.monotonic() + 30
        while (again := booted.show("MainPID", "ActiveState", "NRestarts", "ExecMainStatus"))["MainPID"] in ("0", pid):
            assert time.monotonic() < deadline, again
            time.sleep(0.2)
        assert again["ActiveState"] == "active" and int(again["NRestarts"]) >= 1, again
        procs = native_run(tmp_path, "second", endpoint)
        assert procs[0].wait(180) == 0, log_tail(tmp_path / "second")
        assert [p.wait(60) for p in procs[1:]] == [0] * 4, log_tail(tmp_path / "second")
        assert converged(tmp_path, "second")["realtime"]["agents"]["3"]["report"] is not None
        journal = booted.run("journalctl", "-u", UNIT, "--no-pager", "-o", "cat", check=False).stdout
        print("zflock-agent@robot:", json.dumps(booted.show("NRestarts", "ExecMainStatus", "Result")), journal[-800:])

        booted.systemctl("stop", UNIT)
        assert booted.show("ActiveState")["ActiveState"] == "inactive"
    finally:
        end_all(procs)
        booted.close()
