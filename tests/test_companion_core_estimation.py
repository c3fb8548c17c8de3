"""companion.estimation: the observer bank against the gains-file equations and on synthetic data."""

from __future__ import annotations

import math

import numpy as np
import pytest

from _core_sim import PAPER_X0, PAPER_XHAT0, simulate
from _fixture_gains import any_gains, design_gains, fixture_gains  # noqa: F401  (fixtures)
from companion import kernels
from companion.estimation import ObserverBank, _weights_function, unwrap_near
from design.conventions import IPSI, STATE_INDEX, wrap_pi
from design.lpv import scheduling_weights
from design.vehicle import load_airframe

PAPER = load_airframe("paper")


def noise_std(g) -> np.ndarray:
    return np.array([c["noise_std"] for c in g.channels])


# --------------------------------------------------------------------------- pure functions
@pytest.mark.parametrize("angle, ref, expect", [
    (-3.1, 3.1, 2 * math.pi - 3.1),
    (3.1, -3.1, 3.1 - 2 * math.pi),
    (0.2, 0.0, 0.2),
    (0.2, 4 * math.pi, 4 * math.pi + 0.2),
])
def test_unwrap_near(angle, ref, expect):
    assert unwrap_near(angle, ref) == pytest.approx(expect)
    assert unwrap_near(unwrap_near(angle, ref), ref) == pytest.approx(expect)  # idempotent


def test_fast_weights_equal_design_scheduling_weights(fixture_gains):
    g = fixture_gains
    fast = _weights_function(g.vertices_rad, g.sigma_rad)
    psis = np.linspace(-20.0, 20.0, 401)
    ref = np.array([scheduling_weights(p, g.vertices_rad, g.sigma_rad) for p in psis])
    np.testing.assert_allclose(np.array([fast(p) for p in psis]), ref, atol=1e-15)
    compiled = np.empty((len(psis), len(g.vertices_rad)))
    verts = np.ascontiguousarray(g.vertices_rad, dtype=float)
    for k, p in enumerate(psis):                  # the bank's and the tracker's kernel
        kernels.weights(float(p), verts, 1.0 / g.sigma_rad, compiled[k])
    np.testing.assert_allclose(compiled, ref, atol=1e-15)


def test_initial_estimate_from_y_averages_channels(fixture_gains):
    """No x0: the first set starts every observer at the mean of each state's channels."""
    bank = ObserverBank(fixture_gains)
    y = bank.C @ PAPER_X0
    y[bank.channel_names.index("z_baro")] = 0.2        # z = 0 and z_baro = 0.2 -> 0.1
    psi_ch = [k for k, c in enumerate(fixture_gains.channels) if c["state"] == "psi"]
    y[psi_ch[1]] += 2 * math.pi                         # another branch: unwrapped first
    bank.correct(y)
    for x in bank.xhat:
        assert x[STATE_INDEX["z"]] == pytest.approx(0.1, abs=1e-12)
        assert x[IPSI] == pytest.approx(PAPER_X0[IPSI], abs=1e-12)
        assert x[STATE_INDEX["x"]] == pytest.approx(PAPER_X0[STATE_INDEX["x"]], abs=1e-12)


# --------------------------------------------------------------------------- the equations
def reference_bank_run(g, x0, ys, dus, blend_step=kernels.DEFAULT_BLEND_STEP_RAD):
    """The gains.py update written naively, one observer at a time (no scattering); each
    observer's weights are those of its own yaw estimate, made again when that estimate has
    moved more than ``blend_step`` (rad) from the one they were made at."""
    names = g.channel_names
    out = []
    z = None
    psi_b = [math.nan] * len(g.observers)
    mus = [None] * len(g.observers)
    for k, (y, du) in enumerate(zip(ys, dus)):
        if z is None:
            z = [x0 - o.T2 @ y[[names.index(c) for c in o.channels]] for o in g.observers]
        xh, rn = [], []
        for j, o in enumerate(g.observers):
            idx = [names.index(c) for c in o.channels]
            yj = y[idx]
            Cj = np.zeros((len(idx), 12))
            for r, c in enumerate(o.channels):
                Cj[r, STATE_INDEX[next(ch["state"] for ch in g.channels if ch["name"] == c)]] = 1
            x = z[j] + o.T2 @ yj
            r = o.W @ (yj - Cj @ x)
            xh.append(x)
            rn.append(np.max(np.abs(r)))
        out.append((np.array(xh), np.array(rn)))
        for j, o in enumerate(g.observers):
            if not abs(wrap_pi(xh[j][IPSI] - psi_b[j])) <= blend_step:     # its own yaw
                psi_b[j] = xh[j][IPSI]
                mus[j] = scheduling_weights(psi_b[j], g.vertices_rad, g.sigma_rad)
            mu = mus[j]
            yj = y[[names.index(c) for c in o.channels]]
            z[j] = sum(mu[i] * (o.Phi[i] @ z[j] + o.Gamma_u[i] @ du + o.Gamma_y[i] @ yj)
                       for i in range(len(mu)))
    return out


