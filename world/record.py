"""Ground-truth recording, metrics and the run folder.

A run folder holds ``scenario.toml`` (as run: explicit initial poses and seed),
``run.json`` (run id, versions, command), ``log.msgpack`` (one record per tick, flushed
about once a second), ``series.npz`` and ``metrics.json``. Both the world process and the
in-process reference write it through :class:`Recorder`.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from importlib import metadata
from pathlib import Path

import msgpack
import numpy as np

from zflock.agent.messages import Command
from zflock.world.geometry import strictly_inside
from zflock.world.model import WorldModel
from zflock.world.runfolder import write_json
from zflock.world.safety_record import min_pairwise_distance, safety_metrics
from zflock.world.scenario import Scenario
from zflock.world.scenario_file import scenario_to_toml


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in ("zflock", "eclipse-zenoh", "numpy", "msgpack", "typer"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def prepare_run_folder(out: Path, scenario: Scenario, run_id: str, clock: str) -> Scenario:
    """Create ``out`` and write the scenario as run; returns it with explicit poses."""
    out.mkdir(parents=True, exist_ok=True)
    as_run = scenario.with_poses(scenario.resolved_initial_poses())
    versions = ", ".join(f"{k} {v}" for k, v in package_versions().items())
    header = f"# scenario as run {run_id} ({clock}); seed {scenario.seed}; {versions}\n"
    (out / "scenario.toml").write_text(header + scenario_to_toml(as_run))
    info = {
        "run_id": run_id,
        "scenario": scenario.name,
        "source": scenario.source,
        "seed": scenario.seed,
        "clock": clock,
        "versions": package_versions(),
        "argv": sys.argv,
        "host": platform.node(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    (out / "run.json").write_text(json.dumps(info, indent=1))
    return as_run


class Recorder:
    """Collects one record per tick into arrays and a flushed raw log.

    ``estimates`` (T, N, K, 2) and ``references`` (T, K, 2) hold every observer of the law
    in the law's order (flocking [v0]; target [v_T, e_T]), world frame; ``target`` (T, 2)
    the target's position (target law only).
    """

    def __init__(self, world: WorldModel, out: Path | None, flush_every_s: float = 1.0):
        s = world.scenario
        self.world = world
        t, n, k = s.ticks, s.n, s.n_estimates
        self.count = 0
        self.t = np.zeros(t)
        self.poses = np.zeros((t, n, 3))
        self.inputs = np.zeros((t, n, 2))
        self.heading_errors = np.zeros((t, n))
        self.estimates = np.zeros((t, n, k, 2))
        self.references = np.zeros((t, k, 2))
        self.target = np.zeros((t, 2)) if world.target is not None else None
        self.safety_change = np.zeros((t, n, 2)) if s.safety is not None else None
        self._log = open(out / "log.msgpack", "wb") if out is not None else None
        self._packer = msgpack.Packer()
        self._flush_every = flush_every_s
        self._last_flush = time.monotonic()

    def record(self, tick: int, commands: list[Command], inputs: np.ndarray) -> None:
        """Record tick ``tick``: call before the world advances."""
        w = self.world
        self.record_arrays(tick, inputs, [c.theta_tilde for c in commands], w.estimates_in_world(commands))
        if self.safety_change is not None:
            # what each agent's filter changed (commands without a filter step change nothing)
            self.safety_change[tick] = [(0.0, 0.0) if c.nominal is None else (c.v - c.nominal[0], c.w - c.nominal[1])
                                        for c in commands]
        entry = {
            "tick": tick,
            "t": self.t[tick],
            "poses": w.poses.ravel().tolist(),
            "commands": [[c.sender, c.v, c.w, c.theta_tilde, *c.u, *(x for row in c.estimates for x in row)]
                         for c in commands],
        }
        if self.target is not None:
            entry["target"] = w.target.position.tolist()
        if self._log is not None:
            self._log.write(self._packer.pack(entry))
            now = time.monotonic()
            if now - self._last_flush >= self._flush_every:
                self._log.flush()
                self._last_flush = now

    def record_arrays(self, tick: int, inputs: np.ndarray, heading_errors, estimates_world: np.ndarray) -> None:
        """The array part of :meth:`record` (no raw log): inputs (N, 2), heading errors
        (N,) rad, observer states (N, K, 2) in the world frame; call before the world advances."""
        w = self.world
        self.t[tick] = w.time(tick)
        self.poses[tick] = w.poses
        self.inputs[tick] = inputs
        self.heading_errors[tick] = heading_errors
        self.estimates[tick] = estimates_world
        self.references[tick] = w.reference(tick)
        if self.target is not None:
            self.target[tick] = w.target.position
        self.count = tick + 1

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None

    def estimate_errors(self, ticks: slice) -> np.ndarray:
        """x^_i - x per agent and observer, (T, N, K, 2), world frame."""
        return self.estimates[ticks] - self.references[ticks, None]

    def series(self) -> dict[str, np.ndarray]:
        """The recorded series (only the ticks recorded so far).

        Always: ``t`` (T,) s, ``poses`` (T, N, 3), ``inputs`` (T, N, 2) [v, w],
        ``edges`` (a, 2) 1-based, ``desired`` (N, 2) m, ``distance_errors`` (T, a) m,
        ``heading_errors`` (T, N) rad, ``min_pairwise_distance`` (T,) m.
        With ``[safety]``: ``safety_change`` (T, N, 2), the filters' [v - v_law, w - w_law].
        Flocking: ``estimates`` (T, N, 2) v^_i, ``v0`` (T, 2), ``observer_errors``
        (T, N, 2) v^_i - v0, m/s.
        Target: ``estimates`` (T, N, 2, 2) [v^_Ti, e^_Ti], ``target`` (T, 2) p_T m,
        ``target_velocity`` (T, 2) v_T m/s, ``target_errors`` (T, 2) e_T = p_T - p_leader m,
        ``target_velocity_estimate_errors`` (T, N, 2) v^_Ti - v_T m/s,
        ``target_offset_estimate_errors`` (T, N, 2) e^_Ti - e_T m.
        """
        s, c = self.world.scenario, self.count
        ticks = slice(0, c)
        poses = self.poses[ticks]
        errors = self.estimate_errors(ticks)
        out = {
            "t": self.t[ticks],
            "poses": poses,
            "inputs": self.inputs[ticks],
            "edges": s.edges + 1,
            "desired": s.desired,
            "distance_errors": edge_distance_errors(s, poses),
            "heading_errors": self.heading_errors[ticks],
            "min_pairwise_distance": min_pairwise_distance(poses),
        }
        if self.safety_change is not None:
            out["safety_change"] = self.safety_change[ticks]
        if self.target is None:
            return out | {
                "estimates": self.estimates[ticks, :, 0, :],
                "v0": self.references[ticks, 0, :],
                "observer_errors": errors[:, :, 0, :],
            }
        return out | {
            "estimates": self.estimates[ticks],
            "target": self.target[ticks],
            "target_velocity": self.references[ticks, 0, :],
            "target_errors": self.references[ticks, 1, :],
            "target_velocity_estimate_errors": errors[:, :, 0, :],
            "target_offset_estimate_errors": errors[:, :, 1, :],
        }


def edge_distance_errors(scenario: Scenario, poses: np.ndarray) -> np.ndarray:
    """e_ij = ||p_i - p_j|| - d_ij per edge; poses (..., N, 3) -> (..., a), m."""
    e = scenario.edges
    diff = poses[..., e[:, 0], :2] - poses[..., e[:, 1], :2]
    return np.hypot(diff[..., 0], diff[..., 1]) - scenario.desired_distances


def all_pairs_errors(poses: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """| ||p_i - p_j|| - ||p*_i - p*_j|| | over all pairs i < j, (pairs,), m."""
    i, j = np.triu_indices(desired.shape[0], 1)
    actual = np.hypot(*(poses[i, :2] - poses[j, :2]).T)
    wanted = np.hypot(*(desired[i] - desired[j]).T)
    return np.abs(actual - wanted)


def first_time_staying(t: np.ndarray, good: np.ndarray) -> float | None:
    """First time after which ``good`` (T,) bool holds to the end; None if it is false at the end."""
    bad = np.nonzero(~good)[0]
    if bad.size == 0:
        return float(t[0])
    if bad[-1] + 1 >= t.size:
        return None
    return float(t[bad[-1] + 1])


def settle_time(t: np.ndarray, errors: np.ndarray, tolerance: float) -> float | None:
    """First time after which max |errors| stays below tolerance; None if it never does."""
    return first_time_staying(t, np.max(np.abs(errors), axis=1) < tolerance)


def target_inside_hull(scenario: Scenario, series: dict[str, np.ndarray]) -> np.ndarray:
    """Per tick, whether p_T is strictly inside conv{p_followers}, (T,) bool."""
    return strictly_inside(series["target"], series["poses"][:, scenario.followers, :2])


def compute_metrics(scenario: Scenario, series: dict[str, np.ndarray]) -> dict:
    """The metrics of a run from its series (each key: docs/run-folder.md)."""
    t = series["t"]
    final = -1
    last_5s = t >= t[-1] - 5.0
    pairs = all_pairs_errors(series["poses"][final], scenario.desired)
    edge_final = float(np.max(np.abs(series["distance_errors"][final])))
    flipped = edge_final < scenario.tolerance and float(pairs.max()) >= scenario.tolerance
    common = {
        "scenario": scenario.name,
        "n": scenario.n,
        "a": scenario.a,
        "dt": scenario.dt,
        "duration_s": float(t[-1]),
        "ticks": int(t.size),
        "tolerance_m": scenario.tolerance,
        "final_max_abs_distance_error_m": edge_final,
        "final_max_abs_heading_error_rad": float(np.max(np.abs(series["heading_errors"][final]))),
        "settle_time_s": settle_time(t, series["distance_errors"], scenario.tolerance),
        "final_max_abs_all_pairs_error_m": float(pairs.max()),
        "flipped_framework": bool(flipped),
        "min_pairwise_distance_m": float(np.min(series["min_pairwise_distance"])),
    }
    if scenario.safety is not None:
        common["safety"] = safety_metrics(scenario, series)
    alpha, dt = scenario.gains.alpha, scenario.dt
    if scenario.law == "flocking":
        obs_norm = np.linalg.norm(series["observer_errors"], axis=-1)
        return common | {
            "final_max_observer_error_mps": float(obs_norm[final].max()),
            "last_5s_max_observer_error_mps": float(obs_norm[last_5s].max()),
            "observer_chatter_floor_mps": alpha[0] * dt,
        }
    vel_norm = np.linalg.norm(series["target_velocity_estimate_errors"], axis=-1)
    off_norm = np.linalg.norm(series["target_offset_estimate_errors"], axis=-1)
    inside = target_inside_hull(scenario, series)
    return common | {
        "final_target_error_m": float(np.hypot(*series["target_errors"][final])),
        "target_inside_hull": bool(inside[final]),
        "time_target_inside_hull_s": first_time_staying(t, inside),
        "final_max_target_velocity_estimate_error_mps": float(vel_norm[final].max()),
        "final_max_target_offset_estimate_error_m": float(off_norm[final].max()),
        "last_5s_max_target_velocity_estimate_error_mps": float(vel_norm[last_5s].max()),
        "last_5s_max_target_offset_estimate_error_m": float(off_norm[last_5s].max()),
        # one observer step: the scale of the sliding-mode chattering of each observer
        "target_velocity_chatter_floor_mps": alpha[0] * dt,
        "target_offset_chatter_floor_m": alpha[1] * dt,
    }


def write_results(out: Path | None, scenario: Scenario, recorder: Recorder, extra: dict) -> dict:
    """The metrics of the recorded run plus ``extra``; written with series.npz into ``out``."""
    series = recorder.series()
    metrics = compute_metrics(scenario, series) | extra
    if out is not None:
        # each file whole or not at all; metrics.json last: its status says the run ended
        tmp = out / ".series.tmp.npz"
        np.savez_compressed(tmp, **series)
        os.replace(tmp, out / "series.npz")
        write_json(out / "metrics.json", _jsonable({"status": "ok"} | metrics))
    return metrics


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
