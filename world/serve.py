"""The world process of a run: serve every agent its share over Zenoh, then run the clock.

For each agent the world declares a queryable ``zflock/<run_id>/config/<i>`` that answers
with the agent's plan (:func:`agent_plan`): its :class:`agent.config.AgentConfig` (neighbours,
distances, gains, its right to v0) and the clock it must run. An agent started with nothing
but its id and an endpoint queries it (agent/remote.py), so a robot needs no scenario file.
In a run linked along its formation graph (:func:`graph_links`) the plan also carries the
agent's Zenoh links, so a replacement started that way joins its neighbours.
"""

from __future__ import annotations

from pathlib import Path

import zenoh

from zflock.agent.faults import plan_to_toml
from zflock.agent.transport import ZenohTransport
from zflock.agent.wire import Codec, Keys
from zflock.world.process import run_world
from zflock.world.realtime import realtime_agent_config, run_realtime_world
from zflock.world.scenario import Scenario
from zflock.world.tracker import PoseTracker


def graph_links(scenario: Scenario, world: list[str], agents: dict[int, str]) -> dict[int, dict]:
    """Every agent's Zenoh links in a run linked along its formation graph only.

    Agent i listens on ``agents[i]`` and connects to the ``world`` endpoints and to the
    endpoints of its neighbours j < i: one link per graph edge (j's side is the listener).
    Returns ``{i: {"listen": [endpoint], "connect": [endpoints]}}``.
    """
    links = {}
    for i in range(1, scenario.n + 1):
        lower = [agents[int(j) + 1] for j in scenario.neighbours(i - 1) if j + 1 < i]
        links[i] = {"listen": [agents[i]], "connect": [*world, *lower]}
    return links


def agent_plan(scenario: Scenario, agent_id: int, run_id: str, links: dict | None = None) -> dict:
    """What agent ``agent_id`` is told: ``{"agent": config dict, "clock": str, "watchdog_s": s,
    "silence_s": s, "faults": the run's fault plan TOML with its seed ("" without one)}``,
    plus ``"links"`` (its entry of :func:`graph_links`) when given.

    Under the realtime clock the config's dt is the agent's control period 1/control_hz.
    """
    if scenario.clock == "realtime":
        cfg = realtime_agent_config(scenario, agent_id, run_id)
    else:
        cfg = scenario.agent_config(agent_id, run_id)
    rates = scenario.realtime
    faults = "" if scenario.faults is None else plan_to_toml(scenario.faults.with_seed(scenario.seed))
    plan = {"agent": cfg.to_dict(), "clock": scenario.clock, "watchdog_s": rates.watchdog_s,
            "silence_s": rates.silence_s, "faults": faults}
    return plan if links is None else plan | {"links": links}


def serve_configs(session: zenoh.Session, scenario: Scenario, run_id: str, links: dict | None = None) -> list:
    """Declare one config queryable per agent; returns them (undeclare before closing).
    ``links`` (see :func:`graph_links`) go into the plans."""
    keys, codec = Keys(run_id), Codec(run_id, 1)
    queryables = []
    for i in range(1, scenario.n + 1):
        reply = codec.config(i, agent_plan(scenario, i, run_id, None if links is None else links[i]))
        key = keys.config(i)
        queryables.append(session.declare_queryable(key, lambda query, key=key, reply=reply: query.reply(key, reply)))
    return queryables


def serve_world(
    scenario: Scenario, session: zenoh.Session, run_id: str, out: Path | None, *, tracker_key: str | None = None,
    links: dict | None = None, pose_map=None, repeats: bool = True,
) -> dict:
    """Serve the agents' configs and run the world of ``scenario`` on ``session``.

    ``tracker_key`` runs the realtime world in tracker mode, poses from that pose feed.
    ``pose_map`` (world.ros2_poses.PoseMap) adds ROS 2 PoseStamped topics to the tracker's input.
    ``links`` (see :func:`graph_links`) are served to the agents with their plans.
    ``repeats=False``: the run's links are reliable, lockstep repeats nothing (:func:`run_world`).
    Returns the metrics; raises WorldError when the run fails.
    """
    queryables = serve_configs(session, scenario, run_id, links)
    try:
        with ZenohTransport(session) as transport:
            if scenario.clock == "lockstep":
                return run_world(scenario, transport, run_id, out, repeats=repeats)
            tracker = None if tracker_key is None else PoseTracker(transport, tracker_key, scenario.n)
            if pose_map is not None:
                from zflock.world.ros2_poses import Ros2PoseInput

                Ros2PoseInput(transport, pose_map, tracker)
            return run_realtime_world(scenario, transport, run_id, out, tracker=tracker)
    finally:
        for q in queryables:
            q.undeclare()
