"""deploy/README.md as written: the pose-feed format it gives is the one the world decodes,
and its Python line puts a frame the world's decoder reads; every zflock command in it names
options the command has; the shipped unit restarts a robot after a clean end of run and,
copied where the guide installs it, passes ``systemd-analyze verify``; the files it lists
exist. (Which test exercises each line of the guide: its "What is tested where".)"""

from __future__ import annotations

import json
import os
import queue
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import typer
import zenoh
from typer.testing import CliRunner

from tests.deploy_procs import end_all, log_tail, read_line, spawn
from tests.support import shortened
from zflock.agent.transport import zenoh_config
from zflock.agent.wire import POSE_FEED_KEY, decode_pose_frame
from zflock.tools.cli import app
from zflock.tools.launcher import free_port
from zflock.tools.router import READY_LINE
from zflock.world.scenario_file import scenario_to_toml

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
GUIDE = (DEPLOY / "README.md").read_text()
SYSTEM_UNITS = Path("/usr/lib/systemd/system")  # the targets the unit names (network-online, multi-user)


def code_lines() -> list[str]:
    """Every line of the guide's indented code blocks, continuation lines joined."""
    lines, previous_blank = [], True
    for line in GUIDE.splitlines():
        if line.startswith("    ") and previous_blank is not None:
            lines.append(line[4:])
        previous_blank = True if not line.strip() else (previous_blank if line.startswith("    ") else None)
    return lines


def code_block(after: str) -> str:
    """The indented block that follows the guide's first line containing ``after``."""
    tail = GUIDE.split(after, 1)[1].split("\n\n", 1)[1]
    return "\n".join(line[4:] for line in tail.split("\n\n", 1)[0].splitlines()) + "\n"


def test_the_guide_s_body_toml_drives_the_wheel_check_it_gives(tmp_path, monkeypatch):
    """The [body] example and the gpio `zflock wheels` line, on gpiozero's own mock pins."""
    pytest.importorskip("gpiozero")
    from gpiozero import Device

    monkeypatch.setenv("GPIOZERO_PIN_FACTORY", "mock")
    monkeypatch.setenv("GPIOZERO_MOCK_PIN_CLASS", "mockpwmpin")
    body = tmp_path / "body.toml"
    body.write_text(code_block("Put the\nmotors in `/etc/zflock/body.toml`:"))
    (line,) = [ln for ln in code_lines() if ln.startswith("zflock wheels --body gpio")]
    words = [str(body) if w == "/etc/zflock/body.toml" else w for w in shlex.split(line)[1:]]
    try:
        result = CliRunner().invoke(app, words)
        assert result.exit_code == 0, result.output
        # forward 0.05 m/s on the gritsbot's 0.016 m wheels: 3.125 rad/s, duty 0.15 + 0.85 * 3.125 / 20
        assert "PWM duty left +0.283, right +0.283" in result.output.splitlines()[0]
        # the turns at the default 1 rad/s: 1 * 0.105 / 2 / 0.016 = 3.28125 rad/s a wheel
        turn = 0.15 + 0.85 * 3.28125 / 20
        # left wheel: forward pin 17 in the move forward and the right turn, backward pin 18 in
        # the move back and the left turn
        for pin in (17, 18):
            duties = [s.state for s in Device.pin_factory.pin(pin).states]
            driven = [d for i, d in enumerate(duties) if d and d != duties[i - 1]]
            np.testing.assert_allclose(driven, [0.2828125, turn])
            assert duties[-1] == 0
    finally:
        Device.pin_factory.close()
        Device.pin_factory = None


def test_the_pose_feed_format_of_the_guide_is_what_the_world_decodes():
    (example,) = re.findall(r"^    (\[\d+, \"tracker\".*\]\]\])$", GUIDE, re.M)
    values = {"seq": 7, "t": 1.5, "id_1": 1, "id_2": 2, "x_1": 0.1, "y_1": 0.2, "theta_1": 0.3,
              "x_2": -0.4, "y_2": 0.5, "theta_2": -0.6}
    frame = decode_pose_frame(msgpack.packb(eval(example, {}, values)))
    assert (frame.seq, frame.t, frame.ids) == (7, 1.5, (1, 2))
    np.testing.assert_allclose(frame.poses, [[0.1, 0.2, 0.3], [-0.4, 0.5, -0.6]])
    assert f'"{POSE_FEED_KEY}"' in GUIDE and f"`{POSE_FEED_KEY}`" in GUIDE


