"""Metadata layers on the level grids: material, albedo, surface temperature.

* material (uint8): 0 snow where the slope is below terrain.materials.ice_slope_deg
  (plume fallout settles on low slopes), 1 exposed ice above it (loose material
  slid off), 2 ice block where a block raised the surface.
* albedo (float32): the material's albedo times (1 + albedo_noise * n), n a
  unit-std procedural value noise of scene (x, y) with wavelengths from 2 cells
  to 64 m, clipped to +/- 3 std. It is a function of position, so coarse and
  fine levels agree where they overlap.
* temperature_K (float32): the endogenic temperature is background_K; plus (canyon
  base only) a warm band along the canyon axis (the fissure), peaking at stripe_K,
  falling to half its excess at stripe_half_width_m; plus a Gaussian hot spot (sigma
  vent_radius_m) around every vent, peaking at that plume's temperature_K; capped at vent_K.
  - fissure_contrast > 0 multiplies the excess over background_K by (1 + c n), n a unit-std
    value noise (wavelengths 64 m to 2 cells, its own key) clipped to +/- 3 std: heat reaches
    the surface through a fracture network, not as a smooth Gaussian, and without that
    detail a thermal image of the warm zone has nothing to track [P].
  - solar_heating adds absorbed sunlight by instantaneous radiative balance,
    eps sigma T^4 = eps sigma T_endo^4 + (1 - albedo) S max(0, n . s), with the local
    normal n from the height field, the albedo layer, eps the thermal camera's emissivity.
    It neglects thermal inertia (no lag, no memory of shadow) and cast shadows (only the
    local incidence counts): at a 12 deg sun it adds about 1.5 K to flat 75 K snow (albedo
    0.95), 5 K to a 30 deg sunward snow slope, up to 28 K to a sunward ice wall (albedo 0.7),
    and at most 4 K in the 167 K stripe.
"""
from __future__ import annotations

import math

import numpy as np

from .canyon import across_axis_grid, across_axis_m, meander_phase
from .fractal import value_noise_grid

MATERIAL_SNOW, MATERIAL_ICE, MATERIAL_BLOCK = 0, 1, 2
STEFAN_BOLTZMANN_W_PER_M2_K4 = 5.670374419e-8      # CODATA 2018, exact in SI

__all__ = ["MATERIAL_SNOW", "MATERIAL_ICE", "MATERIAL_BLOCK", "slope_rad", "material_layer",
           "albedo_layer", "temperature_layer"]


def slope_tan(height_m: np.ndarray, spacing_m: float) -> np.ndarray:
    """|grad z| (tangent of the slope) by central differences, float32."""
    gy, gx = np.gradient(np.asarray(height_m, dtype=np.float32), np.float32(spacing_m))
    return np.hypot(gx, gy, out=gx)


def slope_rad(height_m: np.ndarray, spacing_m: float) -> np.ndarray:
    return np.arctan(slope_tan(height_m, spacing_m))


def material_layer(slope_tangent: np.ndarray, block_mask: np.ndarray, ice_slope_deg: float) -> np.ndarray:
    """From |grad z| (see slope_tan): comparing tangents avoids an arctan per cell."""
    m = (slope_tangent > np.float32(math.tan(math.radians(ice_slope_deg)))).astype(np.uint8)
    m[block_mask] = MATERIAL_BLOCK
    return m


def albedo_layer(material: np.ndarray, x_m: np.ndarray, y_m: np.ndarray, spacing_m: float,
                 materials, noise_key: int) -> np.ndarray:
    table = np.array([materials.snow_albedo, materials.ice_albedo, materials.block_albedo], dtype=np.float32)
    base = table[material]
    if materials.albedo_noise <= 0:
        return base
    base *= _relative_texture(x_m, y_m, spacing_m, noise_key, materials.albedo_noise)
    return base


def _relative_texture(x_m, y_m, spacing_m: float, noise_key: int, contrast: float) -> np.ndarray:
    """1 + contrast n, n the unit-std value noise of octaves 64 m .. 2 cells, clipped to +/- 3."""
    lam = []
    w = 64.0
    while w >= 2.0 * spacing_m and len(lam) < 8:
        lam.append(w)
        w /= 2.0
    if not lam:
        lam = [2.0 * spacing_m]
    n = value_noise_grid(x_m, y_m, noise_key, lam)
    np.clip(n, -3.0, 3.0, out=n)
    n *= np.float32(contrast)
    n += np.float32(1.0)
    return n


