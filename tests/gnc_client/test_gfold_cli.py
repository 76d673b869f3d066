"""`tigerstripe gfold` front end: problem-file validation, --json output, the plot."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from gnc_client.gfold_cli import main_gfold
from gnc_client.flight.guidance import GfoldProblemError, load_problem

REPO = Path(__file__).resolve().parents[2]

# A fast variant of the Acikmese & Ploen 2007 case: N = 30, tf fixed inside the window.
BASE = {
    "gravity_m_per_s2": "[0.0, 0.0, -3.7114]",
    "wet_mass_kg": "1905.0",
    "dry_mass_kg": "1505.0",
    "isp_s": "225.0",
    "cant_deg": "27.0",
    "thrust_min_N": "4971.8",
    "thrust_max_N": "13258.1",
    "position_m": "[2000.0, 0.0, 1500.0]",
    "velocity_m_per_s": "[100.0, 0.0, -75.0]",
    "glide_slope_deg": "4.0",
    "intervals": "30",
    "tf_s": "78.0",
}


def write_problem(path: Path, **changes: str | None) -> Path:
    keys = dict(BASE)
    for k, v in changes.items():
        if v is None:
            keys.pop(k, None)
        else:
            keys[k] = v
    path.write_text("".join(f"{k} = {v}\n" for k, v in keys.items()), encoding="utf-8")
    return path


BAD = [
    # (case id, changes, key the message must name, words the message must contain)
    ("dry_above_wet", {"dry_mass_kg": "2000.0"}, "dry_mass_kg", "below wet_mass_kg"),
    ("min_thrust_above_max", {"thrust_min_N": "20000.0"}, "thrust_min_N", "below thrust_max_N"),
    ("missing_key", {"position_m": None}, "position_m", "missing"),
    ("vector_length", {"velocity_m_per_s": "[100.0, -75.0]"}, "velocity_m_per_s", "3 components"),
    ("unknown_key", {"glideslope_deg": "4.0"}, "glideslope_deg", "unknown key"),
    ("wrong_type", {"wet_mass_kg": '"heavy"'}, "wet_mass_kg", "must be a number"),
    ("nan", {"thrust_max_N": "nan"}, "thrust_max_N", "finite"),
    ("inf_in_vector", {"gravity_m_per_s2": "[0.0, 0.0, -inf]"}, "gravity_m_per_s2[2]", "finite"),
    ("isp_and_alpha", {"alpha_s_per_m": "5e-4"}, "alpha_s_per_m", "exactly one"),
    ("bad_discretization", {"discretization": '"rk4"'}, "discretization", "one of"),
    ("float_intervals", {"intervals": "30.5"}, "intervals", "integer"),
    ("bool_mass", {"wet_mass_kg": "true"}, "wet_mass_kg", "must be a number"),
    ("tf_range_order", {"tf_range_s": "[90.0, 60.0]"}, "tf_range_s", "lo < hi"),
]


@pytest.mark.parametrize("case,changes,key,words", BAD, ids=[b[0] for b in BAD])
def test_bad_problem_file_names_file_and_key(tmp_path, case, changes, key, words):
    path = write_problem(tmp_path / f"{case}.toml", **changes)
    with pytest.raises(GfoldProblemError) as exc:
        load_problem(path)
    msg = str(exc.value)
    assert str(path) in msg and key in msg and words in msg, msg
    assert isinstance(exc.value, ValueError)


def test_invalid_toml_and_missing_file(tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text("wet_mass_kg = = 3\n", encoding="utf-8")
    with pytest.raises(GfoldProblemError, match="not valid TOML"):
        load_problem(bad)
    with pytest.raises(GfoldProblemError, match="cannot read"):
        load_problem(tmp_path / "absent.toml")


def test_cli_bad_file_exits_2_without_traceback(tmp_path):
    """Real subprocess: one clear line on stderr, exit code 2, no traceback."""
    path = write_problem(tmp_path / "dry.toml", dry_mass_kg="2000.0")
    proc = subprocess.run([sys.executable, "-m", "gnc_client.gfold_cli", str(path), "--json"],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert str(path) in proc.stderr and "dry_mass_kg" in proc.stderr
    assert proc.stdout == ""


def test_cli_bad_file_in_process_returns_2(tmp_path, capsys):
    path = write_problem(tmp_path / "nan.toml", wet_mass_kg="nan")
    assert main_gfold([str(path)]) == 2
    err = capsys.readouterr().err
    assert "wet_mass_kg" in err and str(path) in err
    assert main_gfold(["--no-such-flag", str(path)]) == 2


def test_cli_json_prints_one_object_with_the_keys(tmp_path, capsys):
    path = write_problem(tmp_path / "mars.toml")
    assert main_gfold([str(path), "--json"]) == 0
    out = capsys.readouterr().out
    obj = json.loads(out)  # exactly one JSON document on stdout
    for key in ("status", "tf_s", "fuel_kg", "landing_error_m", "final_position_m",
                "final_velocity_m_per_s", "lossless_gap", "intervals", "solve_time_s",
                "discretization"):
        assert key in obj, key
    assert obj["status"] == "optimal"
    assert obj["intervals"] == 30 and obj["discretization"] == "zoh"
    assert obj["tf_s"] == pytest.approx(78.0)
    assert 395.0 < obj["fuel_kg"] < 404.0
    assert obj["lossless_gap"] <= 1e-5
    assert math.hypot(*obj["final_position_m"]) < 1e-6
    assert not (tmp_path / "mars.png").exists()  # --json alone writes no plot


def test_cli_json_for_unreachable_target(tmp_path, capsys):
    path = write_problem(tmp_path / "far.toml", tf_s="70.0")
    assert main_gfold([str(path), "--json"]) == 0
    obj = json.loads(capsys.readouterr().out)
    assert obj["status"] == "min_error" and obj["landing_error_m"] > 100.0
    path = write_problem(tmp_path / "short.toml", tf_s="25.0")
    assert main_gfold([str(path), "--json"]) == 1
    obj = json.loads(capsys.readouterr().out)
    assert obj["status"] == "infeasible" and obj["fuel_kg"] is None


def test_cli_summary_and_png_next_to_problem(tmp_path, capsys):
    path = write_problem(tmp_path / "mars.toml")
    assert main_gfold([str(path)]) == 0
    out = capsys.readouterr().out
    assert "optimal" in out and "fuel" in out and "kg" in out
    png = tmp_path / "mars.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    other = tmp_path / "sub" / "plot.png"
    other.parent.mkdir()
    assert main_gfold([str(path), "--json", "--plot", str(other)]) == 0
    assert other.stat().st_size > 10_000


def test_shipped_cases_load():
    for path in sorted((REPO / "scenes" / "guidance").glob("*.toml")):
        p = load_problem(path)
        assert p.wet_mass_kg > p.dry_mass_kg