def test_every_zflock_command_of_the_guide_names_options_that_exist():
    root = typer.main.get_command(app)
    commands = [shlex.split(line.split("#")[0]) for line in code_lines() if line.startswith("zflock ")]
    env_args = re.findall(r"^ZFLOCK_ARGS=(.*)$", GUIDE + (DEPLOY / "agent.env.example").read_text(), re.M)
    commands += [["zflock", "agent", *shlex.split(a)] for a in env_args]
    assert len(commands) >= 8
    for words in commands:
        command = root.get_command(None, words[1])
        assert command is not None, words
        if words[1] in ("fault",):
            command = command.get_command(None, words[2])
        known = {opt for p in command.params for opt in p.opts}
        used = {w.split("=")[0] for w in words[2:] if w.startswith("--")}
        assert used <= known, (words, sorted(used - known))


def test_the_unit_restarts_a_robot_for_the_next_run_and_the_listed_files_exist():
    unit = (DEPLOY / "zflock-agent@.service").read_text()
    assert "Restart=always" in unit and "ExecStart=/opt/zflock/venv/bin/zflock agent" in unit
    files = GUIDE.split("## Files", 1)[1].split("\n## ", 1)[0]
    for name in re.findall(r"^\| `([\w@.\-/]+)` \|", files, re.M):
        assert (DEPLOY / name).exists(), name


def _copy_of_etc(root: Path, with_gpio: bool) -> None:
    """The account files of this machine's /etc under ``root``, with or without a gpio group."""
    (root / "etc" / "default").mkdir(parents=True)
    for name in ("passwd", "group", "shadow", "gshadow", "login.defs", "default/useradd"):
        if Path("/etc", name).exists():
            shutil.copy(Path("/etc", name), root / "etc" / name)
    for name in ("group", "gshadow"):
        path = root / "etc" / name
        if path.exists():
            path.write_text("".join(l for l in path.read_text().splitlines(True) if not l.startswith("gpio:")))
    if with_gpio:  # as Raspberry Pi OS ships it
        subprocess.run(["groupadd", "--prefix", str(root), "gpio"], check=True)


@pytest.mark.processes
@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("useradd") is None or shutil.which("groupadd") is None,
                    reason="needs root and the shadow tools (useradd, groupadd)")
@pytest.mark.parametrize("with_gpio", [True, False], ids=["gpio-group-present", "no-gpio-group"])
def test_the_guide_s_account_lines_make_the_user_in_dialout_and_gpio(tmp_path, with_gpio):
    _copy_of_etc(tmp_path, with_gpio)
    host_accounts = Path("/etc/passwd").read_text(), Path("/etc/group").read_text()
    lines = [shlex.split(line.split("#")[0]) for line in code_lines()
             if line.startswith(("sudo groupadd", "sudo useradd"))]
    assert [words[1] for words in lines] == ["groupadd", "useradd"]
    for words in lines:
        done = subprocess.run([*words[1:], "--prefix", str(tmp_path)], capture_output=True, text=True)
        assert done.returncode == 0, (words, done.stderr)
    users = {l.split(":")[0] for l in (tmp_path / "etc" / "passwd").read_text().splitlines()}
    members = {l.split(":")[0]: l.split(":")[3].split(",") for l in (tmp_path / "etc" / "group").read_text().splitlines()}
    assert "zflock" in users
    assert "zflock" in members["dialout"] and "zflock" in members["gpio"]
    assert (Path("/etc/passwd").read_text(), Path("/etc/group").read_text()) == host_accounts


@pytest.mark.processes
def test_the_python_line_of_the_guide_puts_a_frame_the_world_decodes():
    (line,) = [ln for ln in code_lines() if ln.startswith("session.put(")]
    received = queue.SimpleQueue()
    # one session: its own subscriber gets the put with no link to prove
    with zenoh.open(zenoh_config("peer", listen=[], connect=[])) as session:
        subscriber = session.declare_subscriber(POSE_FEED_KEY, lambda sample: received.put(sample.payload.to_bytes()))
        exec(line, {"session": session, "msgpack": msgpack, "seq": 3, "t": 0.25, "ids": [2, 5],
                    "flat": [1.0, 2.0, 0.5, -1.0, 0.0, 3.0]})
        frame = decode_pose_frame(received.get(timeout=10.0))
        subscriber.undeclare()
    assert (frame.seq, frame.t, frame.ids) == (3, 0.25, (2, 5))
    np.testing.assert_allclose(frame.poses, [[1.0, 2.0, 0.5], [-1.0, 0.0, 3.0]])


