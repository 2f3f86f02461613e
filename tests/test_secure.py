"""TLS + access control: a run under the preset, and processes without credentials."""

import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from typer.testing import CliRunner

from zflock.agent.transport import zenoh_config
from zflock.agent.wire import Codec, Kind, WireError
from tests.deploy_procs import end_all, log_tail, read_line, spawn
from tests.support import EXACT
from zflock.tools.cli import app
from zflock.tools.faultctl import request
from zflock.tools.launcher import free_port
from zflock.tools.reference import run_reference
from zflock.tools.router import READY_LINE
from zflock.tools.secure import acl_config, client_config, make_pki, router_config, write_secure_setup
from zflock.world.scenario_file import load_scenario

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"


def read_json5(path: Path) -> dict:
    """The presets are JSON under a // comment header."""
    return json.loads("".join(ln for ln in path.read_text().splitlines(True) if not ln.startswith("//")))


def test_shipped_presets_are_the_generated_ones():
    assert read_json5(DEPLOY / "router-tls-acl.json5") == router_config("/etc/zflock/tls", ["tls/0.0.0.0:7447"], 5)
    assert read_json5(DEPLOY / "client-tls.json5") == client_config("/etc/zflock/tls", "agent")
    for name in ("router", "peer", "client", "router-tls-acl", "client-tls"):
        zenoh.Config.from_file(str(DEPLOY / f"{name}.json5"))


def test_acl_lets_an_agent_publish_only_its_own_keys():
    acl = acl_config(3)
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["agent-2-publish"]["flows"] == ["ingress"]
    assert rules["agent-2-publish"]["key_exprs"] == [
        "zflock/*/est/2", "zflock/*/cmd/2", "zflock/*/alive/agent/2", "zflock/*/beat/agent/2"]
    assert "put" not in rules["agent-2-read"]["messages"]
    assert rules["agent-2-read"]["key_exprs"] == [
        "zflock/*/sense/2", "zflock/*/est/*", "zflock/*/alive/**", "zflock/*/config/2", "zflock/*/fault/change",
        "zflock/*/beat/world", "zflock/*/estop"]
    assert {p["id"]: p["subjects"] for p in acl["policies"]}["agent-2"] == ["agent-2"]


