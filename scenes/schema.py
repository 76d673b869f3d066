"""Scene files: TOML -> validated, frozen dataclasses.

A scene file describes the world (body, site, terrain, plumes, sun), the
lander and its sensors, the run (initial state and dispersions, target,
requirements, seed) and the GN&C settings. Every key carries its unit in its
name (``_m``, ``_s``, ``_deg``, ``_K``, ``_kg``, ``_N``, ``_per_km2``, ...);
keys without a unit are pure numbers, switches or names.

Validation happens here, at the edge: an unknown key (with a "did you mean"
hint), a wrong type, a missing key or a value out of range raises
:class:`SceneError`, whose message names the file, the dotted key, the rule
and the value. A legal value outside the recommended range emits a
:class:`SceneWarning`. Degrees are converted to radians by the consumers, not
here, so the dataclasses mirror the file one to one.
"""
from __future__ import annotations

import dataclasses
import hashlib
import difflib
import math
import tomllib
import typing
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .bodies import BODIES, Body, get_body
from .frames import SiteFrame, sun_direction_scene

SCENES_DIR = Path(__file__).resolve().parent
DEFAULT_SCENE = SCENES_DIR / "baghdad_sulcus.toml"

_REQUIRED = object()
Vec = tuple  # a fixed-length vector of floats; the length is in the field metadata


class SceneError(ValueError):
    """A scene file broke a rule. The message names file, key, rule and value."""


class SceneWarning(UserWarning):
    """A legal value outside the recommended range."""


def spec(default: Any = _REQUIRED, *, lo=None, hi=None, lo_open=False, hi_open=False,
         rec=None, choices=None, length=None, doc: str = ""):
    """A dataclass field with its validation rules in the metadata."""
    meta = dict(lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, rec=rec, choices=choices,
                length=length, doc=doc)
    if default is _REQUIRED:
        return field(metadata=meta)
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    if dataclasses.is_dataclass(default):
        return field(default_factory=lambda d=default: d, metadata=meta)
    return field(default=default, metadata=meta)


# ---------------------------------------------------------------------------
# Sections


@dataclass(frozen=True)
class SceneInfo:
    name: str = spec(doc="short identifier, used in run directories")
    seed: int = spec(lo=0, hi=2**63 - 1, doc="the one seed of the scene and run")
    description: str = spec("", doc="free text")


@dataclass(frozen=True)
class BodySection:
    name: str = spec("enceladus", choices=tuple(sorted(BODIES)), doc="body the scene sits on")


@dataclass(frozen=True)
class Site:
    latitude_deg: float = spec(lo=-90.0, hi=90.0, doc="planetocentric latitude of the scene origin")
    longitude_deg: float = spec(lo=-180.0, hi=360.0, doc="planetocentric east longitude of the origin")


@dataclass(frozen=True)
class Level:
    name: str = spec(doc="level label, e.g. 'regional', 'approach', 'site'")
    extent_m: float = spec(lo=1.0, hi=1.0e6, lo_open=True, doc="side of the square level")
    spacing_m: float = spec(lo=0.01, hi=1000.0, doc="grid spacing (cell size)")
    centre_m: Vec = spec(None, length=2, doc="centre (x east, y north); default: the target")


@dataclass(frozen=True)
class Canyon:
    azimuth_deg: float = spec(30.0, lo=-360.0, hi=360.0, doc="strike of the canyon axis, from north toward east")
    axis_offset_m: float = spec(0.0, lo=-1e5, hi=1e5, doc="signed distance of the axis from the origin")
    trough_depth_m: float = spec(225.0, lo=0.0, hi=2000.0, rec=(200.0, 250.0),
                                 doc="depth of the V-shaped trough below the ridge crests")
    ridge_height_m: float = spec(120.0, lo=0.0, hi=2000.0, rec=(80.0, 150.0),
                                 doc="height of the ridge crests above the outer plains")
    total_width_m: float = spec(3000.0, lo=100.0, hi=50000.0, rec=(2000.0, 5000.0),
                                doc="crest-to-crest width plus the outer rises: the whole formation")
    crest_spacing_m: float = spec(1400.0, lo=50.0, hi=20000.0, doc="distance between the two ridge crests")
    floor_width_m: float = spec(80.0, lo=0.0, hi=2000.0, rec=(50.0, 100.0), doc="width of the flat valley floor")
    upper_flank_fraction: float = spec(0.4, lo=0.05, hi=0.95,
                                       doc="share of the inner flank's drop taken by its steep upper part")
    floor_ridge_count: int = spec(2, lo=0, hi=50, doc="narrow ridges on the floor")
    floor_ridge_height_m: float = spec(4.0, lo=0.0, hi=50.0)
    floor_ridge_width_m: float = spec(6.0, lo=0.1, hi=200.0)
    dome_count: int = spec(3, lo=0, hi=100, doc="elongated domes on the floor")
    dome_height_m: float = spec(6.0, lo=0.0, hi=100.0)
    dome_length_m: float = spec(60.0, lo=1.0, hi=2000.0)
    dome_width_m: float = spec(20.0, lo=1.0, hi=1000.0)
    axis_meander_m: float = spec(0.0, lo=0.0, hi=1e4, doc="amplitude of the axis's smooth sideways wander (0: straight)")
    axis_meander_wavelength_m: float = spec(4000.0, lo=10.0, hi=1e6, doc="main wavelength of that wander along the axis")


@dataclass(frozen=True)
class Dem:
    path: str = spec("", doc="GeoTIFF (.tif) or .npy/.npz, relative to the scene file")
    spacing_m: float = spec(0.0, lo=0.0, hi=1e4, doc="cell size for .npy (0: read from the file)")
    relief_m: float = spec(0.0, lo=0.0, hi=1e4, doc="rescale the DEM's max-min relief to this (0: keep)")
    extent_m: float = spec(0.0, lo=0.0, hi=1e6, doc="resample the DEM to span this square (0: keep)")


