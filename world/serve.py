"""The world process of a run: serve every agent its share over Zenoh, then run the clock.

For each agent the world declares a queryable ``zflock/<run_id>/config/<i>`` that answers
with the agent's plan (:func:`agent_plan`): its :class:`agent.config.AgentConfig` (neighbours,
distances, gains, its right to v0) and the clock it must run. An agent started with nothing
but its id and an endpoint queries it (agent/remote.py), so a robot needs no scenario file.
"""

from __future__ import annotations

import threading
from pathlib import Path

import zenoh

from agent.transport import ZenohTransport
from agent.wire import Codec, Keys
from world.process import WorldError, run_world
from world.realtime import realtime_agent_config, run_realtime_world
from world.scenario import Scenario
from world.tracker import PoseTracker

LEAVE_TIMEOUT_S = 5.0


def agent_plan(scenario: Scenario, agent_id: int, run_id: str) -> dict:
    """What agent ``agent_id`` is told: ``{"agent": config dict, "clock": str, "watchdog_s": s}``.

    Under the realtime clock the config's dt is the agent's control period 1/control_hz.
    """
    if scenario.clock == "realtime":
        cfg = realtime_agent_config(scenario, agent_id, run_id)
    else:
        cfg = scenario.agent_config(agent_id, run_id)
    return {"agent": cfg.to_dict(), "clock": scenario.clock, "watchdog_s": scenario.realtime.watchdog_s}


def serve_configs(session: zenoh.Session, scenario: Scenario, run_id: str) -> list:
    """Declare one config queryable per agent; returns them (undeclare before closing)."""
    keys, codec = Keys(run_id), Codec(run_id, 1)
    queryables = []
    for i in range(1, scenario.n + 1):
        reply = codec.config(i, agent_plan(scenario, i, run_id))
        key = keys.config(i)
        queryables.append(session.declare_queryable(key, lambda query, key=key, reply=reply: query.reply(key, reply)))
    return queryables


class AgentPresence:
    """Which agents of a run hold their liveliness token, watched on ``session``."""

    def __init__(self, session: zenoh.Session, run_id: str):
        self._changed = threading.Condition()
        self._alive: set[str] = set()
        self._sub = session.liveliness().declare_subscriber(Keys(run_id).alive_agents(), self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        with self._changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(str(sample.key_expr))
            else:
                self._alive.discard(str(sample.key_expr))
            self._changed.notify_all()

    def wait_gone(self, timeout_s: float) -> bool:
        """Block until no agent is present (or the bound passes); True when none is."""
        with self._changed:
            return self._changed.wait_for(lambda: not self._alive, timeout_s)

    def close(self) -> None:
        self._sub.undeclare()


def serve_world(
    scenario: Scenario, session: zenoh.Session, run_id: str, out: Path | None, *, tracker_key: str | None = None
) -> dict:
    """Serve the agents' configs and run the world of ``scenario`` on ``session``.

    ``tracker_key`` runs the realtime world in tracker mode, poses from that pose feed.
    After the run the world keeps its liveliness token until every agent has left (at most
    LEAVE_TIMEOUT_S): STOP and the token's removal travel by different paths, and an agent
    that saw the token go first would take the end of the run for the world's death.
    Returns the metrics; raises WorldError when the run fails.
    """
    queryables = serve_configs(session, scenario, run_id)
    presence = AgentPresence(session, run_id)
    try:
        with ZenohTransport(session) as transport:
            try:
                if scenario.clock == "lockstep":
                    metrics = run_world(scenario, transport, run_id, out)
                else:
                    tracker = None if tracker_key is None else PoseTracker(transport, tracker_key, scenario.n)
                    metrics = run_realtime_world(scenario, transport, run_id, out, tracker=tracker)
            except WorldError:
                presence.wait_gone(LEAVE_TIMEOUT_S)
                raise
            presence.wait_gone(LEAVE_TIMEOUT_S)
            return metrics
    finally:
        presence.close()
        for q in queryables:
            q.undeclare()
