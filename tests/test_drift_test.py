"""Issue 14, slow drifts and small steps: the kinematic drift test (companion.drift_test).

* known answers of the compiled recursion: a kinematically consistent track gives a zero
  mean (a position and its velocity; a heading and the yaw rate of tilted body rates); a
  noise-free ramp of rate rho settles at ``nu = rho tau_s`` (forward Euler's exact steady
  state); a channel fresh every 5 sets counts with its own threshold; the difference pair;
  the restarts (invalid channel, gap, reversal) and the warm-up;
* the analytic threshold (:func:`statistic_std`, a discrete Lyapunov equation) against the
  empirical std of the compiled recursion driven by white noise (tolerance stated);
* the disturbance's share of the position row (paper: R = e1; realistic: none);
* the GOS masks: a pair counts in residual k when observer k uses all its channels;
* in process, on the designs of the built-in scenarios: drifts of 0.02 m/s on x and y and
  0.01 m/s on z (issue 14's rates) isolated as their unit within 10 s on ``realistic``, and
  on ``paper`` for y and z; 3-sigma z and psi steps isolated as z and psi within 2 s on
  ``paper`` (issue 14); a magnetometer bias isolated as ``mag``, not ``psi|mag``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from numba import njit

from companion.decision import DecisionConfig
from companion.drift_test import (C_ANGLE, C_COUNT, C_KIND, C_PHI, C_POS, C_Q, C_R, C_ROWS,
                                  C_THETA, C_VEL, D_ALPHA_TAU, D_GAP, D_KAPPA_RATE, D_MEAN,
                                  D_Q, D_ROWS, D_DT, D_T_LAST, D_T_POS, D_WARM_S,
                                  MAX_PERIOD_SETS,
                                  disturbance_step_variance, drift_memory, drift_update,
                                  heading_noise, statistic_std)
from design.gains import load
from tools import metrics
from tools.campaign import RunTask, make_scenario
from tools.inprocess import CoreFactory, InProcessLoop

ROOT = Path(__file__).resolve().parents[1]
DT = 0.004
TAU_S, TAU_M = 4.0, 2.0


def _pair(inv_thr: float = 1.0, warm_s: float = 0.0, kind: int = 0, angle: int = 0,
          ny: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One pair on channel 0 (position) and 1 (velocity, or the other source of a
    difference); a yaw-rate pair reads q, r, phi, theta from channels 1-4."""
    f = np.zeros((D_ROWS, 1))
    c = np.full((C_ROWS, 1), -1, dtype=np.int64)
    c[C_POS, 0], c[C_COUNT, 0], c[C_KIND, 0], c[C_ANGLE, 0] = 0, 0, kind, angle
    if kind == 1:
        c[C_Q, 0], c[C_R, 0], c[C_PHI, 0], c[C_THETA, 0] = 1, 2, 3, 4
    else:
        c[C_VEL, 0] = 1
    f[D_KAPPA_RATE, 0] = 1.0 / TAU_S
    f[D_ALPHA_TAU, 0] = TAU_M
    f[D_WARM_S, 0] = warm_s
    f[D_GAP, 0] = 2.5 * DT
    f[D_DT, 0] = DT
    f[D_T_LAST, 0] = f[D_T_POS, 0] = np.nan
    thr = np.full((1, MAX_PERIOD_SETS), inv_thr)
    return f, c, thr


@njit(cache=True)
def _drive(yp: np.ndarray, yv: np.ndarray, f: np.ndarray, c: np.ndarray,
           thr: np.ndarray) -> np.ndarray:
    """drift_update over a series (sample k at k DT); the mean after each sample."""
    y = np.zeros(2)
    valid = np.ones(2, dtype=np.bool_)
    out = np.empty(yp.shape[0])
    for k in range(yp.shape[0]):
        y[0], y[1] = yp[k], yv[k]
        drift_update(k * DT, y, valid, f, c, thr)
        out[k] = f[D_MEAN, 0]
    return out


