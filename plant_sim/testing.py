"""Helpers for tests and benchmarks of the plant (free ports, plant processes, scenarios).

Kept in the package so that any test suite (ours, the companion's, the SITL one) can start a
plant process the same way.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent


def plant_command(args: Sequence[str]) -> list[str]:
    """``python -m plant_sim`` with ``args``, using this interpreter."""
    return [sys.executable, "-m", "plant_sim", *args]


def start_plant(args: Sequence[str], **kwargs: object) -> subprocess.Popen:
    """Start ``python -m plant_sim args`` from the repository root (stderr piped, text)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.Popen(plant_command(args), cwd=str(REPO_ROOT), env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            **kwargs)  # type: ignore[call-overload]


def scenario_text(extra: str = "", duration_s: float = 1.0, airframe: str = "paper",
                  noise: bool = True, seed: int = 3, state: str | None = None) -> str:
    """A small valid scenario as TOML text, with ``extra`` tables appended."""
    st = state or "[0.2, 0.5, 0.0, 1.2217, 0, 0, 0, 0, 0, 0, 0, 0]"
    noise_t = ("[noise]\nposition = 0.02\nvelocity = 0.02\nattitude = 0.005\n"
               "attitude_rates = 0.005\ngyro = 0.005\naccel = 0.05\nmag = 0.002\n"
               "baro_pressure = 1.0\ntemperature = 0.1\n") if noise else ""
    return (f'[scenario]\nname = "test"\ndescription = "unit test"\nduration_s = {duration_s}\n'
            f'airframe = "{airframe}"\nseed = {seed}\n\n[initial]\nstate = {st}\n\n'
            f"{noise_t}\n{extra}")
