"""The wire contract: every key expression and every message schema of a run.

Nothing else in the project spells a key or packs a message. A message is a msgpack array
``[version, run_id, kind, sender, tick, body]``; ``body`` is a kind-specific array. The
vectors of the per-tick kinds (SENSE, ESTIMATE, COMMAND) travel as *float blocks*: msgpack
bin values holding little-endian IEEE doubles, one block per message part, decoded with one
``array("d")`` instead of a msgpack float per element; other kinds carry plain floats and
ints. Decoded vectors are lists of floats and matrices lists of row tuples (the codec, like
the agent process, imports no numpy); encoders take those or numpy arrays. Sender 0 is the
world; agents are 1..N. Decoding validates everything and raises :class:`WireError` with a
short reason, which receivers count and drop.
"""

from __future__ import annotations

import math
import struct
import sys
from array import array
from dataclasses import dataclass
from enum import IntEnum

import msgpack

from zflock.agent.messages import Command, Estimate, PoseFrame, Sensing, Timing

WIRE_VERSION = 3  # 2: float blocks in SENSE, ESTIMATE and COMMAND; 3: proximity, walls, nominal (v, w)
WORLD_ID = 0
ROOT = "zflock"
MAX_PAYLOAD = 1 << 16  # bytes; the largest real message (sensing of 50 neighbours) is ~3 kB
POSE_FEED_KEY = f"{ROOT}/tracker/poses"  # default key of the pose feed; outside every run
POSE_FEED_RUN = "tracker"  # the run-id slot of a pose frame (a feed outlives runs)


class Kind(IntEnum):
    HELLO = 0  # agent -> neighbours on its estimate key, before the run: proves the route
    PROBE = 1  # world -> agent on its sensing key, before the run: proves the route
    READY = 2  # agent -> world on its command key: "I heard the world and every neighbour"
    SENSE = 3  # world -> agent: measurements of one tick
    ESTIMATE = 4  # agent -> neighbours: observer state for the next tick
    COMMAND = 5  # agent -> world: (v, w) of one tick plus what the recorder logs
    STOP = 6  # world -> agent: the run is over (body: reason)
    STATUS = 7  # world -> anyone listening: progress
    FAULT_REQUEST = 8  # zflock fault -> world: [request id, set|clear|show, plan TOML, from tick or -1]
    FAULT_CHANGE = 9  # world -> agents: [from tick, plan TOML ("" = no faults)]
    FAULT_ACK = 10  # agent -> world on its command key: [from tick] of the change it applied
    FAULT_REPLY = 11  # world -> zflock fault: [request id, what happened (dict)]
    CONFIG = 12  # world -> agent, as the reply to its config query: its share of the run
    TIMING = 13  # agent -> world on its command key, realtime: one control step's timing
    REPORT = 14  # agent -> world on its command key, after STOP: the agent's own totals
    POSES = 15  # pose feed (motion capture bridge) -> world in tracker mode
    FAULT_LEDGER = 16  # agent -> world on its command key, realtime, after STOP: what its receivers' faults did
    HEARTBEAT = 17  # any lockstep process, from a thread, on its beat key: "not stopped"
    AGENT_LOST = 18  # world -> agents on their sensing keys: [agent, why]; tick: absent from
    ESTOP = 19  # anyone -> world and agents on the run's estop key: [engaged, by]
    ESTOP_ACK = 20  # agent -> world on its command key, realtime: [engaged] once it acted on it
    ESTOP_STATE = 21  # world -> zflock stop/resume on the estop state key: [engaged, [agents that acted]]

FAULT_ACTIONS = ("set", "clear", "show")
_KINDS = {int(k): k for k in Kind}


