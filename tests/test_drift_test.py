"""Issue 14, slow drifts: the kinematic drift test (companion.drift_test).

* known answers of the compiled recursion: a kinematically consistent track gives a zero
  mean; a noise-free ramp of rate rho settles at ``nu = rho tau_s`` (forward Euler's exact
  steady state); the restarts (invalid channel, gap, reversal) and the warm-up;
* the analytic threshold (:func:`statistic_std`, a discrete Lyapunov equation) against the
  empirical std of the compiled recursion driven by white noise (tolerance stated);
* the disturbance's share of the position row (paper: R = e1; realistic: none);
* in process, on the designs of the built-in scenarios: drifts of 0.02 m/s on x and y and
  0.01 m/s on z (issue 14's rates) isolated as their unit within 10 s on ``realistic``, and
  on ``paper`` for y and z.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from numba import njit

from companion.decision import DecisionConfig
from companion.drift_test import (C_COUNT, D_ALPHA, D_GAP, D_INV_THR, D_KAPPA, D_MEAN, D_Q,
                                  D_T_LAST, D_WARM, D_ROWS, disturbance_step_variance,
                                  drift_memory, drift_update, statistic_std)
from design.gains import load
from tools import metrics
from tools.campaign import RunTask, make_scenario
from tools.inprocess import CoreFactory, InProcessLoop

ROOT = Path(__file__).resolve().parents[1]
DT = 0.004
TAU_S, TAU_M = 4.0, 2.0


def _pair(inv_thr: float = 1.0, warm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """One pair on channels 0 (position) and 1 (velocity)."""
    f = np.zeros((D_ROWS, 1))
    c = np.zeros((3, 1), dtype=np.int64)
    c[0, 0], c[1, 0] = 0, 1
    f[D_INV_THR, 0] = inv_thr
    f[D_KAPPA, 0] = DT / TAU_S
    f[D_ALPHA, 0] = 1.0 - math.exp(-DT / TAU_M)
    f[D_WARM, 0] = warm
    f[D_GAP, 0] = 2.5 * DT
    f[D_T_LAST, 0] = np.nan
    return f, c


@njit(cache=True)
def _drive(yp: np.ndarray, yv: np.ndarray, f: np.ndarray, c: np.ndarray) -> np.ndarray:
    """drift_update over a series (sample k at k DT); the mean after each sample."""
    y = np.zeros(2)
    valid = np.ones(2, dtype=np.bool_)
    out = np.empty(yp.shape[0])
    for k in range(yp.shape[0]):
        y[0], y[1] = yp[k], yv[k]
        drift_update(k * DT, y, valid, f, c)
        out[k] = f[D_MEAN, 0]
    return out


def test_consistent_motion_gives_zero_mean():
    n = 20000
    t = np.arange(n) * DT
    v = 0.8 * np.sin(1.3 * t) + 0.2                # any motion
    p = 3.0 + np.concatenate(([0.0], np.cumsum(DT * v[:-1])))   # p[k+1] = p[k] + dt v[k]
    f, c = _pair()
    m = _drive(p, v, f, c)
    assert np.max(np.abs(m)) < 1e-9


def test_ramp_settles_at_rate_times_tau():
    rho = 0.02
    n = int(20 * TAU_S / DT)
    t = np.arange(n) * DT
    f, c = _pair(inv_thr=10.0)
    m = _drive(rho * t, np.zeros(n), f, c)
    assert m[-1] == pytest.approx(rho * TAU_S, rel=1e-6)
    assert f[D_Q, 0] == pytest.approx(rho * TAU_S * 10.0, rel=1e-6)


def test_restarts_and_warm_up():
    f, c = _pair(inv_thr=100.0, warm=50)
    y, valid = np.array([0.0, 0.0]), np.ones(2, dtype=bool)
    for k in range(49):                           # warming up: statistic 0
        y[0] = 0.01 * k * DT
        drift_update(k * DT, y, valid, f, c)
        assert f[D_Q, 0] == 0.0
    for k in range(49, 400):
        y[0] = 0.05 * k * DT                       # a ramp: q grows past 1
        drift_update(k * DT, y, valid, f, c)
    assert f[D_Q, 0] > 1.0 and c[C_COUNT, 0] == 400
    y[0] = -1.0                                    # a jump back: the mean reverses
    restarted = None
    for k in range(400, 600):
        drift_update(k * DT, y, valid, f, c)
        if restarted is None and c[C_COUNT, 0] <= 1:
            restarted = k
            assert f[D_Q, 0] == 0.0
    assert restarted is not None and restarted < 450
    invalid = np.array([True, False])              # velocity invalid: restart
    drift_update(600 * DT, y, invalid, f, c)
    assert c[C_COUNT, 0] == 0 and math.isnan(f[D_T_LAST, 0])
    drift_update(601 * DT, y, valid, f, c)
    drift_update(610 * DT, y, valid, f, c)         # a gap of 9 periods: restart
    assert c[C_COUNT, 0] == 1


@pytest.mark.parametrize("sigma_p, sigma_v, q_dist", [(0.15, 0.05, 0.0), (0.02, 0.02, 3.3e-7)])
def test_threshold_std_matches_the_recursion(sigma_p, sigma_v, q_dist):
    """The analytic std against 4000 s of the compiled recursion (about 500 correlation
    times: the empirical std is within 10 % with a probability far above 0.999)."""
    n = int(4000 / DT)
    rng = np.random.default_rng(11)
    w = rng.normal(0.0, math.sqrt(q_dist), n) if q_dist else np.zeros(n)
    p = np.cumsum(w)                               # the true position: the disturbance's walk
    yp = p + rng.normal(0.0, sigma_p, n)
    yv = rng.normal(0.0, sigma_v, n)
    f, c = _pair()
    m = _drive(yp, yv, f, c)[int(10 * TAU_S / DT):]
    s = statistic_std(sigma_p, sigma_v, DT, TAU_S, TAU_M, q_dist)
    assert np.std(m) == pytest.approx(s, rel=0.10)


def test_disturbance_share_of_the_position_rows(paper_gains):
    # paper: d uniform +-0.5 m/s held 1 ms, through R = e1 -> x only
    q = disturbance_step_variance(paper_gains, "x", DT)
    assert q == pytest.approx(0.25 / 3.0 * DT / 1000.0, rel=1e-12)
    assert disturbance_step_variance(paper_gains, "y", DT) == 0.0
    assert disturbance_step_variance(paper_gains, "x", DT, process={}) == 0.0


def test_memory_masks_follow_the_observers_channels(paper_gains):
    gos = [o for o in paper_gains.observers if o.excluded_sensor is not None]
    f, c, k = drift_memory(paper_gains, ("x", "y", "z"), TAU_S, TAU_M, 5.5,
                           [o.channels for o in gos])
    names = list(paper_gains.channel_names)
    assert [names[i] for i in c[0]] == ["x", "y", "z"]
    assert [names[i] for i in c[1]] == ["u", "v", "w"]
    for o, mask in zip(gos, k):
        assert [bool(mask >> i & 1) for i in range(3)] == [s in o.channels
                                                           for s in ("x", "y", "z")]
    with pytest.raises(ValueError, match="drift test states"):
        drift_memory(paper_gains, ("psi",), TAU_S, TAU_M, 5.5, [])


def _drift_run(gains, base: str, sensor: str, rate: float, seed: int):
    task = RunTask(seed=seed, sensor=sensor, kind="drift", magnitude=rate, duration_s=18.0,
                   fault_start_s=6.0, fault_end_s=16.0, base=base)
    sc = make_scenario(task)
    core = CoreFactory(gains)(np.asarray(sc.initial_estimate, dtype=float), True)
    r = InProcessLoop(sc, gains, core).run()
    return metrics.changes_from_samples(r.t_s, r.state, r.sensor)


def _isolated_within(changes, sensor: str, start: float, window: float) -> bool:
    first = next((c for c in changes if c.t_s >= start and c.state == "isolated"), None)
    return first is not None and first.sensor == sensor and first.t_s - start <= window


@pytest.mark.parametrize("sensor, rate", [("x", 0.02), ("y", 0.02), ("z", 0.01)])
def test_realistic_slow_drifts_isolated_within_10_s(tmp_path_factory, sensor, rate):
    from shared.scenario import load_scenario
    from tools.sitl import ensure_gains

    sc = load_scenario("realistic-fault-free")
    d = tmp_path_factory.mktemp("realistic-drift")
    g = load(ensure_gains(sc, d / "run", None, cache_dir=ROOT / "runs" / ".gains-cache"))
    for seed in (1, 2):
        changes = _drift_run(g, "realistic-fault-free", sensor, rate, seed)
        assert all(c.state == "nominal" for c in changes if c.t_s < 6.0), changes
        assert _isolated_within(changes, sensor, 6.0, 10.0), changes


@pytest.mark.parametrize("sensor, rate", [("y", 0.02), ("z", 0.01)])
def test_paper_slow_drifts_isolated_within_10_s(paper_gains_path, sensor, rate):
    g = load(paper_gains_path)
    for seed in (1, 2):
        changes = _drift_run(g, "paper-fault-free", sensor, rate, seed)
        assert all(c.state == "nominal" for c in changes if c.t_s < 6.0), changes
        assert _isolated_within(changes, sensor, 6.0, 10.0), changes


def test_default_config_tests_the_position_states():
    cfg = DecisionConfig()
    assert cfg.drift_states == ("x", "y", "z")
    with pytest.raises(ValueError, match="drift_tau_s"):
        DecisionConfig(drift_tau_s=0.0)
