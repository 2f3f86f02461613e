"""A run whose processes are spread over hosts, as a HOSTS.toml file says.

    port = 7447                 # the router's TCP port
    subnet = "10.77.0.0/24"     # local runs: the subnet of the namespaces
    tls = "secure"              # optional: a `zflock secure` folder (relative to this file):
                                # TLS + access control, every host in client mode

    [[hosts]]
    name = "base"
    address = "10.77.0.1"       # where the host's processes bind
    router = true               # this host runs the Zenoh router (exactly one host)
    world = true                # and the world (exactly one host)

    [[hosts]]
    name = "robot-a"
    address = "10.77.0.2"
    agents = [1, 2]             # every agent of the scenario on exactly one host
    mode = "peer"               # peer: listen on the address, talk to peers directly;
                                # client (default): everything through the router
    ssh_host = "robot-a"        # with --ssh: what `ssh` is given (an alias of ~/.ssh/config too)
    venv = "/opt/zflock/.venv"  # with --ssh, optional: the remote virtual environment

An optional top-level ``ssh_config = "FILE"`` (relative to this file) is given to ``ssh -F``.

``zflock run --hosts HOSTS.toml`` runs it on this machine with one network namespace per host
(tools/netns.py, as root); agents start with only their id and the router's endpoint and
fetch their share of the run from the world. For real machines, ``--print`` gives the
command to run on each host instead, and ``--ssh`` starts them there (tools/ssh.py).
"""

from __future__ import annotations

import ipaddress
import json
import os
import queue
import select
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import zenoh

from zflock.agent.tables import TableReader
from zflock.agent.wire import Codec
from zflock.world.runfolder import claim_run_folder
from zflock.tools.launcher import Child, RunResult, _end_all, _finish, _supervise, new_run_id
from zflock.tools.netns import NetnsError, NetnsLab
from zflock.tools.router import READY_LINE
from zflock.world.scenario import Scenario

MODES = ("client", "peer")
ROUTER_READY_TIMEOUT_S = 30.0


class HostsError(ValueError):
    """An invalid hosts file; one line: ``file: field: problem``."""


@dataclass(frozen=True)
class Host:
    name: str
    address: str
    router: bool
    world: bool
    agents: tuple[int, ...]
    mode: str
    ssh_host: str | None = None
    venv: str | None = None


@dataclass(frozen=True)
class HostsPlan:
    source: str
    port: int
    subnet: str
    hosts: tuple[Host, ...]
    tls: Path | None = None
    ssh_config: Path | None = None

    @property
    def router(self) -> Host:
        return next(h for h in self.hosts if h.router)

    @property
    def world(self) -> Host:
        return next(h for h in self.hosts if h.world)

    @property
    def router_endpoint(self) -> str:
        return f"{'tls' if self.tls else 'tcp'}/{self.router.address}:{self.port}"

    def check_agents(self, n: int) -> None:
        """Every agent 1..n on exactly one host, or HostsError."""
        placed = sorted(a for h in self.hosts for a in h.agents)
        if placed != list(range(1, n + 1)):
            raise HostsError(f"{self.source}: hosts.agents: the scenario has agents 1..{n}, the hosts place {placed}")


