"""Ice blocks: size-frequency laws, placement and rounded geometry.

Laws (terrain.blocks.law):

* "golombek" (Golombek & Rapp 1997): cumulative fractional area of blocks of
  diameter >= D is F(D) = k exp(-q D), q = 1.79 + 0.152 / k (D in metres,
  k = rock_area_fraction). The number density follows as
  dN/dD = 4 k q exp(-q D) / (pi D^2) per m^2.
* "power": N(>=D) = density_per_km2 * (D / reference_diameter_m) ** -power_exponent
  per km^2.
* the hybrid (law = "golombek" with power_tail_from_m > 0; Pajola et al. 2021
  find power laws for the large blocks): Golombek & Rapp below power_tail_from_m,
  the power law (density_per_km2 at reference_diameter_m) from there up.

Both are truncated to [diameter_min_m, diameter_max_m]; the count in the
placement square (placement_extent_m on a side, centred on the target) is
Poisson with the law's expectation, positions are uniform.

Plausibility of the paper's "up to 1500 +/- 450 blocks > 10 m per km^2"
(Martens et al. 2015, unconfirmed): 1500 discs of exactly 10 m already cover
pi * 5^2 * 1500 = 0.118 km^2, 12 % of the ground; with a power-law tail of
cumulative exponent b the blocks >= 10 m cover 12 % * b / (b - 2) (b = 3: 35 %;
b = 2.5: 59 %; b = 2 diverges logarithmically with the largest block), and the
smaller debris comes on top. That is a boulder field, not the "undulating terrain
covered with numerous icy blocks" the same paragraph describes. Extrapolated
with b = 3 it means about 100 blocks >= 25 m per km^2, while Pajola et al. 2021
counted about 17,000 blocks of 25-366 m near three sulci, which over any survey
area of thousands of km^2 is of order one per km^2 or less. Golombek & Rapp cannot
produce it at all: even at k = 0.3 (a Viking-2-like rock field) their law gives
1e-7 blocks >= 10 m per km^2, its exponential being fitted to metre-size rocks.
We read the figure as a local maximum at best and do not use it as a default:
the default scene uses Golombek & Rapp with k = 0.04 for 0.6-12 m blocks (about
3.3 blocks per 1000 m^2 above 0.6 m, 0.14 % of the area, none above 10 m), and
the power law is there for whoever wants the paper's figure
(law = "power", density_per_km2 = 1500, reference_diameter_m = 10) to stress
the hazard detection with it.

Geometry: a block is a rounded superquadric dome,
z = z_base + H (1 - (r / R) ** P) ** (1 / P), P = 2.5 (between an ellipsoid and a
box), merged with the ground by max(). z_base is the block-free ground at its
centre on the finest level that holds it, so every level draws the same block
at the same height. Heights are height_ratio * D times a seeded factor 0.8-1.2.

Levels: a block is drawn on every level that contains it and resolves it
(D >= 2 cells); a random block whose footprint (plus two coarse cells of
margin) straddles a level border is dropped, so that a block never makes a
seam; a planted one that does raises an error.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["SUPERQUADRIC_P", "golombek_q", "golombek_dn_dd_per_m2", "golombek_area_fraction",
           "expected_block_count", "sample_block_population", "block_surface_m", "draw_blocks",
           "RESOLVE_CELLS"]

SUPERQUADRIC_P = 2.5
RESOLVE_CELLS = 2.0     # a block is drawn where it spans at least this many cells


def golombek_q(k: float) -> float:
    """The law's decay rate q(k) = 1.79 + 0.152 / k (per metre), defined for a rock area fraction k > 0."""
    if not k > 0:
        raise ValueError(f"golombek_q: the rock area fraction k must be > 0, got {k}")
    return 1.79 + 0.152 / k


def golombek_area_fraction(D_m, k: float):
    """F(D): fractional area covered by blocks of diameter >= D."""
    return k * np.exp(-golombek_q(k) * np.asarray(D_m, dtype=np.float64))


def golombek_dn_dd_per_m2(D_m, k: float):
    q = golombek_q(k)
    D = np.asarray(D_m, dtype=np.float64)
    return 4.0 * k * q * np.exp(-q * D) / (math.pi * D * D)


def _golombek_table(k: float, dmin: float, dmax: float, n: int = 4097):
    D = np.geomspace(dmin, dmax, n)
    f = golombek_dn_dd_per_m2(D, k)
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(D))])
    return D, cum


def _parts(b):
    """The law's parts: [(law, dmin, dmax)], the hybrid splitting at power_tail_from_m."""
    if b.law == "golombek" and b.power_tail_from_m > 0:
        split = min(max(b.power_tail_from_m, b.diameter_min_m), b.diameter_max_m)
        return [("golombek", b.diameter_min_m, split), ("power", split, b.diameter_max_m)]
    return [(b.law, b.diameter_min_m, b.diameter_max_m)]