class WireError(ValueError):
    """A payload that is not a valid message of this run; ``reason`` names why."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run: ``zflock/<run_id>/<channel>/<id>``."""

    run_id: str

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run_id}"

    def sense(self, agent: int) -> str:
        return f"{self.prefix}/sense/{agent}"

    def estimate(self, agent: int) -> str:
        return f"{self.prefix}/est/{agent}"

    def command(self, agent: int) -> str:
        return f"{self.prefix}/cmd/{agent}"

    def commands(self) -> str:
        """Every agent's command key (the world's one channel of commands)."""
        return f"{self.prefix}/cmd/*"

    def status(self) -> str:
        return f"{self.prefix}/status"

    def fault_requests(self) -> str:
        return f"{self.prefix}/fault/request"

    def fault_changes(self) -> str:
        return f"{self.prefix}/fault/change"

    def fault_replies(self) -> str:
        return f"{self.prefix}/fault/reply"

    def estop(self) -> str:
        """The run's emergency stop: any sample here that is not a valid resume halts every
        agent (see :mod:`zflock.agent.estop`)."""
        return f"{self.prefix}/estop"

    def estop_state(self) -> str:
        return f"{self.prefix}/estop/state"

    def alive_world(self) -> str:
        return f"{self.prefix}/alive/world"

    def alive_agent(self, agent: int) -> str:
        return f"{self.prefix}/alive/agent/{agent}"

    def alive_agents(self) -> str:
        return f"{self.prefix}/alive/agent/*"

    def alive_everyone(self) -> str:
        return f"{self.prefix}/alive/**"

    def agent_beat(self, agent: int) -> str:
        return f"{self.prefix}/beat/agent/{agent}"

    def agent_beats(self) -> str:
        return f"{self.prefix}/beat/agent/*"

    def world_beat(self) -> str:
        return f"{self.prefix}/beat/world"

    def everything(self) -> str:
        return f"{self.prefix}/**"

    def config(self, agent: int) -> str:
        return f"{self.prefix}/config/{agent}"

    @staticmethod
    def config_of_any_run(agent: int) -> str:
        """What an agent that knows only its id queries: its config key in every run."""
        return f"{ROOT}/*/config/{agent}"

    def process_status(self, role: str) -> str:
        """The status queryable of one process (``zflock ps``); ``role`` is ``world`` or ``agent <i>``."""
        return f"{self.prefix}/ps/{role.replace(' ', '/')}"

    @staticmethod
    def process_status_of_any_run() -> str:
        return f"{ROOT}/*/ps/**"

    @staticmethod
    def alive_of_any_run() -> str:
        return f"{ROOT}/*/alive/**"

    @staticmethod
    def status_of_any_run() -> str:
        return f"{ROOT}/*/status"

    @staticmethod
    def role_of(key: str) -> str:
        """``world`` or ``agent <i>`` from an ``alive`` or ``ps`` key of any run (``''`` otherwise)."""
        parts = key.split("/")
        return " ".join(parts[3:]) if len(parts) > 3 and parts[0] == ROOT and parts[2] in ("alive", "ps") else ""

    @staticmethod
    def agent_of(key: str) -> int:
        """The agent id that ends a per-agent key (``.../alive/agent/3`` -> 3)."""
        return int(key.rsplit("/", 1)[1])

    @staticmethod
    def run_of(key: str) -> str:
        """The run id part of a key of any run (``''`` when it is not a run key)."""
        parts = key.split("/")
        return parts[1] if len(parts) > 2 and parts[0] == ROOT else ""

    @staticmethod
    def channel_of(key: str) -> str:
        """The channel part (``sense``, ``est``, ``cmd``, ...) of a key of any run."""
        parts = key.split("/")
        return parts[2] if len(parts) > 2 and parts[0] == ROOT else ""


def encode_pose_frame(frame: PoseFrame) -> bytes:
    """A pose frame as ``[version, "tracker", POSES, 0, seq, [t, ids, flat poses]]``."""
    body = [float(frame.t), [int(i) for i in frame.ids], _floats(frame.poses)]
    return msgpack.packb([WIRE_VERSION, POSE_FEED_RUN, int(Kind.POSES), WORLD_ID, int(frame.seq), body])


