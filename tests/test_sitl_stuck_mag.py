"""Issue 14 through ``python -m tools.sitl``: two real processes, lockstep over loopback UDP.

* the stuck magnetometer with the yaw turning (tests/scenarios/stuck-mag.toml), FTC on: the
  fault is isolated as ``mag`` (summary ``correct``), the vehicle keeps flying (true tilt
  below MAX_TILT_DEG, measured 10 deg; no loss of control), the runner exits 0;
* the same with FTC off: the vehicle is thrown (measured: tilt 177 deg), the summary
  reports ``loss_of_control`` (and the companion's own ``loss-of-control`` diagnosis), the
  runner exits with metrics.LOSS_OF_CONTROL_EXIT.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tools import metrics

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "tests" / "scenarios" / "stuck-mag.toml"
MAX_TILT_DEG = 30.0


def _sitl(tmp_path: Path, gains: Path, ftc: str) -> tuple[int, dict]:
    out = tmp_path / f"run-{ftc}"
    r = subprocess.run([sys.executable, "-m", "tools.sitl", "--scenario", str(SCENARIO),
                        "--gains", str(gains), "--ftc", ftc, "--no-figures", "--no-progress",
                        "--json", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    summary = json.loads((out / "summary.json").read_text())
    return r.returncode, summary


def test_stuck_magnetometer_is_isolated_as_mag_and_the_vehicle_keeps_flying(
        tmp_path, paper_gains_path, compiled_kernels):
    rc, s = _sitl(tmp_path, paper_gains_path, "on")
    (f,) = s["faults"]
    assert f["sensor"] == "psi_mag" and f["isolated_sensor"] == "mag" and f["correct"], f
    loc = s["loss_of_control"]
    assert not loc["lost"] and loc["diagnosed_s"] is None
    assert loc["max_tilt_deg"] < MAX_TILT_DEG
    assert rc == 0


def test_ftc_off_loses_control_and_the_runner_says_so(tmp_path, paper_gains_path,
                                                       compiled_kernels):
    rc, s = _sitl(tmp_path, paper_gains_path, "off")
    loc = s["loss_of_control"]
    assert loc["lost"] and loc["max_tilt_deg"] > metrics.LOC_TILT_DEG
    assert loc["diagnosed_s"] is not None and loc["diagnosed_s"] > 22.0
    assert rc == metrics.LOSS_OF_CONTROL_EXIT
