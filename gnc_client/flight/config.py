"""The flight software's configuration, assembled from a scene once.

The flight software reads what the mission knows before the descent: the nominal lander, its
sensors as specified, the guidance, navigation and hazard settings, the approach gate it plans
from, the plumes' protection radii and the body's frame. :meth:`FlightConfig.assemble` turns a
scene into these parameter sets in one step; after it, no part of the flight software sees the
scene (or the truth it describes: the terrain, the dispersions, the real vehicle).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenes.frames import SiteFrame

from ..imu import ImuParams
from ..star_tracker import StarTrackerParams
from .control import ControllerParams


@dataclass(frozen=True)
class FlightConfig:
    """Parameter sets of the reference flight software (scene sections are frozen dataclasses)."""

    dt_s: float                      # the control tick ([simulation] dt_s)
    lander: object                   # the nominal [lander]: guidance, control and the mass estimate use it
    guidance: object                 # [guidance]
    hda: object                      # [hda]
    navigation: object               # [navigation]
    sensors: object                  # [sensors], as specified (rates, mounts, noise, fault-free)
    plumes: tuple                    # [[plumes]]: the protection radii the HDA keeps out of
    approach_gate_m: tuple           # the planned gate position ([initial_state] position_m)
    site_frame: SiteFrame            # the body and the site: the gravity model
    sun_direction_scene: np.ndarray  # the descent sun from the ephemeris (relights the orbital map)
    fill_light_fraction: float       # [illumination] fill light, for the same relighting
    controller: ControllerParams
    star_tracker: StarTrackerParams
    imu: ImuParams

    @classmethod
    def assemble(cls, scene) -> "FlightConfig":
        return cls(dt_s=float(scene.simulation.dt_s), lander=scene.lander, guidance=scene.guidance, hda=scene.hda,
                   navigation=scene.navigation, sensors=scene.sensors, plumes=tuple(scene.plumes),
                   approach_gate_m=tuple(float(x) for x in scene.initial_state.position_m),
                   site_frame=scene.site_frame, sun_direction_scene=np.asarray(scene.sun_direction_scene, float),
                   fill_light_fraction=float(scene.illumination.fill_light_fraction),
                   controller=ControllerParams.from_scene(scene),
                   star_tracker=StarTrackerParams.from_scene(scene.sensors.star_tracker),
                   imu=ImuParams.from_scene(scene.sensors.imu))
