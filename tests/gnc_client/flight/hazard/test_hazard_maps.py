"""Map helpers: disk rasterisation against brute force, also for disks far larger than the map."""
from __future__ import annotations

import numpy as np
import pytest

from gnc_client.flight.hazard.maps import GridSpec, rasterise_disks


def brute_force_disks(grid: GridSpec, centres_xy_m, radii_m) -> np.ndarray:
    x, y = grid.cell_centres_m()
    X, Y = np.meshgrid(x, y)
    out = np.zeros(grid.shape, dtype=bool)
    for (cx, cy), r in zip(centres_xy_m, radii_m):
        out |= (X - cx) ** 2 + (Y - cy) ** 2 <= r * r
    return out


def test_rasterised_disks_equal_brute_force_on_random_disks():
    grid = GridSpec.centred((3.0, -2.0), 0.5, (96, 128))
    rng = np.random.default_rng(1)
    for _ in range(100):
        n = int(rng.integers(1, 20))
        c = rng.uniform(-60.0, 60.0, (n, 2))
        big = rng.uniform(size=n) < 0.15          # some disks larger than the map
        r = np.where(big, rng.uniform(0.0, 150.0, n), rng.uniform(0.0, 8.0, n))
        np.testing.assert_array_equal(rasterise_disks(c, r, grid), brute_force_disks(grid, c, r))
    # a disk of radius 0 on a cell centre covers that cell only; one off the map covers nothing
    x, y = grid.cell_centres_m()
    one = rasterise_disks(np.array([[x[5], y[7]]]), np.array([0.0]), grid)
    assert one.sum() == 1 and one[7, 5]
    assert not rasterise_disks(np.array([[1e4, 0.0]]), np.array([10.0]), grid).any()
    with pytest.raises(ValueError, match="2 centres but 1 radii"):
        rasterise_disks(np.zeros((2, 2)), np.ones(1), grid)


def test_huge_disks_match_brute_force():
    # 170 thermal anomalies seen from 1600 m, up to 200 m across, on a 256 x 256 map (the
    # rasteriser's cost is per disk and map row; bench_hda times the cycle)
    grid = GridSpec.centred((0.0, 0.0), 0.5, (256, 256))
    rng = np.random.default_rng(2)
    c = rng.uniform(-800.0, 800.0, (170, 2))
    r = rng.uniform(5.0, 200.0, 170)
    np.testing.assert_array_equal(rasterise_disks(c, r, grid), brute_force_disks(grid, c, r))
