import math
import struct
from dataclasses import replace

import msgpack
import numpy as np
import pytest

from zflock.agent.wire import WIRE_VERSION, Codec, Command, Estimate, Keys, Kind, Sensing, WireError


def floats(*values: float) -> bytes:
    """A float block as the wire spells it: little-endian IEEE doubles."""
    return struct.pack(f"<{len(values)}d", *values)


def envelope(kind: int, sender: int, body: list) -> bytes:
    return msgpack.packb([WIRE_VERSION, "run1", kind, sender, 0, body], use_bin_type=True)


def test_a_float_block_is_little_endian_doubles_in_c_order(codec):
    """The bytes of an estimate, spelled out by hand (K = 1): x^ then the velocity."""
    payload = codec.estimate(Estimate(2, 7, np.array([[0.5, -1.0]]), np.array([0.25, 3.0])))
    expected = msgpack.packb([WIRE_VERSION, "run1", int(Kind.ESTIMATE), 2, 7, [floats(0.5, -1.0, 0.25, 3.0)]],
                             use_bin_type=True)
    assert payload == expected


@pytest.fixture
def codec():
    return Codec("run1", 1)


def test_keys_are_per_run():
    k = Keys("run1")
    assert k.sense(3) == "zflock/run1/sense/3"
    assert k.estimate(2) == "zflock/run1/est/2"
    assert k.command(1) == "zflock/run1/cmd/1"
    assert Keys.channel_of(k.estimate(2)) == "est"


def test_the_agent_of_a_per_agent_key():
    k = Keys("run1")
    assert [Keys.agent_of(k.alive_agent(i)) for i in (1, 12)] == [1, 12]
    assert Keys.agent_of("zflock/run1/alive/agent/7") == 7


def test_process_status_keys_and_roles_of_any_run():
    keys = Keys("r1")
    assert keys.process_status("agent 3") == "zflock/r1/ps/agent/3" and keys.process_status("world") == "zflock/r1/ps/world"
    assert (Keys.process_status_of_any_run(), Keys.alive_of_any_run()) == ("zflock/*/ps/**", "zflock/*/alive/**")
    assert Keys.role_of(keys.process_status("agent 3")) == "agent 3" == Keys.role_of(keys.alive_agent(3))
    assert Keys.role_of(keys.alive_world()) == "world" and Keys.role_of(keys.sense(3)) == ""


def test_sensing_round_trip_is_exact(codec):
    s = Sensing(3, 0.03, np.array([[0.1, 1 / 3], [-2.0, 1e-300]]), np.array([math.pi, -0.5]), 0.25, np.array([[0.1, 0.2]]), None)
    kind, sender, tick, got = codec.decode(codec.sense(s))
    assert (kind, sender, tick) == (Kind.SENSE, 0, 3)
    np.testing.assert_array_equal(got.rel_positions, s.rel_positions)
    np.testing.assert_array_equal(got.rel_headings, s.rel_headings)
    np.testing.assert_array_equal(got.references, s.references)
    assert got.compass == 0.25 and got.reference_rate is None


def test_estimate_and_command_round_trip(codec):
    e = Estimate(4, 10, np.array([[0.1, -0.2]]), np.array([1 / 7, 2.0]))
    _, sender, tick, got = codec.decode(codec.estimate(e))
    assert (sender, tick) == (4, 10)
    np.testing.assert_array_equal(got.estimates, e.estimates)
    np.testing.assert_array_equal(got.velocity, e.velocity)
    c = Command(2, 5, 0.1, -0.3, 0.01, np.array([1.0, 2.0]), np.array([[3.0, 4.0]]))
    _, _, _, got = codec.decode(codec.command(c))
    assert (got.v, got.w, got.theta_tilde) == (0.1, -0.3, 0.01)
    np.testing.assert_array_equal(got.estimates, c.estimates)


def test_control_messages(codec):
    assert codec.decode(codec.ready(3, 1234))[::3] == (Kind.READY, 1234)
    assert codec.decode(codec.stop(9, "end of run"))[3] == "end of run"
    assert codec.decode(codec.hello(2))[:3] == (Kind.HELLO, 2, -1)


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"\xc1", "undecodable"),
        (msgpack.packb({"a": 1}), "not an envelope"),
        (msgpack.packb([WIRE_VERSION + 1, "run1", 4, 1, 0, []]), "version"),
        (msgpack.packb([WIRE_VERSION, "other", 4, 1, 0, []]), "run id"),
        (msgpack.packb([WIRE_VERSION, "run1", 99, 1, 0, []]), "kind"),
        (msgpack.packb([WIRE_VERSION, "run1", 4, -1, 0, []]), "header"),
        (envelope(4, 1, [floats(0.1, 0.2, 0.3)]), "wrong vector length"),  # K = 1: 4 doubles
        (envelope(4, 1, [floats(0.1, 0.2, 0.3, 0.0, 0.0)]), "wrong vector length"),
        (envelope(4, 1, [floats(0.1, float("nan"), 0.0, 0.0)]), "non-finite"),
        (envelope(4, 1, [floats(0.1, float("-inf"), 0.0, 0.0)]), "non-finite"),
        (envelope(4, 1, [floats(1e308, 1e308, 0.0, 0.0)]), "non-finite"),  # a sum past any physical magnitude
        (envelope(4, 1, [floats(0.1, 0.2, 0.3, 0.0)[:-1]]), "wrong vector length"),  # not whole doubles
        (envelope(4, 1, [[0.1, 0.2, 0.3, 0.0]]), "not a float block"),
        (envelope(4, 1, [1]), "not a float block"),
        (envelope(4, 1, [floats(0.0, 0.0), floats(0.0, 0.0)]), "estimate body"),
        (envelope(5, 1, [floats(*[0.0] * 6), None]), "wrong vector length"),  # a command of K = 1 has 7
        (envelope(3, 0, [0.0, None, floats(0.0, 0.0), None, None, None, None]), "wrong vector length"),  # 3 per neighbour
        (envelope(3, 0, [0.0, None, floats(*[0.0] * 3), floats(0.0), None, None, None]), "wrong vector length"),  # 2 K refs
        (envelope(3, 0, [0.0, None, floats(*[0.0] * 3), None]), "sense body"),
        (msgpack.packb([WIRE_VERSION, "run1", 2, 1, -1, ["pid"]]), "ready body"),
        (b"\x00" * 70000, "oversized"),
    ],
)
def test_bad_payloads_are_rejected_with_a_reason(codec, payload, reason):
    with pytest.raises(WireError, match=reason):
        codec.decode(payload)


