"""The real vehicle of one run, drawn away from the nominal vehicle the flight software believes.

``[lander.dispersion]`` gives 1-sigma spreads of the propellant load, the engine gain, the specific
impulse, the thrust-line misalignment and the sensor mounts' pointing. They are drawn once per run
from the run seed's ``plant.vehicle`` stream, so the flight software, which takes its model from
the scene's nominal ``[lander]``, flies a vehicle it does not know exactly.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from scenes.frames import axis_angle_to_quat, quat_to_matrix

from ..dynamics import VehicleParams, nominal_vehicle  # noqa: F401  (nominal_vehicle: the model drawn from)


@dataclass(frozen=True)
class VehicleDraw:
    """The real vehicle and the true sensor mounting errors of one run (rotations body <- sensor)."""

    vehicle: VehicleParams
    mount_rotation: dict            # sensor name -> 3x3 rotation applied to the nominal mount


def draw_vehicle(nominal: VehicleParams, dispersion, rng: np.random.Generator,
                 sensors=("camera", "thermal", "lidar")) -> VehicleDraw:
    """The real vehicle: every dispersion drawn in a fixed order, so one key never shifts another.

    The propellant load stays within [0.5, 1.5] of the nominal's and never below the dry mass;
    the engine gain stays within [0.5, 1.5].
    """
    d = dispersion
    z = rng.normal(size=5)
    azimuth_deg = float(rng.uniform(0.0, 360.0))
    mount_axes = rng.normal(size=(len(sensors), 3))
    propellant_kg = nominal.wet_mass_kg - nominal.dry_mass_kg
    wet = nominal.wet_mass_kg + d.wet_mass_sigma_kg * z[0]
    wet = float(np.clip(wet, nominal.dry_mass_kg + 0.5 * propellant_kg, nominal.dry_mass_kg + 1.5 * propellant_kg))
    isp = max(nominal.isp_s + d.isp_sigma_s * z[1], 0.5 * nominal.isp_s)
    scale = float(np.clip(1.0 + d.thrust_scale_sigma * z[2], 0.5, 1.5))
    misalignment = min(abs(nominal.misalignment_deg + d.misalignment_sigma_deg * z[3]), 89.0)
    vehicle = dataclasses.replace(nominal, wet_mass_kg=wet, isp_s=isp, thrust_scale=scale,
                                  misalignment_deg=misalignment,
                                  misalignment_azimuth_deg=(azimuth_deg if d.misalignment_sigma_deg > 0
                                                            else nominal.misalignment_azimuth_deg))
    sigma_rad = math.radians(d.mount_tilt_sigma_deg)
    rotations = {}
    for i, name in enumerate(sensors):
        rotvec = mount_axes[i] * sigma_rad
        angle = float(np.linalg.norm(rotvec))
        rotations[name] = (quat_to_matrix(axis_angle_to_quat(rotvec / angle, angle)) if angle > 0 else np.eye(3))
    return VehicleDraw(vehicle, rotations)


def is_dispersed(dispersion) -> bool:
    return any(float(getattr(dispersion, f.name)) > 0 for f in dataclasses.fields(dispersion))