def _expected(b, law: str, dmin: float, dmax: float, area_m2: float) -> float:
    if dmax <= dmin:
        return 0.0
    if law == "golombek":
        if b.rock_area_fraction <= 0:
            return 0.0
        _, cum = _golombek_table(b.rock_area_fraction, dmin, dmax)
        return float(cum[-1] * area_m2)
    x0 = (dmin / b.reference_diameter_m) ** -b.power_exponent
    x1 = (dmax / b.reference_diameter_m) ** -b.power_exponent
    return float(b.density_per_km2 * (x0 - x1) * area_m2 * 1e-6)


def expected_block_count(b, area_m2: float) -> float:
    """Expected number of blocks with diameter in [min, max] over ``area_m2``."""
    return sum(_expected(b, *part, area_m2) for part in _parts(b))


def _sample_diameters(b, law: str, dmin: float, dmax: float, u: np.ndarray) -> np.ndarray:
    if u.size == 0:          # no block of this part (a zero rock fraction, density or diameter range)
        return np.empty(0)
    if law == "golombek":
        D, cum = _golombek_table(b.rock_area_fraction, dmin, dmax)
        return np.interp(u * cum[-1], cum, D)
    e = b.power_exponent
    x0 = (dmin / b.reference_diameter_m) ** -e
    x1 = (dmax / b.reference_diameter_m) ** -e
    return b.reference_diameter_m * (x0 - u * (x0 - x1)) ** (-1.0 / e)


def sample_block_population(b, centre_m, rng: np.random.Generator) -> np.ndarray:
    """Draw the random blocks: (N, 4) float64 columns x, y, diameter, height."""
    P = b.placement_extent_m
    diam = []
    for law, dmin, dmax in _parts(b):
        lam = _expected(b, law, dmin, dmax, P * P)
        count = int(rng.poisson(lam)) if lam > 0 else 0
        diam.append(_sample_diameters(b, law, dmin, dmax, rng.random(count)))
    diam = np.concatenate(diam)
    count = len(diam)
    xy = rng.uniform(-P / 2, P / 2, (count, 2)) + np.asarray(centre_m, dtype=np.float64)
    height = b.height_ratio * diam * rng.uniform(0.8, 1.2, count)
    return np.column_stack([xy, diam, height])


def block_surface_m(r_m, diameter_m, height_m, z_base_m):
    """Block top height at distance r_m from its centre (-inf outside)."""
    rho = np.asarray(r_m) / (0.5 * np.asarray(diameter_m))
    inside = rho < 1.0
    f = np.where(inside, (1.0 - np.minimum(rho, 1.0) ** SUPERQUADRIC_P) ** (1.0 / SUPERQUADRIC_P), 0.0)
    return np.where(inside, z_base_m + height_m * f, -np.inf)


def draw_blocks(height_m: np.ndarray, origin_m, spacing_m: float, blocks: np.ndarray):
    """Merge blocks (N, 5: x, y, z_base, diameter, height) into a level.

    Returns (new height float32, mask of the cells a block raised). Vectorised
    over all (block, cell) pairs of the blocks' bounding boxes.
    """
    h = np.array(height_m, dtype=np.float32, copy=True)
    mask = np.zeros(h.shape, dtype=bool)
    if len(blocks) == 0:
        return h, mask
    ny, nx = h.shape
    x, y, zb, D, H = (blocks[:, i] for i in range(5))
    R = 0.5 * D
    ix0 = np.clip(np.floor((x - R - origin_m[0]) / spacing_m).astype(np.int64), 0, nx - 1)
    iy0 = np.clip(np.floor((y - R - origin_m[1]) / spacing_m).astype(np.int64), 0, ny - 1)
    ix1 = np.clip(np.ceil((x + R - origin_m[0]) / spacing_m).astype(np.int64), 0, nx - 1)
    iy1 = np.clip(np.ceil((y + R - origin_m[1]) / spacing_m).astype(np.int64), 0, ny - 1)
    wx = ix1 - ix0 + 1
    wy = iy1 - iy0 + 1
    cells = wx * wy
    hf = h.ravel()
    mf = mask.ravel()
    # Batches of about 2M (block, cell) pairs keep the temporaries small for dense fields.
    ends = np.searchsorted(np.cumsum(cells), np.arange(1, int(cells.sum()) // 2_000_000 + 2) * 2_000_000)
    start_b = 0
    for end_b in np.unique(np.minimum(ends + 1, len(blocks))):
        sl = slice(start_b, int(end_b))
        start_b = int(end_b)
        c = cells[sl]
        if len(c) == 0:
            continue
        bid = np.repeat(np.arange(sl.start, sl.stop), c)
        first = np.repeat(np.cumsum(c) - c, c)
        local = np.arange(len(bid)) - first
        cy = iy0[bid] + local // wx[bid]
        cx = ix0[bid] + local % wx[bid]
        px = origin_m[0] + cx * spacing_m
        py = origin_m[1] + cy * spacing_m
        r = np.hypot(px - x[bid], py - y[bid])
        z = block_surface_m(r, D[bid], H[bid], zb[bid])
        keep = np.isfinite(z)
        flat = cy[keep] * nx + cx[keep]
        z = z[keep].astype(np.float32)
        raised = z > hf[flat]
        np.maximum.at(hf, flat, z)
        mf[flat[raised]] = True
    return h, mask