def test_truncated_messages_are_rejected(codec):
    good = codec.sense(Sensing(1, 0.01, np.zeros((2, 2)), np.zeros(2)))
    for cut in range(len(good)):
        with pytest.raises(WireError):
            codec.decode(good[:cut])


def test_heartbeat_and_agent_lost_round_trip_and_bad_bodies_are_rejected():
    import msgpack

    codec = Codec("r1", 1)
    assert codec.decode(codec.heartbeat(4)) == (Kind.HEARTBEAT, 4, -1, None)
    assert codec.decode(codec.agent_lost(3, 111, "frozen")) == (Kind.AGENT_LOST, 0, 111, (3, "frozen"))
    for body in ([0, "why"], ["3", "why"], [3, 7], [3]):
        with pytest.raises(WireError, match="agent_lost body"):
            codec.decode(msgpack.packb([WIRE_VERSION, "r1", int(Kind.AGENT_LOST), 0, 5, body]))
    keys = Keys("r1")
    assert (keys.agent_beat(2), keys.world_beat()) == ("zflock/r1/beat/agent/2", "zflock/r1/beat/world")


def test_proximity_walls_and_nominal_round_trip(codec):
    s = Sensing(3, 0.03, np.zeros((1, 2)), np.zeros(1), proximity=np.array([[0.1, -0.2, 3.0], [1 / 3, 0.5, -1.0]]),
                walls=np.array([[0.0, 1.0, 0.25]]))
    _, _, _, got = codec.decode(codec.sense(s))
    np.testing.assert_array_equal(got.proximity, s.proximity)
    np.testing.assert_array_equal(got.walls, s.walls)
    empty = codec.decode(codec.sense(Sensing(3, 0.03, np.zeros((1, 2)), np.zeros(1), proximity=np.zeros((0, 3)))))[3]
    assert empty.proximity == [] and empty.walls is None
    c = Command(2, 5, 0.1, -0.3, 0.01, np.array([1.0, 2.0]), np.array([[3.0, 4.0]]), np.array([0.2, -0.4]))
    np.testing.assert_array_equal(codec.decode(codec.command(c))[3].nominal, [0.2, -0.4])
    assert codec.decode(codec.command(replace(c, nominal=None)))[3].nominal is None


def test_version_2_messages_and_ragged_proximity_are_dropped(codec):
    good = codec.sense(Sensing(1, 0.01, np.zeros((2, 2)), np.zeros(2), proximity=np.zeros((2, 3))))
    old = msgpack.unpackb(good)
    old[0] = 2
    with pytest.raises(WireError, match="version"):
        codec.decode(msgpack.packb(old))
    ragged = msgpack.unpackb(good)
    ragged[5][5] = ragged[5][5][:-8]
    with pytest.raises(WireError, match="wrong vector length"):
        codec.decode(msgpack.packb(ragged))


def test_a_command_is_packed_as_float_blocks_of_little_endian_doubles(codec):
    c = Command(2, 5, 0.1, -0.3, 1 / 3, np.array([1.0, 2.0]), np.array([[3.0, 4.0]]), np.array([0.2, -0.4]))
    body = msgpack.unpackb(codec.command(c))[5]
    assert body[0] == np.array([0.1, -0.3, 1 / 3, 1.0, 2.0, 3.0, 4.0], dtype="<f8").tobytes()
    assert body[1] == np.array([0.2, -0.4], dtype="<f8").tobytes()


def test_float_blocks_are_little_endian_on_either_host(monkeypatch, codec):
    # on a big-endian host array("d") is big-endian: the codec swaps both ways. Here (little
    # endian) swapping anyway must give the byte-reversed doubles and decode them back
    from zflock.agent import wire

    assert wire._block([1.5, -2.25]) == struct.pack("<2d", 1.5, -2.25)
    monkeypatch.setattr(wire, "_SWAP", True)
    assert wire._block([1.5, -2.25]) == struct.pack(">2d", 1.5, -2.25)
    assert wire._float_block(struct.pack(">2d", 1.5, -2.25), 2) == [1.5, -2.25]
    e = Estimate(2, 7, [(0.1, 0.2)], (0.3, 0.4))
    got = codec.decode(codec.estimate(e))[3]
    assert (got.estimates, got.velocity) == ([(0.1, 0.2)], [0.3, 0.4])