@pytest.mark.parametrize("blend_step", [0.0, kernels.DEFAULT_BLEND_STEP_RAD])
def test_bank_equals_naive_equations(any_gains, blend_step):
    g = any_gains
    rng = np.random.default_rng(0)
    n = 300
    x = PAPER_X0.copy()
    ys = np.array([ObserverBank(g).C @ x for _ in range(n)]) + rng.standard_normal((n, 14)) * noise_std(g)
    ys[:, [3, 13]] += np.linspace(0.0, 2.0, n)[:, None]   # a yaw ramp across vertices, unwrapped
    dus = rng.standard_normal((n, 4)) * 0.1
    ref = reference_bank_run(g, PAPER_XHAT0, ys, dus, blend_step)
    bank = ObserverBank(g, PAPER_XHAT0, blend_step_rad=blend_step)
    for k in range(n):
        bank.correct(ys[k])
        np.testing.assert_allclose(bank.xhat, ref[k][0], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(bank.residual_norm, ref[k][1], rtol=1e-9, atol=1e-9)
        bank.propagate(dus[k])


def test_shared_schedule_equals_naive_when_all_agree(fixture_gains):
    """Shared scheduling on 'nominal' equals own scheduling while all yaw estimates agree."""
    g = fixture_gains
    a = ObserverBank(g, PAPER_X0, schedule_source="own")
    b = ObserverBank(g, PAPER_X0, schedule_source="nominal")
    assert (a.schedule_source, b.schedule_source) == ("own", "nominal")
    y = a.C @ PAPER_X0
    for _ in range(5):
        a.correct(y); b.correct(y)
        a.propagate(np.zeros(4)); b.propagate(np.zeros(4))
    np.testing.assert_allclose(a.z, b.z, atol=1e-12)
    np.testing.assert_allclose(a.mu, b.mu, atol=1e-15)


def test_first_correct_starts_at_x0(fixture_gains):
    bank = ObserverBank(fixture_gains, PAPER_XHAT0)
    y = bank.C @ PAPER_X0
    bank.correct(wrap_pi(y))
    np.testing.assert_allclose(bank.xhat, np.tile(PAPER_XHAT0, (bank.n_obs, 1)), atol=1e-12)
    assert bank.initialised


def test_rms_and_peak_kinds(fixture_gains):
    a = ObserverBank(fixture_gains, PAPER_X0, residual_kind="rms")
    y = a.C @ PAPER_X0 + 0.05
    a.correct(y)
    np.testing.assert_allclose(a.residual_norm, a.residual_rms)
    assert (a.residual_peak >= a.residual_rms - 1e-12).all()
    with pytest.raises(ValueError):
        ObserverBank(fixture_gains, residual_kind="l1")


# --------------------------------------------------------------------------- hygiene
def test_invalid_and_nonfinite_channels_are_held(fixture_gains):
    g = fixture_gains
    bank = ObserverBank(g, PAPER_X0)
    y = bank.C @ PAPER_X0
    bank.correct(y)
    bank.propagate(np.zeros(4))
    iz = bank.channel_names.index("z")
    ibaro = bank.channel_names.index("z_baro")
    bad = y.copy()
    bad[iz] = np.nan
    bad[ibaro] = 123.0
    valid = np.ones(14, bool)
    valid[ibaro] = False            # flagged invalid: its value must be ignored too
    bank.correct(bad, valid)
    assert np.isfinite(bank.xhat).all() and np.isfinite(bank.residual_norm).all()
    assert bank.y_used[iz] == pytest.approx(y[iz]) and bank.y_used[ibaro] == pytest.approx(y[ibaro])
    uses = {n: bool(a) for n, a in zip(bank.names, bank.affected)}
    assert uses == {"nominal": True, "no_x": True, "no_y": True, "no_z": True, "no_psi": True}
    # only z_baro invalid: no_z still uses z_baro -> affected; nothing else is spared either
    assert bank.nonfinite_samples == 1
    bank.propagate(np.array([np.nan, 0.0, 0.0, 0.0]))
    assert np.isfinite(bank.z).all()


def test_affected_names_observers_using_the_channel(fixture_gains):
    bank = ObserverBank(fixture_gains, PAPER_X0)
    y = bank.C @ PAPER_X0
    valid = np.ones(14, bool)
    valid[bank.channel_names.index("x")] = False
    bank.correct(y, valid)
    assert dict(zip(bank.names, bank.affected.tolist())) == {
        "nominal": True, "no_x": False, "no_y": True, "no_z": True, "no_psi": True}


def test_yaw_through_pi_stays_continuous(fixture_gains):
    """Yaw ramps through +pi; wrapped channels must not make the estimate jump by 2 pi."""
    g = fixture_gains
    bank = ObserverBank(g, None)
    x = PAPER_X0.copy()
    rng = np.random.default_rng(2)
    psis = []
    for k in range(1500):
        x[IPSI] = 2.9 + 0.0005 * k                 # 2.9 -> 3.65 rad
        x[STATE_INDEX["r"]] = 0.0005 / g.sample_time_s
        y = bank.C @ x + rng.standard_normal(14) * noise_std(g)
        y[[3, 13]] = wrap_pi(y[[3, 13]])
        bank.correct(y)
        psis.append(bank.xhat[:, IPSI].copy())
        bank.propagate(np.zeros(4))
    psis = np.array(psis)
    assert np.abs(np.diff(psis, axis=0)).max() < 0.05
    np.testing.assert_allclose(psis[-1], x[IPSI], atol=0.05)
    assert bank.residual_norm.max() < 6.0


# --------------------------------------------------------------------------- convergence / GOS
def test_convergence_from_the_paper_initial_error(any_gains):
    """x(0) = [0.2, 0.5, 0, 1.2217, 0...], xhat(0) = [0.2, 0.3, 0, ...]: errors vanish."""
    g = any_gains
    ref = lambda t: PAPER_X0[[0, 1, 2, 3]]  # noqa: E731
    run = simulate(g, PAPER, 5.0, PAPER_X0, PAPER_XHAT0, ref, seed=1)
    err0 = np.abs(run.xhat_all[0] - run.x[0])
    assert err0[:, IPSI].min() > 1.2           # the paper's large initial yaw error
    tail = slice(int(3.0 / g.sample_time_s), None)
    err = np.abs(run.xhat_all[tail] - run.x[tail][:, None, :]).max(axis=0)   # (n_obs, 12)
    # xhat = z + T2 y passes part of the measurement noise straight through (z: a third of
    # the 0.1 m baro noise, half of it in no_z), so the bounds are a few sigmas of that.
    bound = np.array([0.06, 0.06, 0.25, 0.05, 0.02, 0.02, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05])
    for j, o in enumerate(g.observers):
        keep = [i for i, s in enumerate(("x", "y", "z", "psi", "theta", "phi", "u", "v", "w",
                                         "p", "q", "r")) if s not in o.dead_reckoned_states]
        assert (err[j, keep] < bound[keep]).all(), (o.name, err[j])
    assert run.rn[tail].max() < 8.0


SENSOR_CHANNEL = {"x": "x", "y": "y", "z": "z", "psi": "psi"}
BIAS = {"x": 0.5, "y": 0.5, "z": 0.5, "psi": 0.2}


def hover_run(g, fault_sensor: str | None, seconds: float = 4.0, onset: float = 2.0, seed: int = 5):
    """Synthetic hover data (true state constant, du = 0) through the bank; (n, n_obs) norms."""
    bank = ObserverBank(g, PAPER_X0)
    rng = np.random.default_rng(seed)
    n = int(round(seconds / g.sample_time_s))
    noise = rng.standard_normal((n, 14)) * noise_std(g)
    out = np.empty((n, bank.n_obs))
    for k in range(n):
        y = bank.C @ PAPER_X0 + noise[k]
        if fault_sensor is not None and k * g.sample_time_s >= onset:
            y[bank.channel_names.index(SENSOR_CHANNEL[fault_sensor])] += BIAS[fault_sensor]
        bank.correct(y)
        out[k] = bank.residual_norm
        bank.propagate(np.zeros(4))
    return bank, out


@pytest.mark.parametrize("sensor", ["x", "y", "z", "psi"])
def test_incidence_matrix_numerically(any_gains, sensor):
    """Bias on sensor k: residual k is exactly the fault-free one, every other one rises."""
    g = any_gains
    bank, free = hover_run(g, None)
    _, faulty = hover_run(g, sensor)
    after = slice(int(2.0 / g.sample_time_s), int(2.5 / g.sample_time_s))
    for s_j, j in zip(g.monitored_sensors, bank.gos_index):
        if s_j == sensor:
            np.testing.assert_allclose(faulty[:, j], free[:, j], rtol=1e-9, atol=1e-9)
        else:
            assert faulty[after, j].max() > 2.0 * free[after, j].max(), (sensor, s_j)


def test_gos_residual_is_the_gos_rows(fixture_gains):
    bank = ObserverBank(fixture_gains, PAPER_X0)
    bank.correct(bank.C @ PAPER_X0 + 0.05)
    np.testing.assert_array_equal(bank.gos_residual, bank.residual[bank.gos_index])
    np.testing.assert_allclose(np.abs(bank.gos_residual).max(axis=1), bank.gos_residual_norm)


def _decided_hover(g, dec, bias_sigma: float, seed: int, seconds: float = 10.0,
                   t_fault: float = 5.0, channel: str = "z"):
    """Linear hover, channel noise, a bias of ``bias_sigma`` channel sigmas from t_fault; the
    bank's GOS residuals fed to the compiled decision (core_kernels.feed_decision)."""
    from types import SimpleNamespace

    from companion import core_kernels as ck
    from design.conventions import N_STATE

    rng = np.random.default_rng(seed)
    bank = ObserverBank(g, np.zeros(N_STATE))
    mem = ck.build_memory(g, None, False, dec)
    sig = noise_std(g)
    ic = g.channel_names.index(channel)
    n = len(g.monitored_sensors)
    out = []
    for k in range(int(round(seconds / g.sample_time_s))):
        t = k * g.sample_time_s
        y = rng.standard_normal(len(sig)) * sig
        if t >= t_fault:
            y[ic] += bias_sigma * sig[ic]
        bank.correct(y)
        st, se = ck.feed_decision(mem, t, bank.gos_residual, bank.gos_residual_norm)
        pat = int(mem.ints[ck.I_PATTERN_MASK])
        out.append(SimpleNamespace(
            t_s=t, state=ck.STATE_CODES[st],
            sensor=None if se < 0 else (ck.SENSOR_CODES + ck.verdict_codes(g)[2])[se],
            fired=tuple(bool((pat >> j) & 1) for j in range(n)),
            statistics=mem.dec_res[mem.ints[ck.I_STAT_ROW]].copy()))
        bank.propagate(np.zeros(4))
    return out


def test_moving_mean_isolates_a_z_bias_the_rms_statistic_misses(fixture_gains):
    """Bank-driven: a 6-sigma z bias, which the observers partly absorb (z has two sources),
    is isolated by the default statistic ("max"); the moving-RMS statistic alone stays
    below half its threshold."""
    from companion.decision import DecisionConfig, decision_from_gains

    g = fixture_gains
    dec = decision_from_gains(g, seconds=20.0, seed=0)
    assert dec.uses_residual_vectors
    out = _decided_hover(g, dec, 6.0, seed=3)
    assert all(d.state == "nominal" for d in out if d.t_s < 5.0)
    # the fixture's paper-mode bank cannot tell a z fault from a constant baro bias
    # (design.isolability): the pair is reported as its group
    assert (out[-1].state, out[-1].sensor) == ("isolated", "z|baro")
    rms = decision_from_gains(g, DecisionConfig(statistic="rms"), seconds=20.0, seed=0)
    out_r = _decided_hover(g, rms, 6.0, seed=3)
    assert all(d.state == "nominal" for d in out_r)
    late = np.array([d.statistics for d in out_r if d.t_s > 5.0])
    assert (late.max(axis=0) < 0.5 * np.array(rms.thresholds)).all()


def test_moving_mean_no_false_alarm_on_fresh_noise(fixture_gains):
    from companion.decision import decision_from_gains

    g = fixture_gains
    dec = decision_from_gains(g, seconds=20.0, seed=0)
    out = _decided_hover(g, dec, 0.0, seed=17, seconds=20.0)
    assert all(d.state == "nominal" and not any(d.fired) for d in out)
