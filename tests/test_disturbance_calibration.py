"""The design's disturbance process: drawn as the plant draws it, recorded in the gains file,
and in the threshold calibration; the yaw vertices' interpolation of the rotation.

Known answers and invariants: the per-step mean of the paper's white 1 kHz disturbance has
half the spread of one sample; a Gauss-Markov process keeps its correlation; a disturbance
through R = e1 raises the calibrated floor of the x-position channel's moving mean and leaves
the others within sampling noise; the default vertices turn the model within 0.09 of the
true rotation at every heading; bad ``--disturbance`` input exits 2 naming the key.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from design.lpv import DEFAULT_VERTICES_RAD, PAPER_DISTURBANCE, check_disturbance, scheduling_weights
from shared.disturbance import step_means
from shared.scenario import DisturbanceSpec


def _spec(**kw) -> DisturbanceSpec:
    return DisturbanceSpec(**{"kind": "uniform", "amplitude": 0.5, "rate_hz": 1000, **kw})


def test_step_means_of_white_samples_average_the_substeps() -> None:
    # four independent U(-a, a) samples per 4 ms step: std a / sqrt(3) / 2
    w = step_means(_spec(), 0.004, 40_000, np.random.default_rng(1))
    assert w.shape == (40_000, 12)
    assert np.all(w[:, 1:] == 0.0)                       # R = e1: only x' is driven
    assert w[:, 0].std() == pytest.approx(0.5 / math.sqrt(3) / 2, rel=0.02)
    assert abs(w[:, 0].mean()) < 0.005
    assert np.abs(w[:, 0]).max() <= 0.5


def test_step_means_hold_a_slow_gauss_markov_process() -> None:
    # 100 Hz samples, 2 s correlation time: the 4 ms steps see a slowly varying signal
    spec = _spec(kind="gaussian", amplitude=0.3, rate_hz=100, correlation_time_s=2.0)
    w = step_means(spec, 0.004, 50_000, np.random.default_rng(2))[:, 0]
    assert w.std() == pytest.approx(0.3, rel=0.25)       # 200 s of a 2 s process
    lag = int(round(1.0 / 0.004))                         # 1 s apart: exp(-0.5) = 0.61
    rho = np.corrcoef(w[:-lag], w[lag:])[0, 1]
    assert rho == pytest.approx(math.exp(-0.5), abs=0.15)


def test_step_means_without_a_disturbance_are_zero() -> None:
    assert not step_means(_spec(kind="none"), 0.004, 100, np.random.default_rng(0)).any()
    assert not step_means(_spec(amplitude=0.0), 0.004, 100, np.random.default_rng(0)).any()


def test_check_disturbance_fills_defaults_and_names_bad_keys() -> None:
    assert check_disturbance({"amplitude": 1}) == {**PAPER_DISTURBANCE, "amplitude": 1.0}
    for bad, key in (({"kind": "storm"}, "kind"), ({"amplitude": -1}, "amplitude"),
                     ({"rate_hz": 2.5}, "rate_hz"), ({"gust": 1}, "gust")):
        with pytest.raises(ValueError, match=key):
            check_disturbance(bad)


def test_default_vertices_turn_the_model_close_to_the_true_rotation() -> None:
    v = np.asarray(DEFAULT_VERTICES_RAD)
    sigma = 0.5 * (2 * math.pi / v.size)
    worst = 0.0
    for psi in np.linspace(-math.pi, math.pi, 721):
        mu = scheduling_weights(psi, v, sigma)
        blend = np.sum(mu * np.exp(1j * v))
        worst = max(worst, abs(blend - np.exp(1j * psi)))
    assert worst < 0.09                                  # four vertices: 0.32


def test_gains_record_the_disturbance_and_the_calibration_uses_it(paper_gains) -> None:
    from companion.decision import DecisionConfig, calibrate

    assert paper_gains.disturbance == PAPER_DISTURBANCE
    cfg = DecisionConfig(sample_time_s=paper_gains.sample_time_s)
    quiet = calibrate(paper_gains, 30.0, 0, cfg, disturbance={"kind": "none"})
    windy = calibrate(paper_gains, 30.0, 0, cfg,
                      disturbance={**PAPER_DISTURBANCE, "amplitude": 2.0})
    same = calibrate(paper_gains, 30.0, 0, cfg)           # the gains' record
    assert same == calibrate(paper_gains, 30.0, 0, cfg, disturbance=PAPER_DISTURBANCE)
    names = paper_gains.channel_names
    wq, ww = np.array(quiet.mean_weights), np.array(windy.mean_weights)
    used = wq[:, names.index("x")] > 0
    # d enters x': the x channel's moving-mean floor rises (its weight falls) ...
    assert np.all(ww[used, names.index("x")] < 0.8 * wq[used, names.index("x")])
    # ... by far more than the z channel's, which d reaches only through the observers'
    # coupling (no_gyro's, without rates, the most: 18 % measured)
    x, z = names.index("x"), names.index("z")
    both = used & (wq[:, z] > 0)
    dx = np.abs(ww[both, x] / wq[both, x] - 1.0)
    dz = np.abs(ww[both, z] / wq[both, z] - 1.0)
    assert np.all(dz < 0.5 * dx), (dx, dz)


def test_design_cli_rejects_a_bad_disturbance(tmp_path) -> None:
    r = subprocess.run([sys.executable, "-m", "design", "--airframe", "paper", "--out",
                        str(tmp_path / "g.json"), "--disturbance",
                        json.dumps({"kind": "uniform", "amplitude": "big"})],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "disturbance.amplitude" in r.stderr
    assert not (tmp_path / "g.json").exists()