def installed_root(root: Path, unit_text: str) -> Path:
    """``root`` holding what the guide's install steps put in place: the unit in
    /etc/systemd/system, the environment file as /etc/zflock/robot.env, the venv's
    ``zflock`` program (this environment's, copied) and the system's own units."""
    system = root / "etc" / "systemd" / "system"
    system.mkdir(parents=True)
    (system / "zflock-agent@.service").write_text(unit_text)
    (root / "etc" / "zflock").mkdir()
    shutil.copy(DEPLOY / "agent.env.example", root / "etc" / "zflock" / "robot.env")
    venv_bin = root / "opt" / "zflock" / "venv" / "bin"
    venv_bin.mkdir(parents=True)
    shutil.copy(Path(sys.executable).parent / "zflock", venv_bin / "zflock")
    shutil.copytree(SYSTEM_UNITS, root / SYSTEM_UNITS.relative_to("/"), symlinks=True)
    return root


def verify(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["systemd-analyze", "verify", f"--root={root}", "zflock-agent@robot.service"],
                          capture_output=True, text=True, timeout=60)


@pytest.mark.processes
@pytest.mark.skipif(shutil.which("systemd-analyze") is None or not SYSTEM_UNITS.is_dir(),
                    reason="needs systemd-analyze and the system's units (Debian package systemd)")
def test_systemd_analyze_verifies_the_unit_where_the_guide_installs_it(tmp_path):
    """Proves: the unit parses with no warning (every section, key and value known to this
    systemd), its instance resolves, its ExecStart program exists at the guide's path, and
    the units it names exist. Not proven: that systemd starts it (systemd is not PID 1 here),
    that the user zflock and the EnvironmentFile exist at start, the sandboxing at run time."""
    unit = (DEPLOY / "zflock-agent@.service").read_text()
    done = verify(installed_root(tmp_path / "root", unit))
    assert (done.returncode, done.stdout + done.stderr) == (0, "")
    # the check reads this very file: a wrong value is named with its line
    line = unit.splitlines().index("Restart=always") + 1
    bad = verify(installed_root(tmp_path / "bad", unit.replace("\nRestart=always\n", "\nRestart=sometimes\n")))
    assert f"zflock-agent@.service:{line}: Failed to parse service restart specifier, ignoring: sometimes" in bad.stderr
    # and ExecStart's program is looked for at the guide's install path
    (tmp_path / "root" / "opt" / "zflock" / "venv" / "bin" / "zflock").unlink()
    gone = verify(tmp_path / "root")
    assert gone.returncode != 0 and "Command /opt/zflock/venv/bin/zflock is not executable" in gone.stderr


@pytest.mark.processes
@pytest.mark.skipif(shutil.which("systemctl") is None or not SYSTEM_UNITS.is_dir(),
                    reason="needs systemctl and the system's units (Debian package systemd)")
def test_the_guide_s_enable_line_enables_the_robot_s_instance_at_boot(tmp_path):
    """The guide's ``systemctl enable --now`` on the laid-out root, offline (``--root``): the
    instance is wanted by multi-user.target. Not proven: ``--now`` and ``daemon-reload``, which
    need systemd as PID 1."""
    line = next(l for l in code_lines() if "systemctl enable --now" in l)
    instance = shlex.split(line.split("enable --now", 1)[1])[0]
    root = installed_root(tmp_path / "root", (DEPLOY / "zflock-agent@.service").read_text())
    done = subprocess.run(["systemctl", f"--root={root}", "enable", instance], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    wanted = root / "etc" / "systemd" / "system" / "multi-user.target.wants" / f"{instance}.service"
    assert wanted.is_symlink() and str(wanted.readlink()) == "/etc/systemd/system/zflock-agent@.service"
    state = subprocess.run(["systemctl", f"--root={root}", "is-enabled", instance], capture_output=True, text=True,
                           timeout=60)
    assert state.stdout.strip() == "enabled"


def zflock(*words: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "zflock.tools.cli", *words], capture_output=True, text=True, timeout=120)


