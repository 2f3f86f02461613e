"""Helpers and values the tests share: the project's live processes, short scenarios, the
installed ``zflock`` command. Tests import them from here (never from one another)."""

from __future__ import annotations

import itertools
import os
import shutil
import sys
import threading
from pathlib import Path

from zflock.agent.process import AgentError, run_agent
from zflock.agent.seam import MemoryTransport
from zflock.agent.wire import Keys
from zflock.world.process import WorldError, run_world
from zflock.world.scenario import Scenario

# the series a distributed lockstep run must reproduce bit for bit
EXACT = ("poses", "inputs", "heading_errors", "estimates", "distance_errors", "observer_errors")
# the installed command of this interpreter's environment
ZFLOCK = shutil.which("zflock", path=str(Path(sys.executable).parent)) or "zflock"
# a 2 s paper-flocking scenario file
SHORT = Path(__file__).with_name("short.toml")


def project_processes(parent: int | None = None) -> list[str]:
    """``"pid: command line"`` of live processes started with ``--parent-pid parent``
    (default: this test session), i.e. the children of a launcher that is still counted.
    Agents forked by a zygote carry the zygote's command line (see :func:`pid_of`)."""
    wanted = [str(os.getpid() if parent is None else parent)]
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            args = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        words = [a.decode(errors="replace") for a in args if a]
        if "--parent-pid" in words and words[words.index("--parent-pid") + 1 :][:1] == wanted:
            found.append(f"{entry.name}: {' '.join(words)}")
    return found


def with_ctrl_c(command: list[str]) -> list[str]:
    """``command`` run with SIGINT at its default, so Ctrl-C (SIGINT) reaches it as it does
    from a terminal: a process started from a background job inherits SIGINT ignored, and a
    test interrupting it would wait for nothing. The command replaces the wrapper (same pid)."""
    reset = "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); os.execvp(sys.argv[1], sys.argv[1:])"
    return [sys.executable, "-c", reset, *command]