@dataclass(frozen=True)
class Blocks:
    law: str = spec("golombek", choices=("golombek", "power"), doc="size-frequency law")
    rock_area_fraction: float = spec(0.05, lo=0.0, hi=0.6, rec=(0.005, 0.3),
                                     doc="Golombek & Rapp k: total fractional area covered by blocks")
    density_per_km2: float = spec(150.0, lo=0.0, hi=1e7,
                                  doc="power law: blocks of at least reference_diameter_m per km^2")
    power_exponent: float = spec(3.0, lo=0.5, hi=8.0, rec=(1.5, 5.0), doc="power law: N(>=D) ~ D^-exponent")
    reference_diameter_m: float = spec(10.0, lo=0.01, hi=1000.0)
    diameter_min_m: float = spec(0.5, lo=0.01, hi=1000.0, doc="smallest block placed")
    diameter_max_m: float = spec(20.0, lo=0.01, hi=2000.0, doc="largest block placed")
    height_ratio: float = spec(0.5, lo=0.05, hi=2.0, rec=(0.3, 0.8), doc="block height / diameter")
    placement_extent_m: float = spec(512.0, lo=0.0, hi=1e5, doc="blocks are placed in this square around the target")
    planted: list = spec([], doc="extra blocks: list of {position_m=[x,y], diameter_m}")
    power_tail_from_m: float = spec(0.0, lo=0.0, hi=2000.0,
                                    doc="law 'golombek': from this diameter up the power law takes over (hybrid); 0: off")


@dataclass(frozen=True)
class Materials:
    ice_slope_deg: float = spec(25.0, lo=0.0, hi=90.0, doc="above this slope the surface is exposed ice")
    snow_albedo: float = spec(0.95, lo=0.0, hi=1.5, doc="single-scattering albedo of the plume-fallout snow")
    ice_albedo: float = spec(0.7, lo=0.0, hi=1.5)
    block_albedo: float = spec(0.8, lo=0.0, hi=1.5)
    albedo_noise: float = spec(0.04, lo=0.0, hi=0.5, doc="relative albedo variation (texture)")


@dataclass(frozen=True)
class Temperature:
    background_K: float = spec(75.0, lo=10.0, hi=400.0, rec=(70.0, 85.0))
    stripe_K: float = spec(167.0, lo=10.0, hi=400.0, doc="peak along the tiger-stripe fissure")
    stripe_half_width_m: float = spec(150.0, lo=0.1, hi=10000.0, doc="half width of the warm zone")
    vent_K: float = spec(200.0, lo=10.0, hi=400.0, doc="peak at a vent hot spot")
    vent_radius_m: float = spec(30.0, lo=0.1, hi=5000.0, doc="hot-spot radius (Gaussian sigma)")
    fissure_contrast: float = spec(0.0, lo=0.0, hi=1.0, rec=(0.0, 0.4),
                                   doc="relative std of the fracture-network texture on the warm excess")
    solar_heating: bool = spec(False, doc="add absorbed sunlight by radiative balance (no thermal inertia)")


@dataclass(frozen=True)
class Terrain:
    base: str = spec("canyon", choices=("canyon", "dem", "flat"), doc="base shape under the fractal")
    hurst: float = spec(0.75, lo=0.0, hi=1.0, lo_open=True, rec=(0.5, 0.95),
                        doc="Hurst exponent of the fractal detail")
    fractal_sigma_m: float = spec(6.0, lo=0.0, hi=1000.0,
                                  doc="std of height increments at fractal_reference_length_m")
    fractal_reference_length_m: float = spec(1000.0, lo=1.0, hi=1e6)
    erosion_iterations: int = spec(50, lo=0, hi=10000, rec=(0, 500), doc="thermal-erosion passes (Olsen 2004)")
    erosion_talus_deg: float = spec(30.0, lo=0.0, hi=89.0, doc="slope above which material slides")
    erosion_rate: float = spec(0.5, lo=0.0, hi=1.0, lo_open=True, doc="fraction of the excess moved per pass")
    detail_spacing_m: float = spec(0.0, lo=0.0, hi=100.0, doc="finest spacing the fractal feeds (0: finest level)")
    levels: list = spec([], doc="nested levels, coarse to fine ([[terrain.levels]])")
    canyon: Canyon = spec(Canyon())
    dem: Dem = spec(Dem())
    blocks: Blocks = spec(Blocks())
    materials: Materials = spec(Materials())
    temperature: Temperature = spec(Temperature())


@dataclass(frozen=True)
class Plume:
    name: str = spec()
    position_m: Vec = spec(length=2, doc="vent position (x east, y north)")
    temperature_K: float = spec(197.0, lo=10.0, hi=400.0)
    exclusion_radius_m: float = spec(20.0, lo=0.0, hi=10000.0, doc="planetary-protection keep-out")


@dataclass(frozen=True)
class Illumination:
    sun_azimuth_deg: float = spec(lo=-360.0, hi=360.0, doc="from north toward east")
    sun_elevation_deg: float = spec(lo=-90.0, hi=90.0, doc="above the horizon; may be negative")
    solar_irradiance_W_per_m2: float = spec(14.9, lo=0.0, hi=1e4, doc="at the body's distance (9.58 AU: 14.9)")
    fill_light_fraction: float = spec(0.01, lo=0.0, hi=1.0,
                                      doc="Saturn-shine and terrain-scattered fill, as a fraction of the sun")


@dataclass(frozen=True)
class LanderDispersion:
    """How the real vehicle of a run differs from the nominal one the flight software believes
    (1-sigma, drawn once per run from the run seed; all zero: the vehicle is as specified)."""

    wet_mass_sigma_kg: float = spec(0.0, lo=0.0, hi=1e5, doc="true propellant load (wet mass) about the nominal")
    thrust_scale_sigma: float = spec(0.0, lo=0.0, hi=0.2,
                                     doc="engine gain: the engine produces (1 + b) times the commanded thrust")
    isp_sigma_s: float = spec(0.0, lo=0.0, hi=100.0, doc="true specific impulse about the nominal")
    misalignment_sigma_deg: float = spec(0.0, lo=0.0, hi=5.0,
                                         doc="thrust-line tilt from body +z, in a random azimuth")
    mount_tilt_sigma_deg: float = spec(0.0, lo=0.0, hi=5.0,
                                       doc="each camera, thermal camera and Lidar mount's pointing error")


