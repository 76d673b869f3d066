"""The JavaScript flight software in examples/js_lander flies a whole landing through the vehicle
socket on its own: IMU strapdown, Lidar altimetry and a simple guidance law, from a 200 m gate on
test_small. It must land within the accuracy it states (its header): within 20 m of the nominal
target, under 1.0 m/s down and 0.3 m/s sideways."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "js_lander"


SCENE = ROOT / "scenes" / "test_small_gate_200m.toml"


@pytest.mark.slow
def test_the_javascript_flight_software_lands_through_the_vehicle_socket():
    node = shutil.which("node")
    assert node is not None, "node is missing: `make setup` installs it (Debian nodejs)"
    assert (EXAMPLE / "node_modules" / "@msgpack" / "msgpack").is_dir(), "run `make js` (npm ci in examples/js_lander)"
    plant = subprocess.Popen([sys.executable, "-m", "tigerstripe.cli", "plant", str(SCENE)],
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
    try:
        line = plant.stdout.readline()
        assert line.startswith("ready vehicle="), line
        host, port = line.strip().split("=", 1)[1].rsplit(":", 1)
        run = subprocess.run([node, str(EXAMPLE / "lander.mjs"), host, port, "4"], capture_output=True, text=True,
                             timeout=480)
        assert run.returncode == 0, run.stderr[-2000:]
        score = json.loads(run.stdout.strip().splitlines()[-1])
    finally:
        plant.terminate()
        plant.wait(timeout=30)
    assert score["landed"] is True and score["done"] is True
    assert score["distance_to_nominal_m"] <= 20.0, score
    assert score["touchdown_vertical_speed_m_per_s"] <= 1.0, score
    assert score["touchdown_horizontal_speed_m_per_s"] <= 0.3, score
    assert score["altimeter_fixes"] > 50 and score["steps"] > 100