def test_consistent_motion_gives_zero_mean():
    n = 20000
    t = np.arange(n) * DT
    v = 0.8 * np.sin(1.3 * t) + 0.2                # any motion
    p = 3.0 + np.concatenate(([0.0], np.cumsum(DT * v[:-1])))   # p[k+1] = p[k] + dt v[k]
    m = _drive(p, v, *_pair())
    assert np.max(np.abs(m)) < 1e-9


def test_heading_consistent_with_the_yaw_rate_of_tilted_body_rates():
    """psi' = (q sin(phi) + r cos(phi)) / cos(theta), across the +-pi wrap."""
    n = 5000
    t = np.arange(n) * DT
    phi, theta = 0.3 * np.sin(0.7 * t), 0.2 * np.cos(0.5 * t)
    q, r = 0.4 * np.cos(1.1 * t), 1.5 + 0.3 * np.sin(0.9 * t)
    rate = (q * np.sin(phi) + r * np.cos(phi)) / np.cos(theta)
    psi = 3.0 + np.concatenate(([0.0], np.cumsum(DT * rate[:-1])))
    f, c, thr = _pair(kind=1, angle=1)
    y, valid = np.zeros(5), np.ones(5, dtype=bool)
    worst = 0.0
    for k in range(n):
        y[:] = (math.remainder(psi[k], 2 * math.pi), q[k], r[k], phi[k], theta[k])
        drift_update(k * DT, y, valid, f, c, thr)
        worst = max(worst, abs(f[D_MEAN, 0]))
    assert psi[-1] - psi[0] > 2 * math.pi           # it went through the wrap
    assert worst < 1e-9


def test_difference_pair_and_a_channel_fresh_every_fifth_set():
    """psi_mag - psi (rate 0), psi_mag fresh every 5 sets: a 0.1 rad step on the fresh
    source settles the mean at 0.1 and q at 0.1 x the 5-set threshold."""
    f, c, thr = _pair(kind=2, angle=1)
    thr[0, :] = 1.0
    thr[0, 4] = 7.0                                  # the column of a 5-set period
    y, valid = np.zeros(2), np.ones(2, dtype=bool)
    n = int(4 * TAU_M / DT) * 5
    for k in range(n):
        valid[0] = k % 5 == 0
        y[0] = (0.1 if k > 50 else 0.0) + 0.5        # psi_mag
        y[1] = 0.5                                   # psi
        drift_update(k * DT, y, valid, f, c, thr)
    assert f[D_MEAN, 0] > 0.0 and f[D_Q, 0] == pytest.approx(7.0 * f[D_MEAN, 0], rel=1e-12)


def test_ramp_settles_at_rate_times_tau():
    rho = 0.02
    n = int(20 * TAU_S / DT)
    t = np.arange(n) * DT
    f, c, thr = _pair(inv_thr=10.0)
    m = _drive(rho * t, np.zeros(n), f, c, thr)
    assert m[-1] == pytest.approx(rho * TAU_S, rel=1e-6)
    assert f[D_Q, 0] == pytest.approx(rho * TAU_S * 10.0, rel=1e-6)