@dataclass(frozen=True)
class Lander:
    dry_mass_kg: float = spec(lo=1.0, hi=1e6)
    wet_mass_kg: float = spec(lo=1.0, hi=1e6)
    isp_s: float = spec(lo=1.0, hi=1e4, rec=(150.0, 350.0))
    thrust_min_N: float = spec(lo=0.0, hi=1e8, doc="effective (axial) thrust")
    thrust_max_N: float = spec(lo=0.0, hi=1e8, lo_open=True, doc="effective (axial) thrust")
    cant_deg: float = spec(0.0, lo=0.0, hi=80.0, doc="engine cant: mass flow is |T|/(Isp g0 cos cant)")
    throttle_time_constant_s: float = spec(0.1, lo=0.0, hi=10.0)
    misalignment_deg: float = spec(0.0, lo=0.0, hi=10.0)
    attitude_rate_max_deg_per_s: float = spec(10.0, lo=0.1, hi=180.0)
    pointing_max_deg: float = spec(60.0, lo=0.0, hi=90.0, doc="max thrust tilt from vertical")
    footprint_radius_m: float = spec(2.0, lo=0.1, hi=50.0, doc="radius of the landing-gear footprint")
    tipover_slope_deg: float = spec(12.0, lo=0.5, hi=60.0, doc="slope at which the lander tips over")
    clearance_m: float = spec(0.4, lo=0.01, hi=10.0, doc="height of the lowest point above the pads")
    dispersion: LanderDispersion = spec(LanderDispersion(), doc="the real vehicle against the nominal ([lander.dispersion])")


@dataclass(frozen=True)
class Mount:
    position_m: Vec = spec((0.0, 0.0, -0.5), length=3, doc="sensor origin in the lander body frame")
    boresight_tilt_deg: float = spec(0.0, lo=-90.0, hi=90.0, doc="from nadir toward body +x")
    roll_deg: float = spec(0.0, lo=-360.0, hi=360.0, doc="about the boresight")


# Fault injection, per sensor ([sensors.<name>.fault]). A fault acts on the truth side, in the
# plant, between the sensor and the flight software, over scene time [start_s, end_s), or from
# the first tick at or below the true height start_altitude_m (to end_altitude_m): a fault at a
# phase of the descent rather than at a time, whatever the dispersion makes of the timeline.
FAULT_NEVER_S = 1e9


@dataclass(frozen=True)
class _FaultWindow:
    """What every sensor's fault table shares: its mode (each sensor's own list) and when it acts."""

    mode: str = spec("none", choices=("none",), doc="none")
    start_s: float = spec(0.0, lo=-1e9, hi=1e9, doc="scene time the fault begins")
    end_s: float = spec(FAULT_NEVER_S, lo=-1e9, hi=1e9, doc="scene time the fault ends (default 1e9: never)")
    start_altitude_m: float = spec(None, lo=0.0, hi=1e6,
                                   doc="instead of start_s: the fault acts from the first tick whose true height "
                                       "above the ground is at or below this")
    end_altitude_m: float = spec(None, lo=0.0, hi=1e6,
                                 doc="instead of end_s: the fault ends at the first tick at or below this true "
                                     "height (below start_altitude_m)")


@dataclass(frozen=True)
class ImagerFault(_FaultWindow):
    """A camera or thermal-camera fault: fail (no frames), dropout (frames lost at random), stuck
    (the last good frame repeated) or blind (a saturated or a black frame)."""

    mode: str = spec("none", choices=("none", "fail", "dropout", "stuck", "blind"),
                     doc="none | fail | dropout | stuck | blind")
    dropout_probability: float = spec(0.0, lo=0.0, hi=1.0, doc="mode dropout: the chance that each frame is lost")
    blind_level: str = spec("saturated", choices=("saturated", "black"),
                            doc="mode blind: saturated (into the sun) or black (a shadow the camera sees nothing in)")


@dataclass(frozen=True)
class LidarFault(_FaultWindow):
    """A Lidar fault: fail (no frames: a rangefinder that never came on), dropout, stuck, or bias
    (every range off by bias_m, not announced)."""

    mode: str = spec("none", choices=("none", "fail", "dropout", "stuck", "bias"),
                     doc="none | fail | dropout | stuck | bias")
    dropout_probability: float = spec(0.0, lo=0.0, hi=1.0, doc="mode dropout: the chance that each frame is lost")
    bias_m: float = spec(0.0, lo=-1000.0, hi=1000.0, doc="mode bias: added to every range along its beam")


@dataclass(frozen=True)
class StarTrackerFault(_FaultWindow):
    """A star-tracker fault: fail (no answers), dropout, stuck (the last good attitude repeated) or
    bias (a fixed rotation about the tracker's x axis, across the boresight, not announced)."""

    mode: str = spec("none", choices=("none", "fail", "dropout", "stuck", "bias"),
                     doc="none | fail | dropout | stuck | bias")
    dropout_probability: float = spec(0.0, lo=0.0, hi=1.0, doc="mode dropout: the chance that each answer is lost")
    bias_arcsec: float = spec(0.0, lo=-36000.0, hi=36000.0, doc="mode bias: attitude error across the boresight")


@dataclass(frozen=True)
class Camera:
    enabled: bool = spec(True)
    width_px: int = spec(1024, lo=8, hi=8192)
    height_px: int = spec(1024, lo=8, hi=8192)
    fov_deg: float = spec(40.0, lo=1.0, hi=170.0, doc="horizontal field of view")
    rate_hz: float = spec(2.0, lo=0.01, hi=100.0, lo_open=True)
    exposure_s: float = spec(0.01, lo=1e-6, hi=10.0, doc="initial exposure time")
    auto_exposure: bool = spec(True, doc="adapt exposure to keep the median near mid-scale")
    aperture_m: float = spec(0.02, lo=1e-4, hi=1.0, doc="entrance pupil diameter")
    pixel_pitch_m: float = spec(5.5e-6, lo=1e-7, hi=1e-3)
    quantum_efficiency: float = spec(0.6, lo=0.01, hi=1.0)
    full_well_e: float = spec(20000.0, lo=100.0, hi=1e7)
    read_noise_e: float = spec(10.0, lo=0.0, hi=1e4)
    dark_current_e_per_s: float = spec(5.0, lo=0.0, hi=1e6)
    bits: int = spec(8, choices=(8, 12, 16), doc="ADC depth: 8 -> uint8 frames, 12/16 -> uint16")
    supersample: int = spec(2, lo=1, hi=4, doc="NxN supersampling")
    shadows: bool = spec(True)
    shadow_map_px: int = spec(4096, lo=256, hi=16384)
    illuminator_W: float = spec(0.0, lo=0.0, hi=1e5, doc="lander-mounted lamp power (0: off)")
    illuminator_beam_deg: float = spec(60.0, lo=1.0, hi=180.0)
    mount: Mount = spec(Mount())
    fault: ImagerFault = spec(ImagerFault(), doc="fault injection ([sensors.camera.fault])")


