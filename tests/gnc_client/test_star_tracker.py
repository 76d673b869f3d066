"""The star-tracker sensor model: noise statistics, determinism, outages and bad input."""
import math

import numpy as np
import pytest

from gnc_client.flight.navigation.geometry import so3_log
from gnc_client.star_tracker import ARCSEC_RAD, R_body_tracker, StarTracker, StarTrackerParams
from scenes.frames import axis_angle_to_quat, quat_to_matrix
from scenes.schema import SceneError, parse_scene

Q = axis_angle_to_quat([0.3, 0.2, 0.9], 0.7)


def _errors(params, n=4000, seed=1):
    st = StarTracker(params, np.random.default_rng(seed))
    R = quat_to_matrix(Q)
    return np.array([so3_log(quat_to_matrix(st.sample(0.5 * k, Q).attitude_wxyz) @ R.T) for k in range(n)]), R


def test_noise_has_the_stated_sigma_per_tracker_axis():
    params = StarTrackerParams(sigma_cross_boresight_arcsec=10.0, sigma_roll_arcsec=60.0, boresight_tilt_deg=30.0)
    e, R = _errors(params)
    in_tracker = e @ (R @ R_body_tracker(30.0))
    np.testing.assert_allclose(in_tracker.std(axis=0) / ARCSEC_RAD, [10.0, 10.0, 60.0], rtol=0.05)
    np.testing.assert_allclose(in_tracker.mean(axis=0) / ARCSEC_RAD, 0.0, atol=3.0)
    # the scene-frame covariance the filter gets is the one the errors have (mean NIS = 3)
    C = params.covariance_scene(R)
    nis = np.einsum("ni,ij,nj->n", e, np.linalg.inv(C), e)
    assert abs(nis.mean() - 3.0) < 0.15


def test_boresight_is_body_up_tilted_toward_minus_x():
    R = R_body_tracker(30.0)
    np.testing.assert_allclose(R[:, 2], [-0.5, 0.0, math.sqrt(3) / 2], atol=1e-12)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_same_seed_same_samples():
    p = StarTrackerParams(dropout_probability=0.3)
    s1, s2 = StarTracker(p, np.random.default_rng(5)), StarTracker(p, np.random.default_rng(5))
    for k in range(50):
        x, y = s1.sample(0.5 * k, Q), s2.sample(0.5 * k, Q)
        assert (x.attitude_wxyz is None) == (y.attitude_wxyz is None)
        if x.attitude_wxyz is not None:
            assert x.attitude_wxyz.tobytes() == y.attitude_wxyz.tobytes()


def test_outages_say_why():
    p = StarTrackerParams(boresight_tilt_deg=0.0, sun_exclusion_deg=30.0, fail_after_s=10.0)
    st = StarTracker(p, np.random.default_rng(0))
    up = np.array([1.0, 0.0, 0.0, 0.0])                       # body z = scene up
    sun_high = np.array([0.0, math.sin(math.radians(10)), math.cos(math.radians(10))])
    s = st.sample(0.0, up, sun_high)
    assert s.attitude_wxyz is None and "sun 10.0 deg from the boresight" in s.reason
    assert st.sample(0.5, up, np.array([1.0, 0.0, 0.2])).attitude_wxyz is not None
    s = st.sample(10.0, up, None)
    assert s.attitude_wxyz is None and "failed" in s.reason
    drops = StarTracker(StarTrackerParams(dropout_probability=1.0), np.random.default_rng(0)).sample(0.0, up)
    assert drops.attitude_wxyz is None and "dropout" in drops.reason


def test_rate_and_due():
    st = StarTracker(StarTrackerParams(rate_hz=2.0), np.random.default_rng(0))
    assert st.due(0.0)
    st.sample(0.0, Q)
    assert not st.due(0.4) and st.due(0.5)


@pytest.mark.parametrize("field,value", [("rate_hz", 0.0), ("sigma_roll_arcsec", -1.0),
                                         ("dropout_probability", 1.5), ("sun_exclusion_deg", math.nan)])
def test_bad_params_raise(field, value):
    with pytest.raises(ValueError, match=field):
        StarTrackerParams(**{field: value})


def test_scene_names_the_bad_field():
    from pathlib import Path

    text = Path(__file__).resolve().parents[2].joinpath("scenes", "test_small.toml").read_text()
    text += "\n[sensors.star_tracker]\nenabled = true\nsigma_roll_arcsec = -5.0\n"
    with pytest.raises(SceneError, match=r"sensors\.star_tracker\.sigma_roll_arcsec.*>= 0.*-5"):
        parse_scene(text, "bad.toml")
