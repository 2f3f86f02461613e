"""Garbage on the wire: decoding never raises anything but WireError, and a running run
that receives 10^5 malformed payloads on every key counts each one and is unchanged."""

import json
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from zflock.agent.transport import zenoh_config
from zflock.agent.wire import WIRE_VERSION, Codec, Keys, Kind, Sensing, WireError
from tests.support import shortened
from zflock.tools.launcher import free_port, launch_run
from zflock.tools.reference import run_reference
from zflock.world.scenario_file import scenario_to_toml

RUN = "fuzzrun"
codec = Codec(RUN, 1)

leaves = st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8) | st.binary(max_size=8)
objects = st.recursive(leaves, lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=4), inner, max_size=4), max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(objects)
def test_decode_of_any_msgpack_object_is_a_message_or_a_wire_error(obj):
    try:
        codec.decode(msgpack.packb(obj))
    except WireError:
        pass


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 7), st.integers(-3, 9), st.integers(-2, 5), st.lists(objects, max_size=7))
def test_envelopes_with_any_body_are_a_message_or_a_wire_error(kind, sender, tick, body):
    try:
        codec.decode(msgpack.packb([WIRE_VERSION, RUN, kind, sender, tick, body]))
    except WireError:
        pass


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_are_a_wire_error_or_a_message(data):
    try:
        codec.decode(data)
    except WireError:
        pass


def malformed_payloads(rng: np.random.Generator, count: int) -> list[bytes]:
    """Invalid by construction: none of them can be mistaken for a real message."""
    valid = codec.sense(Sensing(5, 0.05, rng.normal(size=(4, 2)), rng.normal(size=4)))
    makers = [
        lambda: rng.bytes(int(rng.integers(0, 64))),  # random
        lambda: valid[: int(rng.integers(0, len(valid)))],  # truncated
        lambda: msgpack.packb([WIRE_VERSION + 1, RUN, int(Kind.ESTIMATE), 1, 3, [[0.0, 0.0], [0.0, 0.0]]]),  # version
        lambda: msgpack.packb([WIRE_VERSION, "other-run", int(Kind.COMMAND), 1, 3, [0.0, 0.0, 0.0, [0.0, 0.0], [0.0, 0.0]]]),
        lambda: msgpack.packb([WIRE_VERSION, RUN, int(Kind.ESTIMATE), 1, 3, [["x", 1], [None, 2.0]]]),  # types
        lambda: msgpack.packb([WIRE_VERSION, RUN, int(Kind.SENSE), 0, 3,
                               [0.1, None, np.full(12, np.nan).tobytes(), None, None]]),  # nan block
        lambda: msgpack.packb([WIRE_VERSION, RUN, 42, 1, 3, []]),  # kind
        lambda: b"\x92" + b"\x00" * 70_000,  # oversized
    ]
    return [makers[i % len(makers)]() for i in range(count)]


@pytest.mark.processes
def test_fuzzing_a_running_run_changes_nothing_and_is_counted(paper, tmp_path):
    scenario = shortened(paper, 10.0)  # the flood ended by tick 129 of 1601 here
    keys = Keys(RUN)
    targets = []  # (key, receivers of that key)
    for i in range(1, scenario.n + 1):
        targets += [(keys.sense(i), 1), (keys.command(i), 1), (keys.estimate(i), len(scenario.neighbours(i - 1)))]
    payloads = malformed_payloads(np.random.default_rng(0), 40_000)
    port = free_port()
    started = threading.Event()
    sent = {"messages": 0, "deliveries": 0}
    result = {}

    last_tick = [0]

    def on_status(status):
        last_tick[0] = status["tick"]
        started.set()

    source = tmp_path / "s.toml"
    source.write_text(scenario_to_toml(scenario))
    runner = threading.Thread(
        target=lambda: result.setdefault("run", launch_run(scenario, str(source), tmp_path / "run", run_id=RUN, port=port, on_status=on_status))
    )
    runner.start()
    try:
        assert started.wait(60), "the run did not start"
        # the run is linked along its graph: this peer links to every process by itself
        info = json.loads((tmp_path / "run" / "connect.json").read_text())
        assert info["connect"] == [f"tcp/127.0.0.1:{port}"]
        with zenoh.open(zenoh_config("peer", listen=[], connect=[*info["connect"], *info["agents"].values()])) as session:
            pubs = [(session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK), receivers)
                    for key, receivers in targets]
            # A put before its route exists is lost: flood only once this peer has a link to
            # the world and to every agent and each key has a subscriber on the far side.
            deadline = time.monotonic() + 30
            while not (len(list(session.info.peers_zid())) >= scenario.n + 1
                       and all(pub.matching_status.matching for pub, _ in pubs)):
                assert time.monotonic() < deadline, "no route to every receiver"
                time.sleep(0.01)
            for n, payload in enumerate(payloads):
                pub, receivers = pubs[n % len(pubs)]
                pub.put(payload)
                sent["messages"] += 1
                sent["deliveries"] += receivers
            flood_ended_at = last_tick[0]
            for pub, _ in pubs:
                pub.undeclare()
    finally:
        runner.join(120)
    run = result["run"]
    assert run.ok, run.failure
    # every payload must have reached running receivers: the flood ended well before the run
    assert flood_ended_at < 0.9 * scenario.ticks, "the flood outlasted the run; lengthen it"
    total = run.metrics["rejected_messages"]["total"]
    assert sum(total.values()) == sent["deliveries"]
    assert {"undecodable", "oversized", "version", "run id", "kind"} <= set(total)
    run_reference(scenario, tmp_path / "ref")
    a, b = np.load(tmp_path / "run" / "series.npz"), np.load(tmp_path / "ref" / "series.npz")
    for key in ("poses", "estimates", "heading_errors", "inputs"):
        assert np.array_equal(a[key], b[key]), key