@dataclass(frozen=True)
class Thermal:
    enabled: bool = spec(True)
    width_px: int = spec(320, lo=8, hi=4096)
    height_px: int = spec(256, lo=8, hi=4096)
    fov_deg: float = spec(30.0, lo=1.0, hi=170.0)
    rate_hz: float = spec(1.0, lo=0.01, hi=100.0, lo_open=True)
    band_min_um: float = spec(14.0, lo=0.5, hi=1000.0, doc="8-14 um cannot see 75 K ice")
    band_max_um: float = spec(28.0, lo=0.5, hi=1000.0)
    emissivity: float = spec(0.95, lo=0.01, hi=1.0, rec=(0.9, 0.99))
    netd_K: float = spec(0.05, lo=0.0, hi=100.0, doc="NETD at netd_reference_K")
    netd_reference_K: float = spec(300.0, lo=10.0, hi=1000.0)
    mount: Mount = spec(Mount())
    fault: ImagerFault = spec(ImagerFault(), doc="fault injection ([sensors.thermal.fault])")


@dataclass(frozen=True)
class Lidar:
    enabled: bool = spec(True)
    mode: str = spec("flash", choices=("flash", "scan"))
    width_px: int = spec(128, lo=1, hi=4096, doc="flash grid columns / scan beams per line")
    height_px: int = spec(128, lo=1, hi=4096, doc="flash grid rows / scan lines")
    fov_deg: float = spec(20.0, lo=0.1, hi=170.0)
    rate_hz: float = spec(1.0, lo=0.01, hi=1000.0, lo_open=True)
    scan_period_s: float = spec(0.5, lo=1e-4, hi=100.0, doc="scan mode: time to sweep the pattern")
    range_sigma_m: float = spec(0.05, lo=0.0, hi=100.0)
    range_min_m: float = spec(1.0, lo=0.0, hi=1e5)
    range_max_m: float = spec(2000.0, lo=1.0, hi=1e6)
    beam_divergence_mrad: float = spec(1.0, lo=0.0, hi=100.0)
    subrays: int = spec(4, lo=1, hi=64, doc="sub-rays per beam to model divergence")
    return_mode: str = spec("nearest", choices=("nearest", "mean"))
    dropout_probability: float = spec(0.01, lo=0.0, hi=1.0)
    mount: Mount = spec(Mount())
    fault: LidarFault = spec(LidarFault(), doc="fault injection ([sensors.lidar.fault])")


@dataclass(frozen=True)
class Imu:
    rate_hz: float = spec(100.0, lo=1.0, hi=10000.0)
    accel_noise_density_m_per_s2_per_sqrt_hz: float = spec(1e-4, lo=0.0, hi=1.0)
    accel_bias_sigma_m_per_s2: float = spec(1e-4, lo=0.0, hi=1.0)
    accel_bias_random_walk_m_per_s3_per_sqrt_hz: float = spec(1e-6, lo=0.0, hi=1.0)
    accel_scale_factor_ppm: float = spec(100.0, lo=0.0, hi=1e5)
    gyro_noise_density_rad_per_s_per_sqrt_hz: float = spec(1e-5, lo=0.0, hi=1.0)
    gyro_bias_sigma_rad_per_s: float = spec(5e-6, lo=0.0, hi=1.0)
    gyro_bias_random_walk_rad_per_s2_per_sqrt_hz: float = spec(1e-8, lo=0.0, hi=1.0)
    gyro_scale_factor_ppm: float = spec(50.0, lo=0.0, hi=1e5)


@dataclass(frozen=True)
class StarTracker:
    """Attitude from the stars (simulated on the GN&C side from the truth attitude, like the IMU)."""

    enabled: bool = spec(False)
    rate_hz: float = spec(2.0, lo=0.01, hi=100.0, lo_open=True)
    sigma_cross_boresight_arcsec: float = spec(10.0, lo=0.0, hi=3600.0,
                                               doc="1-sigma white noise about the two axes across the boresight")
    sigma_roll_arcsec: float = spec(60.0, lo=0.0, hi=3600.0, doc="1-sigma white noise about the boresight")
    boresight_tilt_deg: float = spec(30.0, lo=-90.0, hi=90.0,
                                     doc="boresight from the body +z axis (up in hover) toward body -x")
    sun_exclusion_deg: float = spec(30.0, lo=0.0, hi=180.0,
                                    doc="no solution while the sun is this close to the boresight")
    dropout_probability: float = spec(0.0, lo=0.0, hi=1.0)
    fail_after_s: float = spec(1e9, lo=0.0, hi=1e9, doc="the tracker stops answering from this time (fault injection)")
    fault: StarTrackerFault = spec(StarTrackerFault(), doc="fault injection ([sensors.star_tracker.fault])")


@dataclass(frozen=True)
class Sensors:
    camera: Camera = spec(Camera())
    thermal: Thermal = spec(Thermal())
    lidar: Lidar = spec(Lidar())
    imu: Imu = spec(Imu())
    star_tracker: StarTracker = spec(StarTracker())


@dataclass(frozen=True)
class InitialState:
    position_m: Vec = spec(length=3, doc="lander position in the scene frame at t = 0")
    velocity_m_per_s: Vec = spec(length=3)
    t_s: float = spec(0.0, lo=-1e9, hi=1e9)
    position_sigma_m: Vec = spec((0.0, 0.0, 0.0), length=3, doc="1-sigma dispersion, per axis")
    velocity_sigma_m_per_s: Vec = spec((0.0, 0.0, 0.0), length=3)
    navigation_position_sigma_m: float = spec(20.0, lo=0.0, hi=1e5, doc="initial estimate error (1 sigma)")
    navigation_velocity_sigma_m_per_s: float = spec(0.5, lo=0.0, hi=1e4)


@dataclass(frozen=True)
class Target:
    position_m: Vec = spec(length=2, doc="nominal landing site (x east, y north); z from the terrain")