def test_restarts_and_warm_up():
    f, c, thr = _pair(inv_thr=100.0, warm_s=49 * DT)
    y, valid = np.array([0.0, 0.0]), np.ones(2, dtype=bool)
    for k in range(49):                           # warming up: statistic 0
        y[0] = 0.01 * k * DT
        drift_update(k * DT, y, valid, f, c, thr)
        assert f[D_Q, 0] == 0.0
    for k in range(49, 400):
        y[0] = 0.05 * k * DT                       # a ramp: q grows past 1
        drift_update(k * DT, y, valid, f, c, thr)
    assert f[D_Q, 0] > 1.0 and c[C_COUNT, 0] == 400
    y[0] = -1.0                                    # a jump back: the mean reverses
    restarted = None
    for k in range(400, 600):
        drift_update(k * DT, y, valid, f, c, thr)
        if restarted is None and c[C_COUNT, 0] <= 1:
            restarted = k
            assert f[D_Q, 0] == 0.0
    assert restarted is not None and restarted < 450
    invalid = np.array([True, False])              # velocity invalid: restart
    drift_update(600 * DT, y, invalid, f, c, thr)
    assert c[C_COUNT, 0] == 0 and math.isnan(f[D_T_LAST, 0])
    drift_update(601 * DT, y, valid, f, c, thr)
    drift_update(610 * DT, y, valid, f, c, thr)         # a gap of 9 periods: restart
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
    m = _drive(yp, yv, *_pair())[int(10 * TAU_S / DT):]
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
    f, c, k, thr = drift_memory(paper_gains, ("x", "y", "z", "z_baro", "psi", "psi_mag"),
                                TAU_S, TAU_M, 5.5, [o.channels for o in gos])
    names = list(paper_gains.channel_names)
    assert [names[i] for i in c[C_POS]] == ["x", "y", "z", "z_baro", "psi", "psi_mag",
                                            "psi_mag"]
    assert [names[i] for i in c[C_VEL, :4]] == ["u", "v", "w", "w"]
    assert list(c[C_KIND]) == [0, 0, 0, 0, 1, 1, 2]
    need = [("x", "u"), ("y", "v"), ("z", "w"), ("z_baro", "w"),
            ("psi", "q", "r", "phi", "theta"), ("psi_mag", "q", "r", "phi", "theta"),
            ("psi_mag", "psi")]
    for o, mask in zip(gos, k):
        assert [bool(mask >> i & 1) for i in range(len(need))] == [
            all(ch in o.channels for ch in chans) for chans in need], o.name
    # the signatures the state machine isolates on: residual k is quiet for unit k
    by_unit = {o.excluded_sensor: int(m) for o, m in zip(gos, k)}
    assert not by_unit["mag"] & (1 << 5 | 1 << 6) and by_unit["psi"] & (1 << 5 | 1 << 6)
    assert not by_unit["gyro"] & (1 << 4 | 1 << 5) and by_unit["gyro"] & (1 << 6)
    # 1 / threshold falls with the sampling period (fewer samples in the mean)
    assert np.all(np.diff(thr[3]) < 0)
    with pytest.raises(ValueError, match="drift test channels"):
        drift_memory(paper_gains, ("theta",), TAU_S, TAU_M, 5.5, [])


def test_magnetometer_heading_noise_includes_levelling(paper_gains):
    noise = {ch["name"]: ch["noise_std"] for ch in paper_gains.channels}
    assert heading_noise(paper_gains, "psi", 70.0) == noise["psi"]
    assert heading_noise(paper_gains, "psi_mag", 0.0) == pytest.approx(noise["psi_mag"])
    assert heading_noise(paper_gains, "psi_mag", 70.0) == pytest.approx(
        math.hypot(noise["psi_mag"], noise["theta"] * math.tan(math.radians(70.0))))


def _drift_run(gains, base: str, sensor: str, rate: float, seed: int, kind: str = "drift"):
    task = RunTask(seed=seed, sensor=sensor, kind=kind, magnitude=rate, duration_s=18.0,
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


@pytest.mark.parametrize("sensor, step", [("z", 0.06), ("psi", 0.015), ("mag", 0.05)])
def test_paper_small_steps_isolated_on_their_unit_within_2_s(paper_gains_path, sensor, step):
    """3 sigma of z (0.02 m) and of psi (0.005 rad), and a magnetometer heading bias:
    each isolated as its own unit (not ``psi|mag``) within 2 s."""
    g = load(paper_gains_path)
    for seed in (1, 2):
        changes = _drift_run(g, "paper-fault-free", sensor, step, seed, kind="bias")
        assert all(c.state == "nominal" for c in changes if c.t_s < 6.0), changes
        assert _isolated_within(changes, sensor, 6.0, 2.0), changes


def test_default_config_tests_the_position_and_heading_channels():
    cfg = DecisionConfig()
    assert cfg.drift_channels == ("x", "y", "z", "z_baro", "psi", "psi_mag")
    with pytest.raises(ValueError, match="drift_tau_s"):
        DecisionConfig(drift_tau_s=0.0)
