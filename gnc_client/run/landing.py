"""One landing: the reference flight software flying the plant, tick by tick, with its records.

::

    reset(seed)   the plant draws the run (vehicle, gate state, handover); the flight software
                  takes over: prior map, pre-loop HDA, the first plan
    step()        command -> plant step of one tick -> measurements -> flight software;
                  the truth and the estimate of the tick are joined into trajectory.csv
    summary()     the plant's truth verdict with the flight software's figures

The plant is reached through the vehicle socket's API: :class:`gnc_client.vehicle_client.VehicleClient`
to ``tigerstripe plant`` in another process, or :class:`gnc_client.vehicle_client.InProcessVehicle`.
Both give the same bytes (tested), so a run's ``trajectory.csv`` does not depend on which.
"""
from __future__ import annotations

import platform
import time
from typing import Any

import numpy as np

from scenes.schema import Scene

from ..flight.config import FlightConfig
from ..flight.software import BlockTimer, ReferenceFlightSoftware
from ..truth.score import verdict
from .records import FlightSink, chosen_ground_xy_m, estimate_row, trajectory_row


class LoopError(RuntimeError):
    """The run cannot go on (e.g. step() after it ended)."""


class LandingRun:
    """One landing of the reference flight software on a vehicle link, in the manner of Gymnasium.

    ``truth`` is the plant's truth log as a :class:`gnc_client.run.truth_feed.TruthFeed` (rows of
    (N, 17), the reset first); ``truth_client`` the sensor server's truth socket (hazard truth).
    Both are for the records and the verdict; the flight software sees neither.
    """

    def __init__(self, scene: Scene, vehicle, truth, truth_client, recorder, realtime: bool = False,
                 plant_blocks=None):
        self.scene = scene
        self.vehicle = vehicle
        self.truth = truth
        self.truth_client = truth_client
        self.recorder = recorder
        self.realtime = realtime
        # the plant's own block timings (truth, imu, sensor.*) when it runs in this process; else
        # its steps are timed whole, as "plant (socket)"
        self.plant_blocks = plant_blocks
        self.dt_s = float(scene.simulation.dt_s)
        self.flight_config = FlightConfig.assemble(scene)    # the flight software's parameter sets, once
        self.fsw: ReferenceFlightSoftware | None = None
        self.done = False
        self.landed = False
        self.failure_reason: str | None = None
        self.deadline_misses = 0
        self.block_wall_s: dict[str, float] = {}
        self.wall_t0 = time.perf_counter()

    @property
    def t_s(self) -> float:
        return self.fsw.t_s

    def reset(self, seed: int | None = None) -> dict:
        """A new run with ``seed`` (None: the scene's): the plant's reset, the flight software's start."""
        with BlockTimer(self.block_wall_s, "plant.reset"):
            reply = self.vehicle.reset(self.scene.seed if seed is None else int(seed))
        self.seed = int(reply["seed"])
        self.truth.reset()
        self.fsw = ReferenceFlightSoftware(self.flight_config, self.vehicle, FlightSink(self.recorder, self.truth_client))
        self.fsw.start(reply)
        self.truth.new_rows()                    # the reset's row: no estimate row beside it
        self.done = self.landed = False
        self.failure_reason = None
        return self.observation()

    def step(self) -> dict:
        """One tick: command, the plant's step, the flight software's update, the tick's row."""
        if self.done:
            raise LoopError("step() after the run ended: call reset()")
        tick_start = time.perf_counter()
        fsw = self.fsw
        cmd = fsw.command()
        with BlockTimer(self.block_wall_s, "plant (socket)" if self.plant_blocks is None else "plant.step"):
            meas = self.vehicle.step(cmd.thrust_N, self.dt_s, attitude_wxyz=cmd.attitude_wxyz)
        for ev in self.truth.new_events():      # injected faults: the run's record, not the software's
            self.recorder.event(ev)
        for ev in meas.events:          # the plant's events the flight software sees (the engine)
            self.recorder.event(ev)
            if ev.get("kind") == "engine" and "fuel exhausted" in str(ev.get("reason")) and not self.failure_reason:
                self.failure_reason = "fuel exhausted"
                self.recorder.event({"t_s": ev["t_s"], "kind": "failure", "reason": "fuel exhausted"})
        fsw.update(meas)
        with BlockTimer(self.block_wall_s, "record"):
            self._record(estimate_row(fsw))
        self._check_end(meas)
        if self.realtime:
            spent = time.perf_counter() - tick_start
            if spent > self.dt_s:
                self.deadline_misses += 1
                fsw.event("deadline_miss", tick_wall_s=spent, dt_s=self.dt_s)
            else:
                time.sleep(self.dt_s - spent)
        return self.observation()

    def _record(self, est: dict) -> None:
        rows = self.truth.new_rows()
        if len(rows) != 1:
            raise LoopError(f"the plant logged {len(rows)} truth rows for the tick ending at t = {est['t_s']} s, not 1")
        self.recorder.row(trajectory_row(rows[0], est))

    def _check_end(self, meas) -> None:
        fsw = self.fsw
        if meas.landed:
            self.done = self.landed = True
            fsw.event("phase", phase="touchdown")
        elif meas.done:
            self.done = True
            self.failure_reason = self.failure_reason or meas.failure_reason or "the plant ended the run"
        elif fsw.state.failure_reason:
            self.done = True
            self.failure_reason = self.failure_reason or fsw.state.failure_reason
        if self.done and self.failure_reason:
            fsw.event("failure", reason=self.failure_reason)

    def observation(self) -> dict:
        """The flight software's view of the tick (no truth): time, phase, estimate, target."""
        st = self.fsw.state
        est = self.fsw.nav.estimate()
        return {"t_s": st.t_s, "phase": st.phase, "estimate_position_m": est.position_m.copy(),
                "estimate_velocity_m_per_s": est.velocity_m_per_s.copy(), "target_m": st.target_m.copy(),
                "mass_estimate_kg": st.mass_estimate_kg}

    # ------------------------------------------------------------------ the verdict
    def summary(self) -> dict:
        fsw, st, s = self.fsw, self.fsw.state, self.scene
        est = fsw.nav.estimate()
        truth = self.truth.all_rows()
        last = truth[-1]
        p, v = last[1:4], last[4:7]
        score = self.vehicle.score(est.position_m, est.velocity_m_per_s)
        failure = self.failure_reason
        if not self.done and failure is None:
            failure = "still flying"
        horiz, vert = float(np.hypot(v[0], v[1])), float(-v[2])
        ground = chosen_ground_xy_m(st.site_choice, truth)
        sim_s = float(st.t_s - s.initial_state.t_s)
        blocks = {**fsw.block_wall_s, **self.block_wall_s}
        if self.plant_blocks is not None:        # the step's parts, not the step besides them
            blocks.pop("plant.step", None)
            blocks.update(self.plant_blocks())
        out: dict[str, Any] = dict(
            landed=bool(self.landed), touchdown_position_m=p.tolist(), touchdown_velocity_m_per_s=v.tolist(),
            landing_error_m=float(np.hypot(*(p[:2] - st.target_m[:2]))),
            distance_to_nominal_m=float(score["distance_to_nominal_m"]),
            # how far from the ground the last HDA map chose the lander truly came down (None: no
            # map judged a site safe); landing_error_m is from the target as the lander estimates it
            touchdown_from_chosen_ground_m=None if ground is None else float(np.hypot(*(p[:2] - ground))),
            site_shift_m=st.site_shift_m.tolist(), fuel_used_kg=float(score["fuel_used_kg"]),
            nav_position_error_at_touchdown_m=float(np.linalg.norm(est.position_m - p)),
            nav_velocity_error_at_touchdown_m_per_s=float(np.linalg.norm(est.velocity_m_per_s - v)),
            retargets=st.retargets, replans=st.replans, sim_time_s=sim_s,
            wall_time_s=float(time.perf_counter() - self.wall_t0), seed=self.seed, scene=s.source_label,
            scene_name=s.scene.name, scene_sha256=s.source_sha256, versions=versions(), failure_reason=failure,
            target_m=st.target_m.tolist(), nominal_target_m=fsw.nominal_target_m.tolist(),
            deadline_misses=self.deadline_misses, touchdown_vertical_speed_m_per_s=vert,
            touchdown_horizontal_speed_m_per_s=horiz, map_fixes=fsw.nav.map_fixes,
            nav_updates=fsw.nav.update_counts(),
            touchdown_slope_deg=score.get("touchdown_slope_deg"), touchdown_on_hazard=score.get("touchdown_on_hazard"),
            block_wall_s={k: round(w, 3) for k, w in sorted(blocks.items())},
            sim_to_wall_ratio_per_block={k: (sim_s / w if w > 0 else None) for k, w in sorted(blocks.items())},
        )
        reasons = verdict(self.landed, failure, out["distance_to_nominal_m"], vert, horiz,
                          out["touchdown_on_hazard"], s.requirements)
        out["success"] = not reasons
        if reasons and out["failure_reason"] is None:
            out["failure_reason"] = "; ".join(reasons)
        return out


def versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("tigerstripe", "numpy", "scipy", "opencv-python-headless", "open3d-cpu", "cvxpy", "clarabel", "moderngl"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def run_until_done(run: LandingRun, progress: bool = True) -> None:
    """Step ``run`` to its end, with a progress line on stderr."""
    import sys

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=None, desc="landing", unit="s", file=sys.stderr, mininterval=1.0,
                   miniters=1 if sys.stderr.isatty() else 10,
                   bar_format="{desc}: {n:.0f} s sim [{elapsed}] {postfix}")
    last = run.t_s
    while not run.done:
        obs = run.step()
        if bar is not None and obs["t_s"] - last >= 1.0:
            bar.update(obs["t_s"] - last)
            last = obs["t_s"]
            alt = obs["estimate_position_m"][2] - obs["target_m"][2]
            bar.set_postfix_str(f"{obs['phase']} alt {alt:7.1f} m speed "
                                f"{np.linalg.norm(obs['estimate_velocity_m_per_s']):5.1f} m/s fuel "
                                f"{obs['mass_estimate_kg'] - run.fsw.nominal.dry_mass_kg:6.1f} kg (estimates)")
    if bar is not None:
        bar.close()