def load_hosts(path: str | Path) -> HostsPlan:
    """Read and validate a hosts file (format in this module's docstring)."""
    source = str(path)
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise HostsError(f"{source}: cannot read: {exc}")
    except tomllib.TOMLDecodeError as exc:
        raise HostsError(f"{source}: TOML syntax error: {exc}")
    top = TableReader(data, "", source, HostsError)
    port = top.integer("port", 7447, low=1)
    if port > 65535:
        raise top.fail("port", f"expected a TCP port, got {port}")
    subnet = top.string("subnet", "10.77.0.0/24")
    try:
        ipaddress.ip_network(subnet)
    except ValueError as exc:
        raise top.fail("subnet", str(exc))
    tls = _optional_path(top, "tls", "the path of a `zflock secure` folder")
    if tls is not None and not (tls / "router.json5").is_file():
        raise top.fail("tls", f"{tls} has no router.json5 (write it with zflock secure)")
    ssh_config = _optional_path(top, "ssh_config", "the path of an ssh client config file")
    if ssh_config is not None and not ssh_config.is_file():
        raise top.fail("ssh_config", f"expected the path of an ssh client config file, got {top.get('ssh_config')!r}")
    if not top.get("hosts"):
        raise top.fail("hosts", "expected a non-empty array of [[hosts]] tables")
    hosts = [_host(row, tls is not None) for row in top.tables("hosts")]
    top.reject_unknown()
    for key in ("router", "world"):
        count = sum(getattr(h, key) for h in hosts)
        if count != 1:
            raise top.fail("hosts", f"exactly one host must have {key} = true, {count} do")
    for key in ("name", "address"):
        values = [getattr(h, key) for h in hosts]
        if len(set(values)) != len(values):
            raise top.fail("hosts", f"two hosts have the same {key}")
    plan = HostsPlan(source, port, subnet, tuple(hosts), tls, ssh_config)
    if tls is not None:
        try:
            listening = json.loads(zenoh.Config.from_file(str(tls / "router.json5")).get_json("listen/endpoints"))
        except (zenoh.ZError, ValueError) as exc:
            raise top.fail("tls", f"{tls}/router.json5: {exc}")
        if plan.router_endpoint not in listening:
            raise top.fail("tls", f"{tls}/router.json5 listens on {listening}, not {plan.router_endpoint} "
                                  "(zflock secure --address ADDRESS --port PORT writes it)")
    return plan


def _optional_path(top: TableReader, key: str, what: str) -> Path | None:
    """The file's optional path ``key``, relative to the hosts file, resolved."""
    if not top.has(key):
        return None
    value = top.get(key)
    if not isinstance(value, str) or not value:
        raise top.fail(key, f"expected {what}, got {value!r}")
    return (Path(top.source).parent / value).resolve()


def _host(row: TableReader, tls: bool) -> Host:
    """One checked ``[[hosts]]`` table."""
    name = row.string("name")
    if not name:
        raise row.fail("name", "must not be empty")
    address = row.string("address")
    try:
        ipaddress.IPv4Address(address)
    except ValueError:
        raise row.fail("address", f"expected an IPv4 address, got {address!r}")
    agents = tuple(row.ids("agents", None)) if row.has("agents") else ()
    router, world = row.boolean("router", False), row.boolean("world", False)
    mode = row.string("mode", "client", MODES)
    if tls and mode == "peer":
        raise row.fail("mode", "peer links would bypass the router's access control: use client with tls")
    remote = {key: row.get(key) for key in ("ssh_host", "venv")}
    for key, value in remote.items():
        if value is not None and (not isinstance(value, str) or not value):
            raise row.fail(key, f"expected a non-empty string, got {value!r}")
    row.reject_unknown()
    return Host(name, address, router, world, agents, mode, **remote)


def host_commands(
    plan: HostsPlan, scenario_source: str, run_id: str, scenario: Scenario, out: str
) -> dict[str, list[tuple[str, list[str]]]]:
    """Per host, its processes as (role, ``python`` arguments), the router first."""
    commands = {}
    for h in plan.hosts:
        cmds = []
        if h.router:
            listen = (["--config", str(plan.tls / "router.json5")] if plan.tls
                      else ["--listen", f"tcp/{h.address}:{plan.port}"])
            cmds.append(("router", ["-m", "zflock.tools.router", *listen]))
        if h.world:
            world = ["-m", "zflock.world", "--scenario", scenario_source, "--seed", str(scenario.seed), "--out", out,
                     "--run-id", run_id, "--clock", scenario.clock]
            cmds.append(("world", world + _zenoh_args(plan, h, "world")))
        for i in h.agents:
            cmds.append((f"agent {i}", ["-m", "zflock.agent", "--id", str(i), "--run-id", run_id,
                                        *_zenoh_args(plan, h, f"agent-{i}")]))
        commands[h.name] = cmds
    return commands


def _zenoh_args(plan: HostsPlan, host: Host, identity: str) -> list[str]:
    if plan.tls:  # the identity's own certificate; its json5 keeps it a client
        return ["--connect", plan.router_endpoint, "--zenoh-config", str(plan.tls / f"{identity}.json5")]
    args = ["--mode", host.mode, "--connect", plan.router_endpoint]
    if host.mode == "peer":
        args += ["--listen", f"tcp/{host.address}:0"]
    return args