def decode_pose_frame(payload: bytes) -> PoseFrame:
    """The inverse of :func:`encode_pose_frame`; raises WireError for anything invalid."""
    kind, _, seq, frame = Codec(POSE_FEED_RUN, 0).decode(payload)
    if kind is not Kind.POSES:
        raise WireError("kind")
    return frame


_SWAP = sys.byteorder != "little"  # float blocks are little-endian; array("d") is native
_HEAD = struct.Struct("<3d")  # three little-endian doubles: the bytes of _block((a, b, c))


def _flat(values) -> list:
    """An array field (a list of numbers or of rows, a tuple, a numpy array) as one flat
    list, C order."""
    if not isinstance(values, (list, tuple)):
        return values.ravel().tolist()  # a numpy array (the world's)
    if values and not isinstance(values[0], (int, float)):
        return [x for row in values for x in row]
    return list(values)


def _floats(values) -> list[float]:
    return [float(x) for x in _flat(values)]


def _ints(values) -> list[int]:
    return [int(x) for x in _flat(values)]


def _block(values) -> bytes:
    """``values`` (any shape) as a float block: little-endian doubles, C order."""
    if not isinstance(values, (list, tuple)):
        return values.astype("<f8", copy=False).tobytes()  # a numpy array (the world's)
    block = array("d", _flat(values))
    if _SWAP:
        block.byteswap()
    return block.tobytes()


