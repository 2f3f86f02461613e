"""The live Foxglove view: the raw log's records as export rows, and a real run served over
the Foxglove WebSocket protocol to a WebSocket client of the test that subscribes and
decodes (JSON by hand, protobuf from the schema the server advertises)."""

from __future__ import annotations

import asyncio
import base64
import json
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from tests.support import shortened
from tests.runs import short_reference_run
from zflock.tools.foxglove_live import row_from_record, scenario_of
from zflock.tools.mcap_export import McapError
from zflock.tools.reference import run_reference
from zflock.world.model import WorldModel
from zflock.world.scenario_file import load_scenario

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")
SHORT = Path(__file__).parent / "short.toml"


def _records(folder: Path) -> list[dict]:
    with open(folder / "log.msgpack", "rb") as f:
        return list(msgpack.Unpacker(f, raw=False))


def _series(folder: Path) -> dict:
    with np.load(folder / "series.npz") as data:
        return {k: data[k] for k in data.files}


def _rows(folder: Path) -> list[dict]:
    scenario = scenario_of(folder)
    model = WorldModel(scenario)
    return [row_from_record(scenario, model, r) for r in _records(folder)]


def test_log_records_become_the_rows_of_the_series_flocking(tmp_path):
    folder = short_reference_run(tmp_path / "run", duration=0.5)
    rows, s = _rows(folder), _series(folder)
    assert len(rows) == s["t"].size
    for name in ("poses", "inputs", "heading_errors", "distance_errors", "v0", "observer_errors"):
        np.testing.assert_allclose(np.stack([r[name] for r in rows]), s[name], rtol=0, atol=1e-15, err_msg=name)


def test_log_records_become_the_rows_of_the_series_target(tmp_path):
    folder = tmp_path / "run"
    run_reference(shortened(load_scenario("paper-target"), 0.5), folder)
    rows, s = _rows(folder), _series(folder)
    for name in ("poses", "target", "target_errors", "target_offset_estimate_errors"):
        np.testing.assert_allclose(np.stack([r[name] for r in rows]), s[name], rtol=0, atol=1e-15, err_msg=name)
    assert "target_velocity_estimate_errors" not in rows[0]  # the log has no v_T
    assert all(isinstance(r["inside_hull"], bool) for r in rows)


def test_a_folder_without_a_scenario_is_refused(tmp_path):
    with pytest.raises(McapError, match="not a run folder"):
        scenario_of(tmp_path)
    with pytest.raises(McapError, match="no such run folder"):
        scenario_of(tmp_path / "missing")