def tcp_sockets(pid: int) -> dict[str, set]:
    """The IPv4 TCP sockets process ``pid`` holds, from /proc (its socket inodes matched in
    /proc/PID/net/tcp): ``listen``, the local ports it listens on, and ``established``,
    (local port, remote port) of each connection."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found: dict[str, set] = {"listen": set(), "established": set()}
    for line in Path(f"/proc/{pid}/net/tcp").read_text().splitlines()[1:]:
        fields = line.split()
        local, remote, state, inode = int(fields[1].split(":")[1], 16), int(fields[2].split(":")[1], 16), fields[3], fields[9]
        if inode not in inodes:
            continue
        if state == "0A":
            found["listen"].add(local)
        elif state == "01":
            found["established"].add((local, remote))
    return found


def children_of(parent: int) -> list[int]:
    """Pids of the live processes a launcher with pid ``parent`` started."""
    return [int(line.split(":", 1)[0]) for line in project_processes(parent)]


def role_of(pid: int) -> str | None:
    """The role (``world``, ``zygote``, ``agent I``) of a launcher's child, from the log its
    stderr goes to (``logs/agent_I.log``); None when that cannot be read."""
    try:
        log = Path(os.readlink(f"/proc/{pid}/fd/2"))
    except OSError:
        return None
    return log.stem.replace("_", " ") if log.suffix == ".log" else None


def pid_of(role: str, parent: int | None = None) -> int:
    """The pid of the live child ``role`` (see :func:`role_of`) of launcher ``parent``
    (default: this test session)."""
    found = [pid for pid in children_of(os.getpid() if parent is None else parent) if role_of(pid) == role]
    assert found, f"no {role} running"
    return found[0]


def shortened(scenario: Scenario, duration: float, **changes) -> Scenario:
    return scenario.with_changes(duration=duration, **changes)


def launch_controlled(scenario: Scenario, source: Path, out: Path, control):
    """``launch_run`` with ``control(first_status)`` run in a thread once the run reports
    its first status (e.g. to send ``zflock fault`` requests); returns the RunResult after
    both ended, and raises what ``control`` raised."""
    import threading

    from zflock.tools.launcher import launch_run

    threads, errors = [], []

    def guarded(status: dict) -> None:
        try:
            control(status)
        except Exception as exc:  # raised in the test's thread below
            errors.append(exc)

    def on_status(status: dict) -> None:
        if not threads:
            threads.append(threading.Thread(target=guarded, args=(status,)))
            threads[0].start()

    result = launch_run(scenario, str(source), out, on_status=on_status)
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return result


def fake_bench_run(rate: float) -> dict:
    """What one ceiling or real run of the bench reports, with fixed numbers and ``rate`` ticks/s."""
    cpu = dict.fromkeys(
        ("wall_ms", "world_ms", "world_main_thread_ms", "agent_ms", "agent_main_thread_ms", "all_processes_ms",
         "machine_share"), 1.0
    )
    return {
        "ticks_per_s": rate,
        "ready_s": 1.0,
        "launch_to_ready_s": 2.0,
        "loop_wall_s": 1.0,
        "wall_s": 2.0,
        "agent_peak_rss_mb": {"median": 40.0, "max": 41.0},
        "cpu_per_tick": cpu,
        "message_bytes": {"sense": 1.0, "estimate": 1.0, "command": 1.0},
    }


def fixed_bench_runs(monkeypatch) -> None:
    """Replace the bench's runs by fixed numbers: bare 400, 500, 600 (over and over), ceiling 100, 200, 300 and
    real 50, 60, 240 ticks/s in turn, the first real attempt failing; every ablation step
    (bare with a stack) 250; reference 1000 and vectorised 5000; standalone agents 45 MB."""
    import zflock.tools.bench as bench
    import zflock.tools.bench_probes as bench_probes

    rates = {"bare": itertools.cycle([400.0, 500.0, 600.0]), "ceiling": iter([100.0, 200.0, 300.0]),
             "real": iter([50.0, 60.0, 240.0])}
    failures = iter([True, False, False, False])

    def real(scenario, source, folder):
        if next(failures):
            raise bench.BenchError("spurious failure")
        return fake_bench_run(next(rates["real"]))

    monkeypatch.setattr(bench, "ceiling_once", lambda s, src, folder: fake_bench_run(next(rates["ceiling"])))
    monkeypatch.setattr(bench, "real_once", real)
    monkeypatch.setattr(
        bench, "bare_once",
        lambda s, src, folder, stack=None: fake_bench_run(250.0 if stack else next(rates["bare"])),
    )
    standalone = {"median": 45.0, "max": 45.0}
    figures = {"peak_rss_mb": standalone, "image_peak_rss_mb": standalone, "parse_peak_rss_mb": standalone,
               "pss_mb": standalone, "agents_with_numpy": 0}
    monkeypatch.setattr(bench_probes, "standalone_agents", lambda s, src, folder, realtime=None: {
        "n": s.n, "command": "fixed", **figures, "realtime": {"n": s.n, **figures}})
    monkeypatch.setattr(bench, "reference_once", lambda s: {"ticks_per_s": 1000.0, "wall_s": 0.1})
    monkeypatch.setattr(bench, "vectorised_once", lambda s: {"ticks_per_s": 5000.0, "wall_s": 0.02})


def run_in_memory(scenario, run_id: str, bus, *, repeats: bool = True, delay_command=None, silence_s: float = 10.0):
    """World and agents of ``scenario`` on ``bus``; ``delay_command(agent, payload)`` runs before
    each command is put (a slow agent); ``silence_s`` is the world's silence timeout (the
    agents wait 10 s). Returns (world metrics or its error, agent reports, agent errors)."""
    reports, errors = {}, []

    def agent(i: int) -> None:
        transport = MemoryTransport(bus)
        if delay_command is not None:
            publisher = transport.publisher

            def slow_publisher(key: str):
                put = publisher(key)
                return (lambda payload: (delay_command(i, payload), put(payload))) if key == Keys(run_id).command(i) else put

            transport.publisher = slow_publisher
        try:
            reports[i] = run_agent(scenario.agent_config(i, run_id), transport, silence_timeout_s=10.0,
                                   repeats=repeats)
        except AgentError as exc:
            errors.append(str(exc))
        finally:
            transport.close()

    threads = [threading.Thread(target=agent, args=(i,), daemon=True) for i in range(1, scenario.n + 1)]
    for t in threads:
        t.start()
    world = MemoryTransport(bus)
    try:
        result = run_world(scenario, world, run_id, None, departure_timeout_s=10.0, silence_timeout_s=silence_s,
                           repeats=repeats)
    except WorldError as exc:
        result = exc
    finally:
        world.close()
        for t in threads:
            t.join(timeout=20.0)
    return result, reports, errors