@dataclass(frozen=True)
class Requirements:
    landing_radius_m: float = spec(50.0, lo=0.0, hi=1e5, lo_open=True)
    touchdown_vertical_speed_max_m_per_s: float = spec(1.5, lo=0.0, hi=100.0, lo_open=True)
    touchdown_horizontal_speed_max_m_per_s: float = spec(0.5, lo=0.0, hi=100.0)


@dataclass(frozen=True)
class Guidance:
    intervals: int = spec(60, lo=5, hi=1000)
    discretization: str = spec("zoh", choices=("zoh", "foh"))
    glide_slope_deg: float = spec(10.0, lo=0.0, hi=89.0, doc="measured from the horizontal")
    speed_max_m_per_s: float = spec(150.0, lo=0.0, hi=1e4, lo_open=True)
    replan_period_s: float = spec(10.0, lo=0.1, hi=1e4)
    terminal_gate_altitude_m: float = spec(15.0, lo=0.0, hi=1000.0, doc="below: vertical descent (TG)")
    terminal_descent_speed_m_per_s: float = spec(0.8, lo=0.01, hi=10.0)
    plan_thrust_max_fraction: float = spec(0.9, lo=0.3, hi=1.0,
                                           doc="plans use this share of thrust_max_N: the rest is the "
                                               "controller's margin against a late, bang-bang brake")
    cutoff_altitude_m: float = spec(0.0, lo=0.0, hi=1000.0,
                                    doc="engine cut-off: at or below this height above the target the engine is "
                                        "shut and the lander falls freely to touchdown, as in the paper's TG-to-TD "
                                        "phase (0: powered all the way down; at most terminal_gate_altitude_m)")


@dataclass(frozen=True)
class Navigation:
    detector: str = spec("orb", choices=("orb", "sift", "akaze"), doc="SURF is non-free in OpenCV")
    max_landmarks: int = spec(80, lo=3, hi=2000)
    pixel_sigma_px: float = spec(1.0, lo=0.01, hi=50.0)
    use_camera: bool = spec(True)
    use_thermal: bool = spec(True)
    use_lidar: bool = spec(True)
    map_relative: bool = spec(True, doc="localise against the orbital prior map at high gate")
    orbital_map_spacing_m: float = spec(4.0, lo=0.1, hi=1000.0)
    orbital_sun_azimuth_deg: float = spec(120.0, lo=-360.0, hi=360.0, doc="illumination of the prior map")
    orbital_sun_elevation_deg: float = spec(25.0, lo=-90.0, hi=90.0)
    lidar_landmarks: bool = spec(False, doc="also track features of the Lidar elevation image as 3-D landmarks")
    dem_fix_bootstrap_draws: int = spec(0, lo=0, hi=64,
                                        doc="re-fit each Lidar-to-DEM fix on this many fresh draws of the DEM error and "
                                            "use their spread as its covariance (0: fixed floors; README Navigation)")
    dem_fix: bool = spec(True, doc="absolute 3-D fixes from Lidar clouds registered on the orbital DEM (needs "
                                   "map_relative; false: the DEM serves only as the altimeter's ground height)")
    mode: str = spec("slam", choices=("slam", "imu_only"),
                     doc="imu_only: dead reckoning from the initial estimate (no sensor aiding), for comparison")


@dataclass(frozen=True)
class Hda:
    rate_hz: float = spec(0.2, lo=0.001, hi=100.0, lo_open=True)
    start_altitude_m: float = spec(800.0, lo=0.0, hi=1e5, doc="HDA runs below this altitude")
    stop_altitude_m: float = spec(40.0, lo=0.0, hi=1e5, doc="last retarget above this altitude")
    map_cells: int = spec(256, lo=8, hi=4096)
    map_cell_m: float = spec(0.5, lo=0.01, hi=100.0)
    retarget_margin: float = spec(0.25, lo=0.0, hi=10.0, doc="hysteresis: a new site must score this much better")
    min_clearance_m: float = spec(3.0, lo=0.0, hi=100.0,
                                  doc="safe ground needed around a chosen site beyond the footprint (landing dispersion)")
    hazard_margin_m: float = spec(1.25, lo=0.0, hi=100.0,
                                  doc="keep-out margin grown around every flagged hazard (a cell's safety is the "
                                      "lowest within this radius)")
    camera_variance_max: float = spec(0.1, lo=0.0, hi=1e6, lo_open=True,
                                      doc="camera image-roughness scale (median-normalised variance), used when "
                                          "camera_variance_max_x_median = 0; calibrate with "
                                          "python -m gnc_client.report.hda_calibrate")
    camera_variance_max_x_median: float = spec(6.0, lo=0.0, hi=1e6,
                                               doc="camera image-roughness scale as a multiple of each frame's "
                                                   "median variance (a constant-false-alarm scale; 0: use "
                                                   "camera_variance_max)")
    thermal_variance_max: float = spec(4.0, lo=0.0, hi=1e6, lo_open=True,
                                       doc="thermal image-roughness scale, image units^2; see hda_calibrate")
    max_divert_m: float = spec(40.0, lo=0.0, hi=1e5,
                               doc="retargets stay within this distance of the nominal target (the landing "
                                   "requirement's circle less the landing error); the HDA map is centred there")
    anchor_site: bool = spec(True, doc="hold the chosen site relative to the terrain: it enters the navigation "
                                       "filter as a point correlated with the pose of the map that chose it, so "
                                       "later absolute fixes move it with the lander (false: fly it as a fixed "
                                       "scene point)")
    plane_fit: str = spec("lstsq", choices=("lstsq", "lmeds"),
                          doc="Lidar plane fit per footprint: lstsq (least squares, fast) or lmeds (least median "
                              "of squares, the paper's: robust to a block inside the footprint, slower)")
    reach_shrink: float = spec(1.0, lo=0.0, hi=1.0, lo_open=True,
                               doc="scale of the reachability ellipse's semi-axes (1: the ballistic-plus-divert "
                                   "ellipse; the paper shrank it, e.g. 0.5, where G-FOLD reached less)")
    scan_dither_max: int = spec(3, lo=1, hi=8,
                                doc="HDA Lidar mosaic: up to this many x this many scans per cycle, offset by "
                                    "fractions of a beam, where one scan's beams are sparser than the map cells")
    site_preference: str = spec("nominal", choices=("room", "nominal"),
                                doc="how a retarget picks its site: nominal (the safe site with min_clearance_m of "
                                    "room nearest the nominal target, the science site the landing is for) or room "
                                    "(the centre of the largest good area)")
    closer_by_m: float = spec(2.0, lo=0.0, hi=1e4,
                              doc="site_preference nominal: a safe target gives way only to a site this much "
                                  "nearer the nominal target")