def temperature_layer(scene, x_m: np.ndarray, y_m: np.ndarray, *, height_m: np.ndarray | None = None,
                      spacing_m: float | None = None, albedo: np.ndarray | None = None,
                      noise_key: int = 0) -> np.ndarray:
    """Surface temperature (K, float32) on the grid x_m (columns) x y_m (rows).

    height_m, spacing_m and albedo (same grid) are needed by solar_heating, spacing_m and
    noise_key by fissure_contrast (one key per scene, so that levels agree where they overlap).
    """
    T = scene.terrain.temperature
    out = _endogenic_temperature_K(scene, x_m, y_m)
    if T.fissure_contrast > 0.0:
        if spacing_m is None:
            raise ValueError("temperature_layer: terrain.temperature.fissure_contrast needs spacing_m")
        bg = np.float32(T.background_K)
        out -= bg
        mod = _relative_texture(x_m, y_m, spacing_m, noise_key, T.fissure_contrast)
        np.maximum(mod, np.float32(0.0), out=mod)
        out *= mod
        out += bg
        np.minimum(out, np.float32(T.vent_K), out=out)
    if T.solar_heating:
        if height_m is None or albedo is None or spacing_m is None:
            raise ValueError("temperature_layer: terrain.temperature.solar_heating needs height_m, spacing_m "
                             "and albedo")
        out = _with_solar_heating(out, height_m, spacing_m, albedo, scene)
    return out


def _with_solar_heating(T_endo_K, height_m, spacing_m: float, albedo, scene) -> np.ndarray:
    s = scene.sun_direction_scene
    gy, gx = np.gradient(np.asarray(height_m, dtype=np.float32), np.float32(spacing_m))
    # n = (-gx, -gy, 1) / |.|, so n . s = (s_z - gx s_x - gy s_y) / sqrt(1 + gx^2 + gy^2)
    cos_i = np.float32(s[2]) - gx * np.float32(s[0]) - gy * np.float32(s[1])
    norm = np.sqrt(1.0 + gx * gx + gy * gy, dtype=np.float32)
    del gx, gy
    cos_i /= norm
    np.maximum(cos_i, np.float32(0.0), out=cos_i)
    eps = float(scene.sensors.thermal.emissivity)
    absorbed = np.clip(np.float32(1.0) - np.asarray(albedo, np.float32), np.float32(0.0), np.float32(1.0))
    absorbed *= cos_i
    absorbed *= np.float32(scene.illumination.solar_irradiance_W_per_m2 / (eps * STEFAN_BOLTZMANN_W_PER_M2_K4))
    T4 = np.asarray(T_endo_K, np.float32) ** 4
    T4 += absorbed
    return np.sqrt(np.sqrt(T4, out=T4), out=T4)


def _endogenic_temperature_K(scene, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
    T = scene.terrain.temperature
    c = scene.terrain.canyon
    x_m = np.asarray(x_m, dtype=np.float64)
    y_m = np.asarray(y_m, dtype=np.float64)
    phase = meander_phase(scene.seed)
    if scene.terrain.base == "canyon":
        q = math.sqrt(math.log(2.0)) / T.stripe_half_width_m
        d = across_axis_grid(c, x_m, y_m, phase)
        d *= np.float32(q)
        np.square(d, out=d)
        np.negative(d, out=d)
        out = np.exp(d, out=d)
        out *= np.float32(T.stripe_K - T.background_K)
        out += np.float32(T.background_K)
    else:
        out = np.full((len(y_m), len(x_m)), T.background_K, dtype=np.float32)
    for p in scene.plumes:
        px, py = p.position_m
        if scene.terrain.base == "canyon":
            d0 = float(across_axis_m(c, px, py, phase))
            here = T.background_K + (T.stripe_K - T.background_K) * math.exp(-math.log(2.0) * (d0 / T.stripe_half_width_m) ** 2)
        else:
            here = T.background_K
        amp = p.temperature_K - here
        if amp <= 0:
            continue
        # exp(-r^2 / 2 s^2) = exp(-dx^2 / 2 s^2) exp(-dy^2 / 2 s^2): an outer product
        gx = np.exp(-0.5 * ((x_m - px) / T.vent_radius_m) ** 2).astype(np.float32)
        gy = (amp * np.exp(-0.5 * ((y_m - py) / T.vent_radius_m) ** 2)).astype(np.float32)
        cols = np.flatnonzero(gx > 1e-7)
        rows = np.flatnonzero(gy > 1e-7 * max(amp, 1.0))
        if len(cols) and len(rows):
            out[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1] += gy[rows[0]:rows[-1] + 1, None] * gx[None, cols[0]:cols[-1] + 1]
    np.minimum(out, np.float32(T.vent_K), out=out)
    return out
