"""Every entry point the README names answers --help (so the documented commands never rot)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

ENTRY_POINTS = [
    ["design"], ["design", "verify"], ["plant_sim"], ["companion"], ["tools.sitl"],
    ["tools.plot"], ["tools.listen"], ["tools.bench"], ["tools.bench_design"],
    ["tools.campaign"], ["tools.inprocess"], ["tools.fastloop"], ["tools.bench_kernels"],
    ["tools.compare"], ["tools.compile"], ["tools.ftc_seeds"],
]


def test_readme_names_every_entry_point():
    readme = (ROOT / "README.md").read_text()
    for argv in ENTRY_POINTS:
        assert f"python -m {' '.join(argv)}" in readme, argv


@pytest.mark.parametrize("argv", ENTRY_POINTS, ids=lambda a: " ".join(a))
def test_help(argv):
    r = subprocess.run([sys.executable, "-m", *argv, "--help"], capture_output=True,
                       text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "usage:" in r.stdout.lower()