@dataclass(frozen=True)
class Simulation:
    dt_s: float = spec(0.1, lo=1e-4, hi=10.0)
    max_time_s: float = spec(600.0, lo=1.0, hi=1e6)


@dataclass(frozen=True)
class Scene:
    """A whole scene, as read from one TOML file."""

    scene: SceneInfo = spec()
    site: Site = spec()
    terrain: Terrain = spec()
    illumination: Illumination = spec()
    lander: Lander = spec()
    initial_state: InitialState = spec()
    target: Target = spec()
    body: BodySection = spec(BodySection())
    plumes: list = spec([], doc="plume sources ([[plumes]])")
    sensors: Sensors = spec(Sensors())
    requirements: Requirements = spec(Requirements())
    guidance: Guidance = spec(Guidance())
    navigation: Navigation = spec(Navigation())
    hda: Hda = spec(Hda())
    simulation: Simulation = spec(Simulation())
    source_path: str = field(default="", compare=False, metadata={"internal": True})
    # How records name the scene: the path as the user gave it (never resolved to an absolute
    # machine path) and the SHA-256 of the file's text, which pins the exact content.
    source_label: str = field(default="", compare=False, metadata={"internal": True})
    source_sha256: str = field(default="", compare=False, metadata={"internal": True})

    # Derived views, so consumers do not rebuild them.
    @property
    def seed(self) -> int:
        return self.scene.seed

    @property
    def body_constants(self) -> Body:
        return get_body(self.body.name)

    @property
    def site_frame(self) -> SiteFrame:
        return SiteFrame(self.body_constants, self.site.latitude_deg, self.site.longitude_deg)

    @property
    def sun_direction_scene(self):
        return sun_direction_scene(self.illumination.sun_azimuth_deg, self.illumination.sun_elevation_deg)

    @property
    def source_dir(self) -> Path:
        return Path(self.source_path).parent if self.source_path else SCENES_DIR

    def level_centre_m(self, level: Level) -> tuple[float, float]:
        return tuple(level.centre_m) if level.centre_m is not None else tuple(self.target.position_m)


# Element types of list-valued keys.
_LIST_ITEMS = {(Terrain, "levels"): Level, (Scene, "plumes"): Plume}


@dataclass(frozen=True)
class PlantedBlock:
    position_m: Vec = spec(length=2)
    diameter_m: float = spec(lo=0.05, hi=500.0)


_LIST_ITEMS[(Blocks, "planted")] = PlantedBlock


# ---------------------------------------------------------------------------
# The validator


class _Ctx:
    def __init__(self, file: str):
        self.file = file

    def fail(self, key: str, rule: str, value: Any) -> typing.NoReturn:
        raise SceneError(f"{self.file}: key '{key}': {rule}, got {value!r}")

    def warn(self, key: str, rule: str, value: Any) -> None:
        warnings.warn(f"{self.file}: key '{key}': {rule}, got {value!r}", SceneWarning, stacklevel=4)


def _check_number(ctx: _Ctx, key: str, value: Any, kind: type, meta: dict) -> Any:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        ctx.fail(key, "must be a number" if kind is float else "must be an integer", value)
    if kind is int:
        if not isinstance(value, int):
            ctx.fail(key, "must be an integer", value)
    else:
        value = float(value)
        if not math.isfinite(value):
            ctx.fail(key, "must be finite", value)
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
        ctx.fail(key, f"must be {'>' if meta.get('lo_open') else '>='} {lo}", value)
    if hi is not None and (value > hi or (meta.get("hi_open") and value == hi)):
        ctx.fail(key, f"must be {'<' if meta.get('hi_open') else '<='} {hi}", value)
    rec = meta.get("rec")
    if rec is not None and not (rec[0] <= value <= rec[1]):
        ctx.warn(key, f"is outside the recommended range [{rec[0]}, {rec[1]}]", value)
    return value


def _convert(ctx: _Ctx, key: str, value: Any, kind: Any, meta: dict, owner: type, name: str) -> Any:
    choices = meta.get("choices")
    if dataclasses.is_dataclass(kind):
        if not isinstance(value, dict):
            ctx.fail(key, "must be a table", value)
        return _build(ctx, kind, value, key)
    if kind is list:
        item = _LIST_ITEMS[(owner, name)]
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            ctx.fail(key, "must be an array of tables", value)
        return tuple(_build(ctx, item, v, f"{key}[{i}]") for i, v in enumerate(value))
    if kind is Vec:
        n = meta.get("length")
        if not isinstance(value, list):
            ctx.fail(key, f"must be an array of {n} numbers", value)
        if n is not None and len(value) != n:
            ctx.fail(key, f"must have exactly {n} elements", value)
        return tuple(_check_number(ctx, f"{key}[{i}]", v, float, {}) for i, v in enumerate(value))
    if kind is bool:
        if not isinstance(value, bool):
            ctx.fail(key, "must be true or false", value)
        return value
    if kind in (int, float):
        value = _check_number(ctx, key, value, kind, meta)
    elif kind is str:
        if not isinstance(value, str):
            ctx.fail(key, "must be a string", value)
        if choices is not None:
            value_norm = value.strip().lower()
            if value_norm not in choices:
                ctx.fail(key, f"must be one of {list(choices)}", value)
            return value_norm
    if choices is not None and value not in choices:
        ctx.fail(key, f"must be one of {list(choices)}", value)
    return value


