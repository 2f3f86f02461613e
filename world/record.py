"""Ground-truth recording, metrics and the run folder.

A run folder holds ``scenario.toml`` (as run: explicit initial poses and seed),
``run.json`` (run id, versions, command), ``log.msgpack`` (one record per tick, flushed
about once a second), ``series.npz`` and ``metrics.json``. Both the world process and the
in-process reference write it through :class:`Recorder`.
"""

from __future__ import annotations

import json
import math
import platform
import sys
import time
from importlib import metadata
from pathlib import Path

import msgpack
import numpy as np

from agent.wire import Command
from world.model import WorldModel
from world.scenario import Scenario, scenario_to_toml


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
    """Collects one record per tick into arrays and a flushed raw log."""

    def __init__(self, world: WorldModel, out: Path | None, flush_every_s: float = 1.0):
        s = world.scenario
        self.world = world
        t, n, k = s.ticks, s.n, world.reference(0).shape[0]
        self.count = 0
        self.t = np.zeros(t)
        self.poses = np.zeros((t, n, 3))
        self.inputs = np.zeros((t, n, 2))
        self.heading_errors = np.zeros((t, n))
        self.estimates = np.zeros((t, n, k, 2))
        self.references = np.zeros((t, k, 2))
        self._log = open(out / "log.msgpack", "wb") if out is not None else None
        self._packer = msgpack.Packer()
        self._flush_every = flush_every_s
        self._last_flush = time.monotonic()

    def record(self, tick: int, commands: list[Command], inputs: np.ndarray) -> None:
        """Record tick ``tick``: call before the world advances."""
        w = self.world
        self.t[tick] = w.time(tick)
        self.poses[tick] = w.poses
        self.inputs[tick] = inputs
        self.heading_errors[tick] = [c.theta_tilde for c in commands]
        self.estimates[tick] = w.estimates_in_world(commands)
        self.references[tick] = w.reference(tick)
        self.count = tick + 1
        if self._log is not None:
            self._log.write(
                self._packer.pack(
                    {
                        "tick": tick,
                        "t": self.t[tick],
                        "poses": w.poses.ravel().tolist(),
                        "commands": [[c.sender, c.v, c.w, c.theta_tilde, *c.u.tolist(), *c.estimates.ravel().tolist()] for c in commands],
                    }
                )
            )
            now = time.monotonic()
            if now - self._last_flush >= self._flush_every:
                self._log.flush()
                self._last_flush = now

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None

    def series(self) -> dict[str, np.ndarray]:
        """The recorded series (only the ticks recorded so far)."""
        s, c = self.world.scenario, self.count
        poses = self.poses[:c]
        return {
            "t": self.t[:c],
            "poses": poses,
            "inputs": self.inputs[:c],
            "edges": s.edges + 1,
            "desired": s.desired,
            "distance_errors": edge_distance_errors(s, poses),
            "heading_errors": self.heading_errors[:c],
            "estimates": self.estimates[:c, :, 0, :],
            "v0": self.references[:c, 0, :],
            "observer_errors": self.estimates[:c, :, 0, :] - self.references[:c, None, 0, :],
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


def settle_time(t: np.ndarray, errors: np.ndarray, tolerance: float) -> float | None:
    """First time after which max |errors| stays below tolerance; None if it never does."""
    bad = np.nonzero(np.max(np.abs(errors), axis=1) >= tolerance)[0]
    if bad.size == 0:
        return float(t[0])
    if bad[-1] + 1 >= t.size:
        return None
    return float(t[bad[-1] + 1])


def compute_metrics(scenario: Scenario, series: dict[str, np.ndarray]) -> dict:
    """The metrics of a run from its series (see the README for each key)."""
    t = series["t"]
    final = -1
    obs_norm = np.linalg.norm(series["observer_errors"], axis=-1)
    last_5s = t >= t[-1] - 5.0
    pairs = all_pairs_errors(series["poses"][final], scenario.desired)
    edge_final = float(np.max(np.abs(series["distance_errors"][final])))
    flipped = edge_final < scenario.tolerance and float(pairs.max()) >= scenario.tolerance
    return {
        "scenario": scenario.name,
        "n": scenario.n,
        "a": scenario.a,
        "dt": scenario.dt,
        "duration_s": float(t[-1]),
        "ticks": int(t.size),
        "tolerance_m": scenario.tolerance,
        "final_max_abs_distance_error_m": edge_final,
        "final_max_abs_heading_error_rad": float(np.max(np.abs(series["heading_errors"][final]))),
        "final_max_observer_error_mps": float(obs_norm[final].max()),
        "last_5s_max_observer_error_mps": float(obs_norm[last_5s].max()),
        "observer_chatter_floor_mps": scenario.gains.alpha[0] * scenario.dt,
        "settle_time_s": settle_time(t, series["distance_errors"], scenario.tolerance),
        "final_max_abs_all_pairs_error_m": float(pairs.max()),
        "flipped_framework": bool(flipped),
    }


def write_results(out: Path | None, scenario: Scenario, recorder: Recorder, extra: dict) -> dict:
    """The metrics of the recorded run plus ``extra``; written with series.npz into ``out``."""
    series = recorder.series()
    metrics = compute_metrics(scenario, series) | extra
    if out is not None:
        np.savez_compressed(out / "series.npz", **series)
        (out / "metrics.json").write_text(json.dumps(_jsonable(metrics), indent=1))
    return metrics


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