class Codec:
    """Packs and unpacks the messages of one run (one run id, one observer count K)."""

    def __init__(self, run_id: str, n_estimates: int):
        self.run_id = run_id
        self.k = n_estimates
        self._packer = msgpack.Packer(use_bin_type=True)

    def _pack(self, kind: Kind, sender: int, tick: int, body: list) -> bytes:
        return self._packer.pack([WIRE_VERSION, self.run_id, int(kind), sender, tick, body])

    # -- encoders -------------------------------------------------------------------
    def hello(self, sender: int) -> bytes:
        return self._pack(Kind.HELLO, sender, -1, [])

    def probe(self) -> bytes:
        return self._pack(Kind.PROBE, WORLD_ID, -1, [])

    def ready(self, sender: int, pid: int) -> bytes:
        return self._pack(Kind.READY, sender, -1, [pid])

    def stop(self, tick: int, reason: str) -> bytes:
        return self._pack(Kind.STOP, WORLD_ID, tick, [reason])

    def status(self, tick: int, body: dict) -> bytes:
        return self._pack(Kind.STATUS, WORLD_ID, tick, [body])

    def fault_request(self, request_id: str, action: str, plan_toml: str, from_tick: int) -> bytes:
        return self._pack(Kind.FAULT_REQUEST, WORLD_ID, -1, [request_id, action, plan_toml, from_tick])

    def fault_change(self, from_tick: int, plan_toml: str) -> bytes:
        return self._pack(Kind.FAULT_CHANGE, WORLD_ID, from_tick, [plan_toml])

    def fault_ack(self, sender: int, from_tick: int) -> bytes:
        return self._pack(Kind.FAULT_ACK, sender, from_tick, [])

    def fault_reply(self, request_id: str, info: dict) -> bytes:
        return self._pack(Kind.FAULT_REPLY, WORLD_ID, -1, [request_id, info])

    def estop(self, engaged: bool, by: str) -> bytes:
        return self._pack(Kind.ESTOP, WORLD_ID, -1, [bool(engaged), by])

    def estop_ack(self, sender: int, engaged: bool) -> bytes:
        return self._pack(Kind.ESTOP_ACK, sender, -1, [bool(engaged)])

    def estop_state(self, engaged: bool, acted: list[int]) -> bytes:
        return self._pack(Kind.ESTOP_STATE, WORLD_ID, -1, [bool(engaged), sorted(acted)])

    def heartbeat(self, sender: int) -> bytes:
        return self._pack(Kind.HEARTBEAT, sender, -1, [])

    def agent_lost(self, agent: int, from_tick: int, why: str) -> bytes:
        return self._pack(Kind.AGENT_LOST, WORLD_ID, from_tick, [agent, why])

    def config(self, agent: int, plan: dict) -> bytes:
        """Agent ``agent``'s plan (``{"agent": AgentConfig dict, "clock": ..., ...}``)."""
        return self._pack(Kind.CONFIG, WORLD_ID, agent, [plan])

    def timing(self, t: Timing) -> bytes:
        ages = t.neighbour_age_ticks
        body = [
            _ints(t.steps), _floats(t.period_s), _floats(t.late_s), _floats(t.compute_s),
            _ints(t.sensing_tick), len(ages[0]), _ints(ages),
        ]
        return self._pack(Kind.TIMING, t.sender, int(t.steps[0]), body)

    def report(self, sender: int, body: dict) -> bytes:
        return self._pack(Kind.REPORT, sender, -1, [body])

    def fault_ledger(self, sender: int, body: dict) -> bytes:
        return self._pack(Kind.FAULT_LEDGER, sender, -1, [body])

    def sense(self, s: Sensing) -> bytes:
        """Body ``[t, compass or nil, block(rel_positions, rel_headings), block(references)
        or nil, block(reference_rate) or nil, block(proximity) or nil, block(walls) or nil]``."""
        body = [
            float(s.t),
            None if s.compass is None else float(s.compass),
            _block(s.rel_positions) + _block(s.rel_headings),
            None if s.references is None else _block(s.references),
            None if s.reference_rate is None else _block(s.reference_rate),
            None if s.proximity is None else _block(s.proximity),
            None if s.walls is None else _block(s.walls),
        ]
        return self._pack(Kind.SENSE, WORLD_ID, s.tick, body)

    def estimate(self, e: Estimate) -> bytes:
        """Body ``[block(estimates, velocity)]``."""
        return self._pack(Kind.ESTIMATE, e.sender, e.tick, [_block(e.estimates) + _block(e.velocity)])

    def command(self, c: Command) -> bytes:
        """Body ``[block(v, w, theta_tilde, u, estimates), block(nominal) or nil]``."""
        head = _HEAD.pack(c.v, c.w, c.theta_tilde)  # the float block of three scalars, without an array
        nominal = None if c.nominal is None else _block(c.nominal)
        return self._pack(Kind.COMMAND, c.sender, c.tick, [head + _block(c.u) + _block(c.estimates), nominal])

    # -- decoder --------------------------------------------------------------------
    @staticmethod
    def peek_kind(payload: bytes) -> int | None:
        """The kind number of an envelope without decoding its body (None: not an
        envelope). For routing only: :meth:`decode` still validates everything."""
        unpacker = msgpack.Unpacker(raw=False, max_buffer_size=MAX_PAYLOAD + 1)
        try:
            unpacker.feed(payload)
            if unpacker.read_array_header() != 6:
                return None
            unpacker.skip()  # version
            unpacker.skip()  # run id
            kind = unpacker.unpack()
        except Exception:  # msgpack raises several unrelated types
            return None
        return kind if type(kind) is int else None

    def decode(self, payload: bytes) -> tuple[Kind, int, int, object]:
        """Return ``(kind, sender, tick, message)``; raise WireError for anything invalid.

        ``message`` is a Sensing, Estimate or Command for those kinds, the pid for READY,
        the reason for STOP, the dict for STATUS, CONFIG, REPORT and FAULT_LEDGER, a Timing or a PoseFrame,
        None for HELLO, PROBE and FAULT_ACK (whose tick is the change's),
        ``(request id, action, plan TOML, from tick)`` for FAULT_REQUEST, the plan TOML for
        FAULT_CHANGE (tick: from when), ``(request id, dict)`` for FAULT_REPLY, None for
        HEARTBEAT and ``(agent, why)`` for AGENT_LOST (tick: the first tick it is absent),
        ``(engaged, by)`` for ESTOP, ``engaged`` for ESTOP_ACK, ``(engaged, agents)`` for
        ESTOP_STATE.
        """
        if len(payload) > MAX_PAYLOAD:
            raise WireError("oversized")
        try:
            msg = msgpack.unpackb(payload, raw=False)
        except Exception as exc:  # msgpack raises several unrelated types
            raise WireError("undecodable") from exc
        if not isinstance(msg, list) or len(msg) != 6:
            raise WireError("not an envelope")
        version, run_id, kind, sender, tick, body = msg
        if version != WIRE_VERSION:
            raise WireError("version")
        if run_id != self.run_id:
            raise WireError("run id")
        kind = _KINDS.get(kind) if type(kind) is int else None
        if kind is None:
            raise WireError("kind")
        if type(sender) is not int or sender < 0 or type(tick) is not int or not isinstance(body, list):
            raise WireError("header")
        try:
            return kind, sender, tick, self._body(kind, sender, tick, body)
        except WireError:
            raise
        except (TypeError, ValueError, IndexError) as exc:
            raise WireError(f"{kind.name.lower()} body") from exc

    def _body(self, kind: Kind, sender: int, tick: int, body: list) -> object:
        # the lockstep kinds first: they are nearly every message
        if kind is Kind.SENSE:
            t, compass, relative, refs, ref_rate, proximity, walls = body
            relative = _float_block(relative, None)
            m, rest = divmod(len(relative), 3)
            if rest:
                raise WireError("wrong vector length")
            # positional: a frozen dataclass is built much faster so (a SENSE per agent and tick)
            return Sensing(
                tick,
                _finite(t),
                _pairs(relative[: 2 * m]),
                relative[2 * m:],
                None if compass is None else _finite(compass),
                None if refs is None else _pairs(_float_block(refs, 2 * self.k)),
                None if ref_rate is None else _float_block(ref_rate, 2),
                None if proximity is None else _rows(proximity, 3),
                None if walls is None else _rows(walls, 3),
            )
        if kind is Kind.ESTIMATE:
            (values,) = body
            values = _float_block(values, 2 * self.k + 2)
            return Estimate(sender, tick, _pairs(values[:-2]), values[-2:])
        if kind is Kind.COMMAND:
            values, nominal = body
            values = _float_block(values, 5 + 2 * self.k)
            v, w, theta_tilde = values[:3]
            nominal = None if nominal is None else _float_block(nominal, 2)
            return Command(sender, tick, v, w, theta_tilde, values[3:5], _pairs(values[5:]), nominal)
        if kind in (Kind.HELLO, Kind.PROBE, Kind.FAULT_ACK, Kind.HEARTBEAT):
            return None
        if kind is Kind.AGENT_LOST:
            agent, why = body
            if type(agent) is not int or agent < 1 or not isinstance(why, str):
                raise WireError("agent_lost body")
            return agent, why
        if kind in (Kind.ESTOP, Kind.ESTOP_ACK, Kind.ESTOP_STATE):
            engaged, *rest = body
            if type(engaged) is not bool:
                raise WireError(f"{kind.name.lower()} body")
            if kind is Kind.ESTOP_ACK and not rest:
                return engaged
            (extra,) = rest
            if kind is Kind.ESTOP and isinstance(extra, str):
                return engaged, extra
            if kind is Kind.ESTOP_STATE and isinstance(extra, list) and all(type(i) is int for i in extra):
                return engaged, extra
            raise WireError(f"{kind.name.lower()} body")
        if kind is Kind.FAULT_REQUEST:
            request_id, action, plan_toml, from_tick = body
            if not (isinstance(request_id, str) and action in FAULT_ACTIONS and isinstance(plan_toml, str)
                    and type(from_tick) is int):
                raise WireError("fault request body")
            return request_id, action, plan_toml, from_tick
        if kind is Kind.FAULT_CHANGE:
            (plan_toml,) = body
            if not isinstance(plan_toml, str):
                raise WireError("fault change body")
            return plan_toml
        if kind is Kind.FAULT_REPLY:
            request_id, info = body
            if not (isinstance(request_id, str) and isinstance(info, dict)):
                raise WireError("fault reply body")
            return request_id, info
        if kind is Kind.READY:
            (pid,) = body
            if type(pid) is not int:
                raise WireError("ready body")
            return pid
        if kind is Kind.STOP:
            (reason,) = body
            return str(reason)
        if kind in (Kind.STATUS, Kind.CONFIG, Kind.REPORT, Kind.FAULT_LEDGER):
            (info,) = body
            if not isinstance(info, dict):
                raise WireError(f"{kind.name.lower()} body")
            return info
        if kind is Kind.TIMING:
            steps, period, late, compute, sensing_tick, m, ages = body
            steps = _int_vector(steps, None)
            size = len(steps)
            if type(m) is not int or m < 0 or size == 0:
                raise WireError("timing body")
            return Timing(
                sender,
                steps,
                _vector(period, size),
                _vector(late, size),
                _vector(compute, size),
                _int_vector(sensing_tick, size),
                _chunks(_int_vector(ages, size * m), m, size),
            )
        # Kind.POSES, the last one
        t, ids, flat = body
        if not isinstance(ids, list) or any(type(i) is not int or i < 1 for i in ids) or len(set(ids)) != len(ids):
            raise WireError("poses body")
        return PoseFrame(tick, _finite(t), tuple(ids), _row_tuples(_vector(flat, 3 * len(ids)), 3))