def _protobuf_class(channel: dict):
    """The message class of a channel from the FileDescriptorSet the server advertised."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for file in descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"])).file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def _watch(url: str, last_ns: int, timeout_s: float) -> tuple[dict, dict]:
    """Subscribe to every channel; collect until each has the message of log time ``last_ns``
    (the last tick): ({topic: channel}, {topic: [(ns, payload)]})."""
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        channels: dict[int, dict] = {}
        while len(channels) < 10:  # short.toml: 5 agents, edges, formation, v0, scene, poses
            message = json.loads(await asyncio.wait_for(ws.recv(), timeout_s))
            if message["op"] == "advertise":
                channels |= {c["id"]: c for c in message["channels"]}
        by_sub = dict(enumerate(channels.values()))
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": sub, "channelId": c["id"]} for sub, c in by_sub.items()]}))
        got: dict[str, list] = {c["topic"]: [] for c in channels.values()}
        deadline = time.monotonic() + timeout_s
        while not all(v and v[-1][0] == last_ns for v in got.values()):
            frame = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
            if isinstance(frame, bytes):
                opcode, sub, ns = struct.unpack_from("<BIQ", frame)
                assert opcode == 1  # message data
                got[by_sub[sub]["topic"]].append((ns, frame[13:]))
        return {c["topic"]: c for c in channels.values()}, got


@pytest.mark.processes
@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_a_running_run_is_served_to_a_websocket_client(tmp_path, clock):
    folder = tmp_path / "run"
    cli = [sys.executable, "-m", "zflock.tools.cli"]
    run = subprocess.Popen([*cli, "run", str(SHORT), "--clock", clock, "--out", str(folder)], stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True)
    view = None
    try:
        deadline = time.monotonic() + 60
        while not (folder / "scenario.toml").exists():  # the run writes it before it starts
            assert run.poll() is None and time.monotonic() < deadline, "the run did not start"
            time.sleep(0.05)
        view = subprocess.Popen([*cli, "view", "--foxglove", str(folder), "--port", "0"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        line = view.stdout.readline()
        found = re.search(r"ws://127\.0\.0\.1:\d+", line)
        assert found, line + view.stderr.read()
        url = found.group()
        scenario = load_scenario(str(SHORT))
        ticks = scenario.ticks
        channels, got = asyncio.run(_watch(url, round((ticks - 1) * scenario.dt * 1e9), timeout_s=90))
        assert run.wait(timeout=60) == 0, run.stderr.read()
        assert "run ended: " + str(ticks) in view.stdout.readline()
    finally:
        for proc in (view, run):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        stuck = []
        for proc in (p for p in (view, run) if p is not None):
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()  # no process outlives the test, also when it fails
                proc.wait()
                stuck.append(proc.args)
        assert not stuck, f"still running 20 s after SIGINT: {stuck}"
    assert view.returncode == 0

    s = _series(folder)
    stamps = np.round(s["t"] * 1e9).astype(np.int64)
    # Live: a channel streams from when the client's subscription to it is in place (the
    # client subscribes to all at once, the server takes them one by one while the view
    # already streams), so each channel has the ticks from some tick on to the last one,
    # each once, in order; compared with series.npz tick by tick.
    first = {}
    for topic, messages in got.items():
        ns = np.array([n for n, _ in messages])
        first[topic] = ticks - ns.size
        assert ns.size >= ticks // 2, (topic, ns.size)
        np.testing.assert_array_equal(ns, stamps[first[topic]:], err_msg=topic)
    k = first["/edges"]
    edges = [json.loads(p) for _, p in got["/edges"]]
    for e, (i, j) in enumerate(s["edges"]):
        np.testing.assert_allclose([m[f"e_{i}_{j}_m"] for m in edges], s["distance_errors"][k:, e], rtol=0, atol=1e-15)
    k = first["/agent_3"]
    agent = [json.loads(p) for _, p in got["/agent_3"]]
    heading = np.array([np.nan if m["heading_error_rad"] is None else m["heading_error_rad"] for m in agent])
    np.testing.assert_array_equal(heading, s["heading_errors"][k:, 2])
    observer = np.array([np.nan if m["observer_error_mps"] is None else m["observer_error_mps"] for m in agent])
    np.testing.assert_allclose(observer, np.linalg.norm(s["observer_errors"][k:, 2], axis=1), rtol=0, atol=1e-15)
    k = first["/poses"]
    poses = _protobuf_class(channels["/poses"])
    xy = np.array([[[p.position.x, p.position.y] for p in poses.FromString(b).poses] for _, b in got["/poses"]])
    np.testing.assert_array_equal(xy, s["poses"][k:, :, :2])


def _one_error_line(result, text: str) -> None:
    assert result.exit_code == 2, result.output
    assert text in result.output and len(result.output.strip().splitlines()) == 1, result.output


def test_view_arguments_are_checked_with_one_line_and_exit_2(tmp_path):
    from typer.testing import CliRunner

    from zflock.tools.cli import app

    runner = CliRunner()
    _one_error_line(runner.invoke(app, ["view", "--foxglove"]), "--foxglove needs the run folder")
    _one_error_line(runner.invoke(app, ["view", "--foxglove", str(tmp_path)]), "not a run folder (no scenario.toml)")
    _one_error_line(runner.invoke(app, ["view"]), "give --connect and --run-id")


def test_a_port_in_use_is_one_line_and_exit_2(tmp_path):
    import socket

    from typer.testing import CliRunner

    from zflock.tools.cli import app

    folder = short_reference_run(tmp_path / "run", duration=0.2)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        result = CliRunner().invoke(app, ["view", "--foxglove", str(folder), "--port", str(taken.getsockname()[1])])
    assert result.exit_code == 2 and "Address already in use" in result.output, result.output


def test_without_the_sdk_the_mcap_export_names_the_extra(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from zflock.tools.cli import app

    folder = short_reference_run(tmp_path / "run", duration=0.2)
    monkeypatch.setitem(sys.modules, "foxglove", None)
    result = CliRunner().invoke(app, ["export", str(folder), "--format", "mcap"])
    _one_error_line(result, "pip install 'zflock[viewing]'")
    assert not (folder / "export").exists()