@pytest.fixture(scope="module")
def secure_router(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command line tool is not installed")
    d = tmp_path_factory.mktemp("secure")
    port = free_port()
    files = write_secure_setup(d / "tls", 5, ["127.0.0.1"], port)
    router = spawn(["-m", "zflock.tools.router", "--config", str(files["router"])], d / "logs", "router", stdout=subprocess.PIPE)
    try:
        line = read_line(router.stdout, 60.0)
        assert READY_LINE.encode() in line, log_tail(d / "logs")
        yield files, f"tls/127.0.0.1:{port}", d
    finally:
        end_all([router])


@pytest.mark.processes
def test_a_run_under_tls_and_acl_equals_the_reference(secure_router, tmp_path):
    files, endpoint, _ = secure_router
    logs = tmp_path / "logs"
    procs = []
    try:
        # The commands a user types on each machine: zflock world / zflock agent --id.
        procs.append(spawn(["-m", "zflock.tools.cli", "world", "tests/short.toml", "--out", str(tmp_path / "run"),
                            "--run-id", "rtls", "--connect", endpoint, "--zenoh-config", str(files["world"])],
                           logs, "world"))
        for i in range(1, 6):
            procs.append(spawn(["-m", "zflock.tools.cli", "agent", "--id", str(i), "--connect", endpoint,
                                "--zenoh-config", str(files[f"agent-{i}"])], logs, f"agent_{i}"))
        assert [p.wait(120) for p in procs] == [0] * 6, log_tail(logs)
    finally:
        end_all(procs)
    run_reference(load_scenario("tests/short.toml"), tmp_path / "ref")
    a, b = np.load(tmp_path / "run" / "series.npz"), np.load(tmp_path / "ref" / "series.npz")
    for key in EXACT:
        assert np.array_equal(a[key], b[key]), f"{key} differs"


INTRUDER = """
import sys, time, numpy as np, zenoh
from zflock.agent.transport import zenoh_config
from zflock.agent.wire import Codec, Command, Estimate, Keys
endpoint, config, run = sys.argv[1:4]
wait_s = float(sys.argv[4])  # how long to keep trying to connect
codec, keys = Codec(run, 1), Keys(run)
def command(sender, v):
    return codec.command(Command(sender, 0, v, 0.0, 0.0, np.zeros(2), np.zeros((1, 2))))
def estimate(sender, v):
    return codec.estimate(Estimate(sender, 0, np.full((1, 2), v), np.zeros(2)))
try:
    session = zenoh.open(zenoh_config(None if config else "client", connect=[endpoint], config_file=config or None,
                                      connect_wait_s=wait_s))
except zenoh.ZError as exc:
    print("no session:", exc)
    sys.exit(3)
with session:
    for _ in range(3000):  # forged first, then what this certificate may publish
        session.put(keys.command(3), command(3, 666.0))
        session.put(keys.estimate(3), estimate(3, 666.0))
        session.put(keys.command(2), command(2, 2.0))
        session.put(keys.estimate(2), estimate(2, 2.0))
        time.sleep(0.01)  # pacing: about 100 rounds a second
"""


class Listener:
    """What a world (commands) or agent 1 (estimates) would accept: valid messages of the run."""

    def __init__(self):
        self.codec = Codec("acl", 1)
        self.changed = threading.Condition()
        self.accepted: list[tuple[str, int, float]] = []

    def __call__(self, sample):
        try:
            kind, sender, _, body = self.codec.decode(sample.payload.to_bytes())
        except WireError:
            return
        value = body.v if kind is Kind.COMMAND else float(body.estimates[0][0])
        with self.changed:
            self.accepted.append((str(sample.key_expr), sender, value))
            self.changed.notify_all()

    def wait_for(self, key: str, count: int, timeout_s: float) -> bool:
        with self.changed:
            return self.changed.wait_for(lambda: sum(k == key for k, _, _ in self.accepted) >= count, timeout_s)


@pytest.mark.processes
def test_processes_without_credentials_cannot_publish_what_the_world_or_an_agent_accepts(secure_router, tmp_path):
    files, endpoint, d = secure_router
    port = endpoint.rsplit(":", 1)[1]
    make_pki(tmp_path / "rogue", ["agent-3"], ["127.0.0.1"])  # right name, wrong CA
    no_cert = tmp_path / "no-cert.json5"
    no_cert.write_text(json.dumps({"mode": "client", "transport": {"link": {"tls": {
        "root_ca_certificate": str(d / "tls" / "ca.pem")}}}}))
    rogue = tmp_path / "rogue.json5"
    rogue.write_text(json.dumps(client_config(str(tmp_path / "rogue"), "agent-3")))
    attempts = {
        "no certificate": (endpoint, str(no_cert)),
        "certificate of another CA": (endpoint, str(rogue)),
        "plain TCP": (f"tcp/127.0.0.1:{port}", ""),
    }
    for what, (ep, config) in attempts.items():
        # refused at every try: 3 s of tries (a granted client links in milliseconds here) say as much as 30
        proc = subprocess.run([sys.executable, "-c", INTRUDER, ep, config, "acl", "3"], capture_output=True, text=True,
                              timeout=60)
        assert proc.returncode == 3, f"{what}: {proc.stdout} {proc.stderr}"

    world, agent1 = Listener(), Listener()
    world_conf = zenoh_config(None, connect=[endpoint], config_file=str(files["world"]))
    agent_conf = zenoh_config(None, connect=[endpoint], config_file=str(files["agent-1"]))
    with zenoh.open(world_conf) as ws, zenoh.open(agent_conf) as as1:
        subs = [ws.declare_subscriber("zflock/acl/cmd/*", world), as1.declare_subscriber("zflock/acl/est/*", agent1)]
        # Agent 2's own certificate, used to forge agent 3's command and estimate.
        intruder = spawn(["-c", INTRUDER, endpoint, str(files["agent-2"]), "acl", "60"], tmp_path / "logs", "intruder")
        try:
            # Its permitted messages get through (so the route exists), and a session's
            # messages arrive in order: every forged one was sent before them.
            assert world.wait_for("zflock/acl/cmd/2", 5, 60), log_tail(tmp_path / "logs")
            assert agent1.wait_for("zflock/acl/est/2", 5, 60), log_tail(tmp_path / "logs")
        finally:
            end_all([intruder])
        for sub in subs:
            sub.undeclare()
    forged = [m for m in world.accepted + agent1.accepted if m[2] == 666.0 or m[0].endswith("/3")]
    assert forged == []
    assert {m[1] for m in world.accepted} == {2} and {m[1] for m in agent1.accepted} == {2}


CUT_ONE_LINK = '[faults]\nseed = 5\n[[faults.link]]\nlinks = [[1, 2]]\nloss = { model = "bernoulli", p = 0.5 }\n'


@pytest.mark.processes
def test_live_fault_control_under_tls_takes_the_worlds_certificate(secure_router, tmp_path):
    """`zflock fault` reaches a world started by `zflock world` behind the TLS + ACL router
    with the world's client preset; with an agent's certificate its requests are refused."""
    files, endpoint, _ = secure_router
    scenario, plan, out = tmp_path / "long.toml", tmp_path / "plan.toml", tmp_path / "run"
    scenario.write_text(Path("tests/short.toml").read_text().replace("duration = 2.0", "duration = 600.0"))
    plan.write_text(CUT_ONE_LINK)
    logs = tmp_path / "logs"
    procs = [spawn(["-m", "zflock.tools.cli", "world", str(scenario), "--out", str(out), "--run-id", "rtlsfault",
                    "--connect", endpoint, "--zenoh-config", str(files["world"])], logs, "world")]
    try:
        for i in range(1, 6):
            procs.append(spawn(["-m", "zflock.tools.cli", "agent", "--id", str(i), "--connect", endpoint,
                                "--zenoh-config", str(files[f"agent-{i}"])], logs, f"agent_{i}"))
        deadline = time.monotonic() + 60.0
        while not (out / "run.json").exists():  # written when the world starts
            assert time.monotonic() < deadline and procs[0].poll() is None, log_tail(logs)
            time.sleep(0.05)
        while request(out, "show", connect=[endpoint], zenoh_config_file=str(files["world"]))["tick"] < 1:
            # a change must come after tick 0: wait until the run ticks (its agents are ready)
            assert time.monotonic() < deadline and procs[0].poll() is None, log_tail(logs)
            time.sleep(0.05)
        runner = CliRunner()
        as_world = ["--connect", endpoint, "--zenoh-config", str(files["world"])]
        changed = runner.invoke(app, ["fault", "set", str(out), str(plan), *as_world])
        assert changed.exit_code == 0, changed.output + log_tail(logs)
        assert "in force from tick" in " ".join(changed.output.split())  # the console wraps long lines
        shown = runner.invoke(app, ["fault", "show", str(out), *as_world])
        assert shown.exit_code == 0 and "bernoulli" in shown.output, shown.output
        refused = runner.invoke(app, ["fault", "show", str(out), "--connect", endpoint,
                                      "--zenoh-config", str(files["agent-1"])])
        assert refused.exit_code == 1 and "no answer within" in refused.output, refused.output
        assert all(p.poll() is None for p in procs), log_tail(logs)  # the run went on throughout
    finally:
        end_all(procs)
