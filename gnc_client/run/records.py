"""A run's records: the flight software's sink, and the truth and the estimate merged per tick.

The flight software writes its events, frames, plans and hazard maps to a :class:`FlightSink`;
the sink adds what only a simulator knows (the true hazard mask of each map's grid, for scoring)
without handing it back. Each tick's ``trajectory.csv`` row joins the plant's truth row
(:mod:`gnc_client.truth.truth_log`) with the estimate row of the flight software, by time.
"""
from __future__ import annotations

import numpy as np

from scenes.frames import quat_to_matrix

from ..client import RemoteError
from ..flight.navigation.geometry import so3_log
from ..truth.truth_log import TRUTH_COLUMNS


class FlightSink:
    """What the flight software records through (a :class:`gnc_client.recorder.RunRecorder`),
    plus the truth of each hazard map's grid from the sensor server's truth socket."""

    def __init__(self, recorder, truth_client):
        self.recorder = recorder
        self.truth = truth_client
        self.out_dir = recorder.out_dir
        self.sample_counts = recorder.sample_counts

    def event(self, record: dict) -> None:
        self.recorder.event(record)

    def plan(self, t_s: float, positions_scene_m) -> None:
        self.recorder.plan(t_s, positions_scene_m)

    def sensor_frame(self, sensor: str, t_s: float, frame, model) -> None:
        self.recorder.sensor_frame(sensor, t_s, frame, model)

    def video_frame(self, image) -> None:
        self.recorder.video_frame(image)

    def sample_frame(self, sensor: str, fields: dict) -> None:
        self.recorder.sample_frame(sensor, fields)

    def hazard_maps(self, arrays: dict, grid) -> None:
        ny, nx = grid.shape
        try:  # ground truth of the same grid, for scoring the detection (never fed back)
            patch = self.truth.hazard_patch([grid.origin_m[0] + nx * grid.cell_m / 2,
                                             grid.origin_m[1] + ny * grid.cell_m / 2], nx * grid.cell_m,
                                            cell_m=grid.cell_m)
            arrays = {**arrays, "truth_hazard": np.asarray(patch.mask), "truth_slope_rad": np.asarray(patch.slope_rad)}
        except (RemoteError, ValueError):
            pass
        self.recorder.hazard_maps(arrays)


def estimate_row(fsw) -> dict:
    """The flight software's side of one tick's row: its estimate, sigmas, command and target."""
    st = fsw.state
    est = fsw.nav.estimate()
    P = np.asarray(fsw.nav.navigator.state.covariance[:9, :9], dtype=float)
    return {"t_s": st.t_s, "phase": st.phase, "command_N": st.command_N.copy(), "target_m": st.target_m.copy(),
            "site_shift_m": st.site_shift_m.copy(), "position_m": est.position_m.copy(),
            "velocity_m_per_s": est.velocity_m_per_s.copy(), "attitude_wxyz": est.attitude_wxyz.copy(),
            "covariance_9": P.copy(), "landmarks": len(est.landmark_ids)}


def _nees(P9: np.ndarray, dp, dv, datt) -> float:
    e = np.concatenate([dp, dv, datt])
    return float(e @ np.linalg.solve(P9, e))


def trajectory_row(truth: np.ndarray, est: dict) -> dict:
    """One ``trajectory.csv`` row (with the extra keys the Foxglove log reads)."""
    t = dict(zip(TRUTH_COLUMNS, (float(x) for x in truth)))
    if abs(t["t_s"] - est["t_s"]) > 1e-9:
        raise RuntimeError(f"the truth row at t = {t['t_s']} s does not match the estimate at t = {est['t_s']} s")
    p, v, q = np.array([t["x_m"], t["y_m"], t["z_m"]]), np.array([t["vx_m_per_s"], t["vy_m_per_s"],
                                                                 t["vz_m_per_s"]]), np.array([t["qw"], t["qx"], t["qy"],
                                                                                              t["qz"]])
    P9 = est["covariance_9"]
    # global attitude error (scene frame): R_true = Exp(att_err) R_est, the filter's convention
    att_err = so3_log(quat_to_matrix(q) @ quat_to_matrix(est["attitude_wxyz"]).T)
    sig = np.sqrt(np.clip(np.diag(P9), 0, None))
    ep, ev, eq, c = est["position_m"], est["velocity_m_per_s"], est["attitude_wxyz"], est["command_N"]
    target, shift = est["target_m"], est["site_shift_m"]
    return {
        "t_s": est["t_s"], "phase": est["phase"], "x_m": p[0], "y_m": p[1], "z_m": p[2],
        "vx_m_per_s": v[0], "vy_m_per_s": v[1], "vz_m_per_s": v[2], "qw": q[0], "qx": q[1], "qy": q[2], "qz": q[3],
        "mass_kg": t["mass_kg"], "thrust_N": t["thrust_N"],
        "cmd_thrust_x_N": c[0], "cmd_thrust_y_N": c[1], "cmd_thrust_z_N": c[2],
        "est_x_m": ep[0], "est_y_m": ep[1], "est_z_m": ep[2],
        "est_vx_m_per_s": ev[0], "est_vy_m_per_s": ev[1], "est_vz_m_per_s": ev[2],
        "sigma_x_m": sig[0], "sigma_y_m": sig[1], "sigma_z_m": sig[2],
        "sigma_vx_m_per_s": sig[3], "sigma_vy_m_per_s": sig[4], "sigma_vz_m_per_s": sig[5],
        "altitude_m": t["altitude_m"], "target_x_m": target[0], "target_y_m": target[1], "target_z_m": target[2],
        "site_shift_x_m": shift[0], "site_shift_y_m": shift[1],
        # not trajectory.csv columns: the estimated attitude, for the Foxglove log's poses
        "est_qw": eq[0], "est_qx": eq[1], "est_qy": eq[2], "est_qz": eq[3],
        "nees": _nees(P9, p - ep, v - ev, att_err), "landmarks": est["landmarks"],
        "att_err_x_rad": att_err[0], "att_err_y_rad": att_err[1], "att_err_z_rad": att_err[2],
        "sigma_att_x_rad": sig[6], "sigma_att_y_rad": sig[7], "sigma_att_z_rad": sig[8],
    }


def truth_at(rows: np.ndarray, t_s: float) -> np.ndarray | None:
    """The truth row at ``t_s`` (a tick's end, or the reset), or None."""
    if not len(rows):
        return None
    k = int(np.argmin(np.abs(rows[:, 0] - t_s)))
    return rows[k] if abs(rows[k, 0] - t_s) <= 1e-6 else None


def chosen_ground_xy_m(site_choice, truth_rows: np.ndarray):
    """Where the site the last map judged safe truly lies: the target less the navigation error
    when it was chosen (the map was placed with the estimate). None: no site was chosen."""
    if site_choice is None:
        return None
    t_s, target_xy, est_xy = site_choice
    row = truth_at(truth_rows, t_s)
    if row is None:
        return None
    return np.asarray(target_xy) - (np.asarray(est_xy) - row[1:3])