def _build(ctx: _Ctx, cls: type, table: dict, prefix: str):
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    for key in table:
        if key not in fields:
            full = f"{prefix}.{key}" if prefix else key
            close = difflib.get_close_matches(key, list(fields), n=1, cutoff=0.6)
            hint = f" (did you mean '{close[0]}'?)" if close else f" (known keys: {', '.join(fields)})"
            ctx.fail(full, "is not a known key" + hint, table[key])
    kwargs = {}
    for name, f in fields.items():
        full = f"{prefix}.{name}" if prefix else name
        if name not in table:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                ctx.fail(full, "is required", "<missing>")
            if f.default_factory is not dataclasses.MISSING and hints[name] is list:
                kwargs[name] = tuple(f.default_factory())
            continue
        kind = hints[name]
        if typing.get_origin(kind) is tuple or kind is tuple:
            kind = Vec
        kwargs[name] = _convert(ctx, full, table[name], kind, f.metadata, cls, name)
    return cls(**kwargs)


def _raw_fault_table(raw: dict, sensor: str) -> dict:
    """``[sensors.<sensor>.fault]`` as written in the file ({} when absent)."""
    table = raw.get("sensors", {}).get(sensor, {}).get("fault", {}) if isinstance(raw, dict) else {}
    return table if isinstance(table, dict) else {}


def _cross_check(ctx: _Ctx, s: Scene, raw: dict | None = None) -> None:
    """Rules that tie several keys together (``raw``: the file's tables as written)."""
    raw = raw or {}
    L = s.lander
    if L.dry_mass_kg >= L.wet_mass_kg:
        ctx.fail("lander.dry_mass_kg", f"must be below lander.wet_mass_kg ({L.wet_mass_kg})", L.dry_mass_kg)
    if L.thrust_min_N >= L.thrust_max_N:
        ctx.fail("lander.thrust_min_N", f"must be below lander.thrust_max_N ({L.thrust_max_N})", L.thrust_min_N)
    g = s.body_constants.surface_gravity_m_per_s2
    if L.thrust_max_N <= L.wet_mass_kg * g:
        ctx.fail("lander.thrust_max_N", f"must exceed the wet weight ({L.wet_mass_kg * g:.1f} N) to land", L.thrust_max_N)
    if L.thrust_min_N >= L.dry_mass_kg * g:
        ctx.warn("lander.thrust_min_N", f"exceeds the dry weight ({L.dry_mass_kg * g:.1f} N): the lander cannot hover when light", L.thrust_min_N)
    T = s.terrain
    if not T.levels:
        ctx.fail("terrain.levels", "must hold at least one level", [])
    prev = None
    for i, lev in enumerate(T.levels):
        key = f"terrain.levels[{i}]"
        ratio = lev.extent_m / lev.spacing_m
        n = round(ratio)
        if abs(ratio - n) > 1e-9 * ratio or n < 4 or (n & (n - 1)) != 0:
            ctx.fail(f"{key}.extent_m", f"extent_m / spacing_m must be a power of two >= 4 (spacing {lev.spacing_m})", lev.extent_m)
        if n > 8192:
            ctx.fail(f"{key}.extent_m", "a level may hold at most 8193 x 8193 cells", lev.extent_m)
        if prev is not None:
            r = prev.spacing_m / lev.spacing_m
            if r < 1.5 or abs(r - round(r)) > 1e-9 or (round(r) & (round(r) - 1)) != 0:
                ctx.fail(f"{key}.spacing_m", f"must be the coarser level's spacing ({prev.spacing_m}) over a power of two", lev.spacing_m)
            pc, c = s.level_centre_m(prev), s.level_centre_m(lev)
            for k in range(2):
                if abs(c[k] - pc[k]) + lev.extent_m / 2 > prev.extent_m / 2 - 2 * prev.spacing_m:
                    ctx.fail(f"{key}.extent_m", f"the level must lie inside {prev.name!r} with a two-cell margin", lev.extent_m)
            for k in range(2):
                edge = c[k] - lev.extent_m / 2 - (pc[k] - prev.extent_m / 2)
                if abs(edge / prev.spacing_m - round(edge / prev.spacing_m)) > 1e-6:
                    ctx.fail(f"{key}.centre_m", f"the level's edges must fall on the coarser grid (spacing {prev.spacing_m})", c)
        prev = lev
    finest = T.levels[-1]
    fc = s.level_centre_m(finest)
    tx, ty = s.target.position_m
    if max(abs(tx - fc[0]), abs(ty - fc[1])) > finest.extent_m / 2:
        ctx.fail("target.position_m", f"must lie inside the finest level {finest.name!r}", s.target.position_m)
    coarse = T.levels[0]
    cc = s.level_centre_m(coarse)
    x, y, z = s.initial_state.position_m
    if max(abs(x - cc[0]), abs(y - cc[1])) > coarse.extent_m / 2:
        ctx.fail("initial_state.position_m", f"must lie over the coarsest level {coarse.name!r}", s.initial_state.position_m)
    if T.base == "dem" and not T.dem.path:
        ctx.fail("terrain.dem.path", "is required when terrain.base = 'dem'", T.dem.path)
    B = T.blocks
    if B.diameter_min_m >= B.diameter_max_m:
        ctx.fail("terrain.blocks.diameter_min_m", f"must be below diameter_max_m ({B.diameter_max_m})", B.diameter_min_m)
    if B.law == "golombek" and B.diameter_min_m < finest.spacing_m * 2:
        ctx.warn("terrain.blocks.diameter_min_m", f"is under two cells of the finest level ({finest.spacing_m} m): such blocks are not resolved", B.diameter_min_m)
    th = s.sensors.thermal
    if th.band_min_um >= th.band_max_um:
        ctx.fail("sensors.thermal.band_min_um", f"must be below band_max_um ({th.band_max_um})", th.band_min_um)
    if th.band_max_um <= 14.0:
        ctx.warn("sensors.thermal.band_max_um", "a band ending at or below 14 um cannot see 75 K ice", th.band_max_um)
    li = s.sensors.lidar
    if li.range_min_m >= li.range_max_m:
        ctx.fail("sensors.lidar.range_min_m", f"must be below range_max_m ({li.range_max_m})", li.range_min_m)
    for name in FAULT_SENSORS:
        _check_fault(ctx, f"sensors.{name}", getattr(s.sensors, name), _raw_fault_table(raw, name))
    names = [p.name for p in s.plumes]
    if len(set(names)) != len(names):
        ctx.fail("plumes", "plume names must be unique", names)
    G = s.guidance
    if G.cutoff_altitude_m > G.terminal_gate_altitude_m:
        ctx.fail("guidance.cutoff_altitude_m",
                 f"must not exceed guidance.terminal_gate_altitude_m ({G.terminal_gate_altitude_m})",
                 G.cutoff_altitude_m)
    if s.hda.stop_altitude_m >= s.hda.start_altitude_m:
        ctx.fail("hda.stop_altitude_m", f"must be below hda.start_altitude_m ({s.hda.start_altitude_m})", s.hda.stop_altitude_m)


