"""examples/gym_reference_guidance.py drives Tigerstripe/Landing-v0 with the reference guidance
(G-FOLD to the terminal gate, the project's controller) as the policy, and lands."""
from __future__ import annotations

import subprocess
import sys
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_the_reference_guidance_lands_through_the_gymnasium_environment():
    run = subprocess.run([sys.executable, str(ROOT / "examples" / "gym_reference_guidance.py"), "--seed", "4"],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["terminated"] and out["landed"] and out["success"], out
    assert out["distance_to_nominal_m"] < 15.0 and out["return"] > 80.0
