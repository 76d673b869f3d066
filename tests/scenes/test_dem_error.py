"""The shared stereo-DEM error model: one function for the server's DEM and the navigation's bootstrap."""
import numpy as np
import pytest

from scenes.dem_error import correlated_error


def test_the_field_has_the_advertised_sigma_and_correlation_length():
    f = correlated_error(np.random.default_rng(4), (600, 600), 1.0, kernel_cells=2.0)
    assert f.std() == pytest.approx(1.0, rel=0.05)
    # covariance sigma^2 exp(-r^2 / (4 rho^2)): at r = 2 rho = 4 cells the correlation is 1/e
    c = np.mean(f[:, :-4] * f[:, 4:]) / f.var()
    assert c == pytest.approx(np.exp(-1.0), abs=0.05)


def test_the_same_generator_state_gives_the_same_field_and_bad_kernels_are_refused():
    a = correlated_error(np.random.default_rng(9), (50, 40), 0.5, 2.0)
    b = correlated_error(np.random.default_rng(9), (50, 40), 0.5, 2.0)
    assert a.shape == (50, 40) and np.array_equal(a, b)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="kernel_cells"):
            correlated_error(np.random.default_rng(0), (10, 10), 1.0, bad)
