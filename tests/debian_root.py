"""A Debian root on this machine for the deployment proofs (tests/test_aarch64.py,
tests/test_systemd.py): commands run in it with a clean environment, the host's trust
store copied in (so that pip there trusts what pip here trusts, e.g. a proxy's CA), and the
project's wheel built here and copied in for the guide's ``pip install``."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
VENV = "/opt/zflock/venv"
HOST_CA = "/etc/ssl/certs/host-ca-certificates.crt"


def root_env() -> dict:
    """Nothing of the host's environment but pip's trust store."""
    return {"PATH": "/usr/sbin:/usr/bin:/sbin:/bin", "HOME": "/root", "LANG": "C.UTF-8", "PIP_CERT": HOST_CA}


def in_root(root: Path, *command: str, timeout: float = 1800) -> subprocess.CompletedProcess:
    """``command`` chrooted in ``root``; fails the test, with its output, if it fails."""
    done = subprocess.run(["chroot", str(root), *command], capture_output=True, text=True, timeout=timeout,
                          env=root_env())
    assert done.returncode == 0, f"{command}: {done.stdout[-2000:]}{done.stderr[-2000:]}"
    return done


def copy_in_install(root: Path, scratch: Path) -> str:
    """What the guide's install needs in ``root``: the host's trust store and resolver, and
    the project's wheel (built in ``scratch``); returns the wheel's path in the root."""
    host_ca = os.environ.get("PIP_CERT") or os.environ.get("SSL_CERT_FILE") or "/etc/ssl/certs/ca-certificates.crt"
    shutil.copy(host_ca, root / HOST_CA.lstrip("/"))
    shutil.copy("/etc/resolv.conf", root / "etc/resolv.conf")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(scratch), str(REPO)],
                   check=True, capture_output=True, timeout=600)
    (wheel,) = scratch.glob("zflock-*.whl")
    shutil.copy(wheel, root / "tmp" / wheel.name)
    return f"/tmp/{wheel.name}"


def fresh_venv(root: Path) -> None:
    """The guide's ``python3 -m venv /opt/zflock/venv``, from scratch."""
    shutil.rmtree(root / VENV.lstrip("/"), ignore_errors=True)
    in_root(root, "python3", "-m", "venv", VENV)