def _pairs(values: list[float]) -> list[tuple[float, float]]:
    return list(zip(values[0::2], values[1::2]))


def _row_tuples(values: list[float], columns: int) -> list[tuple[float, ...]]:
    return list(zip(*(values[c::columns] for c in range(columns))))


def _chunks(values: list, width: int, count: int) -> list[list]:
    return [values[i * width:(i + 1) * width] for i in range(count)]


def _int_vector(values: object, size: int | None) -> list[int]:
    if not isinstance(values, list) or (size is not None and len(values) != size):
        raise WireError("wrong vector length")
    if any(type(x) is not int for x in values):
        raise WireError("non-integer value")
    return values


def _finite(x: object) -> float:
    if type(x) not in (float, int) or not math.isfinite(x):
        raise WireError("non-finite or non-numeric value")
    return float(x)


def _float_block(raw: object, size: int | None) -> list[float]:
    """A float block of ``size`` doubles (any number with None) as a list of floats."""
    if type(raw) is not bytes:
        raise WireError("not a float block")
    if len(raw) % 8 or (size is not None and len(raw) != 8 * size):
        raise WireError("wrong vector length")
    block = array("d", raw)
    if _SWAP:
        block.byteswap()
    values = block.tolist()
    # one sum is nan or inf if any element is (it also rejects values whose partial sums
    # pass 1e308: no physical quantity of a run is that large)
    if not math.isfinite(sum(values)):
        raise WireError("non-finite value")
    return values


def _rows(raw: object, columns: int) -> list[tuple[float, ...]]:
    """A float block of whole rows of ``columns`` doubles: a list of row tuples."""
    values = _float_block(raw, None)
    if len(values) % columns:
        raise WireError("wrong vector length")
    return _row_tuples(values, columns)


def _vector(values: object, size: int | None) -> list[float]:
    if type(values) is not list or (size is not None and len(values) != size):
        raise WireError("wrong vector length")
    for x in values:
        if type(x) is not float and type(x) is not int:
            raise WireError("non-finite or non-numeric value")
    # one sum checks every element for inf/nan (and rejects sums past 1e308: no physical
    # quantity of a run is that large)
    if not math.isfinite(sum(values)):
        raise WireError("non-finite or non-numeric value")
    return [float(x) for x in values]