def print_commands(plan: HostsPlan, scenario_source: str, run_id: str, scenario: Scenario) -> str:
    """The commands to run on each real machine, router host first, as shell text."""
    commands = host_commands(plan, scenario_source, run_id, scenario, f"runs/{run_id}")
    lines = [f"# run {run_id}: start the router first, then the world and the agents (any order)"]
    for h in sorted(plan.hosts, key=lambda h: not h.router):
        lines.append(f"\n# on {h.name} ({h.address})")
        lines.extend(" ".join(_as_zflock(role, args)) for role, args in commands[h.name])
    return "\n".join(lines) + "\n"


def _as_zflock(role: str, args: list[str]) -> list[str]:
    """``python -m X ...`` arguments as the equivalent ``zflock`` command line."""
    if role == "world":  # -m world --scenario SRC ...
        return ["zflock", "world", args[3], *args[4:]]
    return ["zflock", role.split()[0], *args[2:]]


def launch_hosts(
    scenario: Scenario,
    scenario_source: str,
    out: Path,
    plan: HostsPlan,
    *,
    run_id: str | None = None,
    python: str = sys.executable,
) -> RunResult:
    """Run ``scenario`` with one network namespace per host of ``plan``; returns at the end.

    Every process is ended on success, failure and Ctrl-C, and every namespace removed.
    """
    plan.check_agents(scenario.n)
    run_id = run_id or new_run_id()
    claim_run_folder(out, out, run_id)  # as the caller claimed it for this run, or a fresh one (RunFolderError)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    me = str(os.getpid())
    start = time.perf_counter()
    children: list[Child] = []
    failure = ""
    commands = host_commands(plan, scenario_source, run_id, scenario, str(out))

    def spawn(prefix: list[str], role: str, args: list[str], stdout=None) -> Child:
        name = role.replace(" ", "_")
        log = logs / f"{name}.log"
        with open(log, "wb") as err, open(logs / f"{name}.out", "wb") as sink:
            popen = subprocess.Popen(
                [*prefix, python, *args, "--parent-pid", me],
                stdout=stdout or sink, stderr=err, start_new_session=True,
            )
        children.append(Child(role, popen, log))
        return children[-1]

    try:
        with NetnsLab([(h.name, h.address) for h in plan.hosts], plan.subnet) as lab:
            try:
                (_, router_args), *_ = commands[plan.router.name]
                router = spawn(lab.exec_prefix(plan.router.name), "router", router_args, stdout=subprocess.PIPE)
                failure = wait_router(router)
                if not failure:
                    for h in plan.hosts:
                        for role, args in commands[h.name]:
                            if role != "router":
                                spawn(lab.exec_prefix(h.name), role, args)
                    world = next(c for c in children if c.role == "world")
                    # The launcher is outside every namespace: no status stream, exits only.
                    failure = _supervise(children, world, queue.SimpleQueue(), Codec(run_id, scenario.n_estimates), None, [router])
            except KeyboardInterrupt:
                failure = "interrupted (Ctrl-C): every process of the run was ended"
            finally:
                _end_all(children)
                for c in children:
                    if c.popen.stdout is not None:
                        c.popen.stdout.close()
    except NetnsError as exc:
        failure = failure or f"network namespaces: {exc}"
    return _finish(out, scenario, children, failure, time.perf_counter() - start)


def wait_router(router: Child) -> str:
    """'' once the router printed its ready line, else what went wrong."""
    deadline = time.monotonic() + ROUTER_READY_TIMEOUT_S
    pipe = router.popen.stdout
    line = b""
    while time.monotonic() < deadline:
        readable, _, _ = select.select([pipe], [], [], max(0.0, deadline - time.monotonic()))
        if not readable:
            break
        chunk = os.read(pipe.fileno(), 4096)
        if not chunk:
            break
        line += chunk
        if READY_LINE.encode() in line:
            return ""
    rc = router.popen.poll()
    detail = router.last_error_line()
    return f"router (pid {router.popen.pid}) not listening" + (f" (exit code {rc})" if rc is not None else "") + (
        f": {detail}" if detail else ""
    )