@pytest.mark.processes
@pytest.mark.skipif(shutil.which("openssl") is None, reason="zflock secure needs the openssl command line tool")
def test_the_guide_s_base_station_and_robots_run_a_stoppable_formation_over_tls(paper, tmp_path):
    """The guide's commands in its order, on loopback: ``zflock secure``, the router from
    its folder, ``zflock world --tracker`` behind TLS, a pose feed with the world's
    certificate, five ``zflock agent`` processes started as the unit starts one (``--id``,
    ``--connect``, the client-tls.json5 preset with the robot's files installed as the guide
    says, ``--mode client``; no motor board), then ``zflock stop`` / ``zflock resume``.
    Substituted: 127.0.0.1 and a free port for 10.0.0.1:7447, temporary folders for /etc/zflock,
    ``--out`` for the world's default folder; the simulated pose feed for motion capture."""
    fleet, port = tmp_path / "fleet", free_port()
    made = zflock("secure", str(fleet), "--agents", "5", "--address", "127.0.0.1", "--port", str(port))
    assert made.returncode == 0, made.stderr
    endpoint = f"tls/127.0.0.1:{port}"
    preset = (DEPLOY / "client-tls.json5").read_text()
    robots = []
    for i in range(1, 6):  # each robot's /etc/zflock, as the guide installs it
        tls = tmp_path / f"robot-{i}" / "tls"
        tls.mkdir(parents=True)
        for source, target in (("ca.pem", "ca.pem"), (f"agent-{i}.pem", "agent.pem"), (f"agent-{i}.key", "agent.key")):
            shutil.copy(fleet / source, tls / target)
        (tls / "agent.key").chmod(0o600)
        robots.append(tmp_path / f"robot-{i}" / "client-tls.json5")
        robots[-1].write_text(preset.replace("/etc/zflock/tls/", f"{tls}/"))
    source, out, logs = tmp_path / "scenario.toml", tmp_path / "run", tmp_path / "logs"
    source.write_text(scenario_to_toml(shortened(paper, 8.0, clock="realtime")))
    world_tls = ["--connect", endpoint, "--zenoh-config", str(fleet / "world.json5")]
    procs = []
    try:
        procs.append(spawn(["-m", "zflock.tools.cli", "router", "--config", str(fleet / "router.json5")], logs, "router",
                           stdout=subprocess.PIPE))
        assert READY_LINE.encode() in read_line(procs[0].stdout, 60.0), log_tail(logs)
        procs.append(spawn(["-m", "zflock.tools.cli", "world", str(source), "--tracker", *world_tls,
                            "--out", str(out), "--run-id", "rguide"], logs, "world", stdout=subprocess.PIPE))
        assert b"world: run rguide" in read_line(procs[1].stdout, 60.0), log_tail(logs)  # its folder claimed
        procs.append(spawn(["-m", "zflock.tools.cli", "posefeed", "--scenario", str(source), "--run-id", "rguide",
                            *world_tls], logs, "posefeed"))
        for i, preset_file in enumerate(robots, 1):
            procs.append(spawn(["-m", "zflock.tools.cli", "agent", "--id", str(i), "--connect", endpoint,
                                "--mode", "client", "--zenoh-config", str(preset_file)], logs, f"agent_{i}"))
        deadline = time.monotonic() + 120.0
        while not (out / "run.json").exists():  # written when the world starts the run: what `stop` reads
            assert procs[1].poll() is None and time.monotonic() < deadline, log_tail(logs)
            time.sleep(0.05)
        stop = zflock("stop", str(out), *world_tls, "--timeout", "60")  # confirmed once every agent acted
        resume = zflock("resume", str(out), *world_tls)
        assert (stop.returncode, resume.returncode) == (0, 0), stop.stderr + resume.stderr + log_tail(logs)
        assert procs[1].wait(120) == 0, log_tail(logs)
        assert [p.wait(60) for p in procs[3:]] == [0] * 5, log_tail(logs)
    finally:
        end_all(procs)
    metrics = json.loads((out / "metrics.json").read_text())
    assert [e["engaged"] for e in metrics["estop"]["events"]] == [True, False]
    assert metrics["realtime"]["tracker"]["frames"] > 0
    errors = np.abs(np.load(out / "series.npz")["distance_errors"]).max(axis=1)
    assert errors[-1] < 0.5 * errors[0], f"no convergence: {errors[0]:.4f} m -> {errors[-1]:.4f} m"