#: The sensors with a [sensors.<name>.fault] table.
FAULT_SENSORS = ("camera", "thermal", "lidar", "star_tracker")


def _check_fault(ctx: _Ctx, key: str, sensor: Any, raw_table: dict | None = None) -> None:
    """A fault's keys must fit its mode: one start (a time or a height) and at most one end, a
    window that ends after it begins, and each mode's parameter set only for that mode (a
    parameter the mode ignores is a mistake, not a no-op). ``raw_table``: the fault table as
    written (which keys were given: a default cannot tell)."""
    f = sensor.fault
    k = f"{key}.fault"
    given = set(raw_table or ())
    if "start_s" in given and "start_altitude_m" in given:
        ctx.fail(f"{k}.start_altitude_m", f"exactly one of start_s and start_altitude_m may be given "
                                          f"(start_s is {f.start_s})", f.start_altitude_m)
    if "end_s" in given and "end_altitude_m" in given:
        ctx.fail(f"{k}.end_altitude_m", f"at most one of end_s and end_altitude_m may be given "
                                        f"(end_s is {f.end_s})", f.end_altitude_m)
    if f.start_altitude_m is not None and f.end_altitude_m is not None and f.end_altitude_m >= f.start_altitude_m:
        ctx.fail(f"{k}.end_altitude_m", f"must be below {k}.start_altitude_m ({f.start_altitude_m}): the "
                                        "lander descends", f.end_altitude_m)
    if f.start_altitude_m is None and f.end_s <= f.start_s:
        ctx.fail(f"{k}.end_s", f"must be after {k}.start_s ({f.start_s})", f.end_s)
    if f.mode == "dropout" and f.dropout_probability <= 0.0:
        ctx.fail(f"{k}.dropout_probability", "must be > 0 when mode = 'dropout'", f.dropout_probability)
    if f.mode != "dropout" and f.dropout_probability != 0.0:
        ctx.fail(f"{k}.dropout_probability", f"applies only to mode 'dropout' (mode is {f.mode!r})",
                 f.dropout_probability)
    bias_key = next((n for n in ("bias_m", "bias_arcsec") if hasattr(f, n)), None)
    if bias_key is not None:
        b = getattr(f, bias_key)
        if f.mode == "bias" and b == 0.0:
            ctx.fail(f"{k}.{bias_key}", "must be nonzero when mode = 'bias'", b)
        if f.mode != "bias" and b != 0.0:
            ctx.fail(f"{k}.{bias_key}", f"applies only to mode 'bias' (mode is {f.mode!r})", b)
    if f.mode != "none" and not sensor.enabled:
        ctx.warn(f"{k}.mode", f"has no effect: {key} is disabled", f.mode)


def parse_scene(text: str, source: str = "<string>") -> Scene:
    """Validate TOML text into a :class:`Scene`; errors name ``source``."""
    ctx = _Ctx(source)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{source}: not valid TOML: {exc}") from None
    scene = _build(ctx, Scene, raw, "")
    scene = dataclasses.replace(scene, source_path=str(source), source_label=str(source),
                                source_sha256=hashlib.sha256(text.encode("utf-8")).hexdigest())
    _cross_check(ctx, scene, raw)
    return scene


def shipped_scenes() -> list[str]:
    """Names of the scenes shipped with the package (``scenes/*.toml``), for ``land NAME`` and error messages."""
    return sorted(f.stem for f in SCENES_DIR.glob("*.toml"))


def resolve_scene_path(path: str | Path) -> Path:
    """A scene file as given, else a shipped scene by file name or by name: ``test_small`` -> scenes/test_small.toml.

    Only a bare name (no directory part) that names no file here falls back to the shipped scenes.
    """
    p = Path(path)
    if p.exists() or p.is_absolute() or p.parent != Path("."):
        return p
    shipped = SCENES_DIR / (p.name if p.name.endswith(".toml") else f"{p.name}.toml")
    return shipped if shipped.is_file() else p


def load_scene(path: str | Path | None = None) -> Scene:
    """Read and validate a scene file (default: the Baghdad Sulcus scene), or a shipped scene by name."""
    p = resolve_scene_path(path) if path is not None else DEFAULT_SCENE
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SceneError(f"{p}: scene file not found (a bare name picks a shipped scene: "
                         f"{', '.join(shipped_scenes())})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{p}: cannot read scene file: {exc}") from None
    scene = parse_scene(text, str(p.resolve()))
    return dataclasses.replace(scene, source_label=_scene_label(Path(path) if path is not None else p, p))


def _scene_label(given: Path, found: Path) -> str:
    """The path as given, relative to the working directory; a file under neither it nor ``scenes/`` by name."""
    if found.parent.resolve() == SCENES_DIR.resolve() and given.parent == Path("."):
        return found.name
    if not given.is_absolute():
        return given.as_posix()
    try:
        return given.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return found.name


def scene_identity(scene: Scene) -> dict:
    """How a run or campaign record names its scene: the path as given, the name, the content digest."""
    return {"path": scene.source_label, "name": scene.scene.name, "sha256": scene.source_sha256}


def replace_seed(scene: Scene, seed: int) -> Scene:
    if int(seed) < 0:
        raise SceneError(f"{scene.source_path}: seed must be >= 0, got {seed}")
    return dataclasses.replace(scene, scene=dataclasses.replace(scene.scene, seed=int(seed)))


def describe_keys(cls: type = Scene, prefix: str = "") -> list[str]:
    """One line per key, for the README and `--help` texts."""
    out = []
    for f in dataclasses.fields(cls):
        if f.metadata.get("internal"):
            continue
        full = f"{prefix}.{f.name}" if prefix else f.name
        kind = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(kind):
            out += describe_keys(kind, full)
        elif kind is list and (cls, f.name) in _LIST_ITEMS:
            out += describe_keys(_LIST_ITEMS[(cls, f.name)], full + "[]")
        else:
            out.append(f"{full}: {f.metadata.get('doc', '')}".rstrip(": "))
    return out
