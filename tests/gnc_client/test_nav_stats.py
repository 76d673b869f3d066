"""nav_stats on constructed runs: a consistent filter and an over-confident one, known touchdown errors."""
import csv
import json

import numpy as np
import pytest

from gnc_client.report import nav_stats as NS

COLS = ["t_s", "phase", "x_m", "y_m", "z_m", "vx_m_per_s", "vy_m_per_s", "vz_m_per_s",
        "est_x_m", "est_y_m", "est_z_m", "est_vx_m_per_s", "est_vy_m_per_s", "est_vz_m_per_s",
        "sigma_x_m", "sigma_y_m", "sigma_z_m", "sigma_vx_m_per_s", "sigma_vy_m_per_s", "sigma_vz_m_per_s",
        "altitude_m", "nees", "att_err_x_rad", "att_err_y_rad", "att_err_z_rad",
        "sigma_att_x_rad", "sigma_att_y_rad", "sigma_att_z_rad"]


def _run(path, seed, scale, n=2000):
    """A descent from 1000 m whose errors are ``scale`` times the stated sigmas (1: consistent)."""
    rng = np.random.default_rng(seed)
    path.mkdir()
    sig = np.array([2.0, 2.0, 1.0, 0.02, 0.02, 0.01, 1e-4, 1e-4, 2e-4])
    z = rng.standard_normal((n, 9)) * scale
    e = z * sig
    alt = np.linspace(1000.0, 0.0, n)
    with open(path / "trajectory.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLS)
        for k in range(n):
            truth = [0.0, 0.0, alt[k], 0.0, 0.0, -5.0]
            est = [truth[i] + e[k, i] for i in range(6)]
            w.writerow([0.1 * k, "track", *truth, *est, *sig[:6], alt[k], float(z[k] @ z[k]), *e[k, 6:], *sig[6:]])
    (path / "summary.json").write_text(json.dumps({"seed": seed, "landed": True, "nees_dof": 9}))
    return e[-1]


def test_consistent_and_over_confident_runs(tmp_path):
    e_ok = _run(tmp_path / "run_0000", 1, 1.0)
    e_bad = _run(tmp_path / "run_0001", 2, 3.0)
    stats = NS.campaign_statistics([tmp_path / "run_0000", tmp_path / "run_0001"], min_in_band=0.8)
    ok, bad = stats["runs"]
    assert ok["position_error_at_touchdown_m"] == pytest.approx(np.linalg.norm(e_ok[:3]))
    assert bad["velocity_error_at_touchdown_m_per_s"] == pytest.approx(np.linalg.norm(e_bad[3:6]))
    assert 0.92 < ok["nees_in_band"] < 0.98            # 95 % of a chi-square(9) sample
    assert bad["nees_in_band"] < 0.05 and bad["nees_over_band"] > 0.95
    assert stats["runs_with_nees_in_band_at_least"]["count"] == 1
    band = ok["by_altitude_m"]["300-700"]
    for kind in ("position", "velocity", "attitude"):
        np.testing.assert_allclose(band[f"rms_z_{kind}"], 1.0, atol=0.15)
        np.testing.assert_allclose(bad["by_altitude_m"]["300-700"][f"rms_z_{kind}"], 3.0, atol=0.4)
    assert stats["position_error_at_touchdown_m"]["max"] == pytest.approx(
        max(np.linalg.norm(e_ok[:3]), np.linalg.norm(e_bad[:3])))
    assert "NEES in band >= 80 % of the flight in 1 of 2 runs" in NS.format_table(stats)


def test_missing_run_or_column_is_a_clear_error(tmp_path, capsys):
    assert NS.main([str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err
    _run(tmp_path / "run_0000", 1, 1.0, n=10)
    p = tmp_path / "run_0000" / "trajectory.csv"
    rows = p.read_text().splitlines()
    p.write_text("\n".join(r.rsplit(",", 3)[0] if i else r.replace(",sigma_att_x_rad,sigma_att_y_rad,sigma_att_z_rad", "")
                           for i, r in enumerate(rows)).replace("est_vz_m_per_s", "est_vz") + "\n")
    with pytest.raises(NS.NavStatsError, match="est_vz_m_per_s"):
        NS.run_statistics(tmp_path / "run_0000")
    with pytest.raises(SystemExit):
        NS.main(["--min-in-band", "2", str(tmp_path / "run_0000")])


def test_the_longest_stretch_above_the_999_bound_is_measured_in_seconds():
    from gnc_client.report.nav_stats import _bound_999, _longest_above

    assert _bound_999(9) == pytest.approx(27.877, abs=1e-3)      # chi2.ppf(0.999, 9)
    t = np.arange(20) * 0.1
    nees = np.full(20, 5.0)
    nees[3:6] = 40.0           # 3 ticks: 0.3 s
    nees[10:17] = 30.0         # 7 ticks: 0.7 s
    assert _longest_above(t, nees, 27.9) == pytest.approx(0.7)
    assert _longest_above(t, np.full(20, 5.0), 27.9) == 0.0
    assert _longest_above(t, np.full(20, 99.0), 27.9) == pytest.approx(2.0)
