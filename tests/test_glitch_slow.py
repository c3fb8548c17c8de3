"""Issue 14, glitches: the outlier gate before the bank's correction.

* companion.kernels.bank_gate against a dense numpy reference (the prediction
  ``z_row + T2_row y_held`` of the state a channel measures, the normalised innovation,
  the substitute), its run rules (exit after ``exit_samples`` back inside half the gate,
  re-admission after ``hold_s`` unless the unit is isolated, one channel per state);
* companion.kernels.bank_raw_residual: the residuals of the raw measurement at the
  estimate corrected with the substitute, against ``W_j (y - C xhat_j)`` in numpy;
* the calibrated gates (margin x P99.9 of the fault-free innovation, position channels);
* the glitch scenarios (shared/scenarios/*-glitch-y.toml: y +2 m for 1 s at 25 s) on the
  in-process engine: isolated as y, tilt below GLITCH_TILT_MAX_DEG, the diagnosis back to
  nominal within CLEAR_MAX_S of the glitch's end, nothing before it.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion import kernels as K
from companion.decision import DecisionConfig, calibrate
from companion.estimation import ObserverBank
from design.gains import load, observer_name
from shared.scenario import load_scenario
from tools import metrics
from tools.inprocess import CoreFactory, InProcessLoop

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "shared" / "scenarios"
GLITCH_START_S, GLITCH_END_S = 25.0, 26.0
GLITCH_TILT_MAX_DEG = 20.0     # issue 14's bound
CLEAR_MAX_S = 1.0              # issue 14's bound


def _bank(gains) -> ObserverBank:
    bank = ObserverBank(gains, x0=np.zeros(12))
    rng = np.random.default_rng(3)
    y0 = rng.normal(0.0, 0.05, bank.n_y)
    bank.correct(y0)
    bank.propagate(rng.normal(0.0, 0.1, 4))
    return bank


def _gate_table(gains, limit: float) -> np.ndarray:
    ny = len(gains.channel_names)
    g = np.zeros((K.G_ROWS, ny))
    g[K.G_SINCE] = g[K.G_HSINCE] = g[K.G_HEND] = np.nan
    sig = np.array([c["noise_std"] for c in gains.channels])
    g[K.G_INV_SIGMA] = 1.0 / sig
    pos = [gains.channel_names.index(n) for n in ("x", "y", "z", "z_baro")]
    g[K.G_LIMIT, pos] = limit
    return g


def _prediction(bank: ObserverBank, row: int) -> np.ndarray:
    """Dense reference: the state each channel measures, of z_row + T2_row y_held."""
    n_obs, ny = bank.n_obs, bank.n_y
    z = bank._fmem[row * 12:(row + 1) * 12]
    y_held = bank._fmem[n_obs * 12 + 4:n_obs * 12 + 4 + ny]
    x = z + bank.T2_full[row] @ y_held
    return bank.C @ x


def test_gate_prediction_substitute_and_raw_residual_match_numpy(paper_gains):
    bank = _bank(paper_gains)
    row = bank.index(observer_name(None))
    pred = _prediction(bank, row)
    ny = bank.n_y
    iy = paper_gains.channel_names.index("y")
    y = pred + np.random.default_rng(5).normal(0.0, 0.02, ny)
    y[iy] += 2.0                              # a 100-sigma glitch on y
    gate = _gate_table(paper_gains, 10.0)
    y_sub = np.zeros(ny)
    valid = np.ones(ny, dtype=bool)
    n = K.bank_gate(30.0, y, valid, row, True, 2.0, 0.5, 50, 0, 0, 0.2, 10.0, gate,
                    bank._fmem, bank._imem, y_sub)
    sig = np.array([c["noise_std"] for c in paper_gains.channels])
    tested = gate[K.G_INV_SIGMA] > 0
    np.testing.assert_allclose(gate[K.G_NU][tested], (np.abs(y - pred) / sig)[tested],
                               rtol=1e-12, atol=1e-12)
    assert n == 1 and gate[K.G_COUNT, iy] == 1 and gate[K.G_SINCE, iy] == 30.0
    assert y_sub[iy] == pytest.approx(pred[iy], abs=1e-12)
    others = np.arange(ny) != iy
    np.testing.assert_array_equal(y_sub[others], y[others])
    assert gate[K.G_DY, iy] == pytest.approx(y[iy] - pred[iy], abs=1e-12)
    # correction with the substitute, then the raw residuals
    out = np.zeros(bank.n_obs * (12 + ny + 2))
    K.bank_correct(y_sub, valid, bank._fmem, bank._imem, out)
    K.bank_raw_residual(gate[K.G_DY], bank._fmem, bank._imem, out)
    nz = bank.n_obs * 12
    xhat = out[:nz].reshape(bank.n_obs, 12)
    r = out[nz:nz + bank.n_obs * ny].reshape(bank.n_obs, ny)
    peak = out[nz + bank.n_obs * ny + bank.n_obs:]
    for j in range(bank.n_obs):
        ref = bank.W_full[j] @ (y - bank.C @ xhat[j])
        np.testing.assert_allclose(r[j], ref, rtol=1e-10, atol=1e-10)
        assert peak[j] == pytest.approx(np.abs(ref).max(), rel=1e-10, abs=1e-12)
    # the estimate did not take the glitch: it is the one corrected with y_sub
    assert abs(xhat[row, 1] - pred[iy]) < 0.5


def _step(gate, bank, row, t, y, *, keep=0, hold=2.0, exit_n=3, held=0, hold_exit_s=0.2,
          backoff_s=10.0):
    y_sub = np.zeros(bank.n_y)
    n = K.bank_gate(t, y, np.ones(bank.n_y, dtype=bool), row, True, hold, 0.5, exit_n, keep,
                    held, hold_exit_s, backoff_s, gate, bank._fmem, bank._imem, y_sub)
    return n, y_sub


def test_gate_run_rules(paper_gains):
    """Exit after exit_n samples inside half the gate (G_ENDED = the run's length);
    re-admission after hold_s, not while the unit is isolated (keep)."""
    bank = _bank(paper_gains)
    row = bank.index(observer_name(None))
    pred = _prediction(bank, row)
    iy = paper_gains.channel_names.index("y")
    sig_y = paper_gains.channels[iy]["noise_std"]
    dt = 0.004
    out_y, in_y, mid_y = pred.copy(), pred.copy(), pred.copy()
    out_y[iy] += 20.0 * sig_y                 # outside the gate of 10 sigma
    mid_y[iy] += 7.0 * sig_y                  # inside the gate, outside its half
    # (the bank is not corrected between the calls: the prediction stays pred)
    gate = _gate_table(paper_gains, 10.0)
    assert _step(gate, bank, row, 0.0, out_y)[0] == 1
    assert _step(gate, bank, row, dt, mid_y)[0] == 1          # still in the run
    for k in range(2):
        assert _step(gate, bank, row, (2 + k) * dt, in_y)[0] == 1
        assert gate[K.G_ENDED, iy] == 0.0
    assert _step(gate, bank, row, 4 * dt, in_y)[0] == 0       # third sample inside: ended
    assert gate[K.G_ENDED, iy] == pytest.approx(4 * dt)
    assert np.isnan(gate[K.G_SINCE, iy]) and gate[K.G_COUNT, iy] == 4
    # re-admission after hold_s
    gate = _gate_table(paper_gains, 10.0)
    t = 0.0
    while t < 2.0 - 1e-9:
        assert _step(gate, bank, row, t, out_y)[0] == 1
        t += dt
    assert _step(gate, bank, row, t, out_y)[0] == 0 and gate[K.G_READMIT, iy] == 1.0
    assert _step(gate, bank, row, t + dt, out_y)[0] == 0     # admitted until back inside
    assert _step(gate, bank, row, t + 2 * dt, in_y)[0] == 0 and gate[K.G_READMIT, iy] == 0.0
    # ... but not while the unit is isolated
    gate = _gate_table(paper_gains, 10.0)
    for k in range(int(3.0 / dt)):
        assert _step(gate, bank, row, k * dt, out_y, keep=1 << iy)[0] == 1


def test_one_channel_per_state_is_gated(paper_gains):
    """z and z_baro both outside: only the one further outside its gate starts a run."""
    bank = _bank(paper_gains)
    row = bank.index(observer_name(None))
    pred = _prediction(bank, row)
    names = paper_gains.channel_names
    iz, ib = names.index("z"), names.index("z_baro")
    sig = np.array([c["noise_std"] for c in paper_gains.channels])
    y = pred.copy()
    y[iz] += 15.0 * sig[iz]
    y[ib] += 40.0 * sig[ib]
    gate = _gate_table(paper_gains, 10.0)
    n, y_sub = _step(gate, bank, row, 0.0, y)
    assert n == 1 and y_sub[iz] == y[iz] and y_sub[ib] == pytest.approx(pred[ib], abs=1e-12)


def test_calibrated_gates(paper_gains):
    """gate = margin x P99.9 of the fault-free normalised innovation, position channels
    only (DecisionConfig.gate_states); proportional to the margin."""
    a = calibrate(paper_gains, seconds=8.0, seed=2)
    b = calibrate(paper_gains, seconds=8.0, seed=2, config=DecisionConfig(gate_margin=1.0))
    names = paper_gains.channel_names
    gated = {names[c] for c, g in enumerate(a.gates) if g > 0}
    assert gated == {"x", "y"}          # z and psi have two sources: not gated
    # a one-step innovation of Gaussian noise: P99.9 at least the noise's own 3.29 sigma
    assert all(g > DecisionConfig().gate_margin * 3.29 for g in a.gates if g > 0)
    np.testing.assert_allclose(np.array(b.gates) * DecisionConfig().gate_margin, a.gates,
                               rtol=1e-12)
    assert a.gate_noise_std == tuple(float(c["noise_std"]) for c in paper_gains.channels)
    off = calibrate(paper_gains, seconds=8.0, seed=2, config=DecisionConfig(gate_states=None))
    assert off.gates is None and off.thresholds == a.thresholds
    with pytest.raises(ValueError, match="gate_noise_std"):
        replace(DecisionConfig(), gates=(1.0,))


def _glitch_run(gains, scenario: Path, seed: int):
    fac = CoreFactory(gains)
    sc = load_scenario(scenario).with_overrides(seed=seed)
    core = fac(np.asarray(sc.initial_estimate, dtype=float), True)
    r = InProcessLoop(sc, gains, core).run()
    return r, metrics.changes_from_samples(r.t_s, r.state, r.sensor)


def _check_glitch(r, changes):
    assert all(c.state == "nominal" for c in changes if 5.0 <= c.t_s < GLITCH_START_S), changes
    verdicts = {(c.state, c.sensor) for c in changes if c.state != "nominal"}
    assert verdicts <= {("detected", None), ("isolated", "y")}, changes
    assert ("isolated", "y") in verdicts, changes
    cleared = [c for c in changes if c.t_s > GLITCH_START_S and c.state == "nominal"]
    assert cleared and cleared[0].t_s - GLITCH_END_S <= CLEAR_MAX_S, changes
    assert all(c.t_s <= cleared[0].t_s for c in changes), changes
    assert r.max_tilt_deg < GLITCH_TILT_MAX_DEG
    assert r.loss_of_control_s is None and r.finite


@pytest.mark.parametrize("seed", (1, 2))
def test_paper_glitch_keeps_flying_and_clears(paper_gains_path, seed):
    r, changes = _glitch_run(load(paper_gains_path), SCEN / "paper-glitch-y.toml", seed)
    _check_glitch(r, changes)


def test_realistic_glitch_keeps_flying_and_clears(tmp_path_factory):
    """small_quad, GPS-like noise (0.15 m), wind: gains designed for the scenario's sensors
    as tools.sitl does."""
    from tools.sitl import ensure_gains

    sc = load_scenario(SCEN / "realistic-glitch-y.toml")
    d = tmp_path_factory.mktemp("realistic-glitch")
    g = load(ensure_gains(sc, d / "run", None, cache_dir=ROOT / "runs" / ".gains-cache"))
    r, changes = _glitch_run(g, SCEN / "realistic-glitch-y.toml", 1)
    _check_glitch(r, changes)


def test_far_gate_on_the_z_channels_only(paper_gains):
    """GNSS z and baro (two sources of z) are gated at DecisionConfig.far_gate_sigmas, the
    heading channels not at all, x and y at their calibrated gates."""
    from companion import core_kernels as ck
    from companion.decision import decision_from_gains

    dec = decision_from_gains(paper_gains, seconds=10.0, seed=0)
    mem = ck.build_memory(paper_gains, None, True, dec)
    lim = dict(zip(paper_gains.channel_names, mem.gate[K.G_LIMIT]))
    far = dec.config.far_gate_sigmas
    assert far == 100.0 and lim["z"] == far and lim["z_baro"] == far
    assert lim["psi"] == 0.0 and lim["psi_mag"] == 0.0
    assert 5.0 < lim["x"] < 20.0 and 5.0 < lim["y"] < 20.0


def _campaign_run(gains, seed: int, sensor: str, kind: str, magnitude: float,
                  duration_s: float, end_s: float = 12.0):
    """One tools.campaign fault (from 6 s to ``end_s``) on ``paper-fault-free``, in process,
    FTC on: (the loop's result, its decision changes)."""
    from tools.campaign import RunTask, make_scenario

    sc = make_scenario(RunTask(seed=seed, sensor=sensor, kind=kind, magnitude=magnitude,
                               duration_s=duration_s, fault_start_s=6.0, fault_end_s=end_s))
    core = CoreFactory(gains)(np.asarray(sc.initial_estimate, dtype=float), True)
    r = InProcessLoop(sc, gains, core).run()
    return r, metrics.changes_from_samples(r.t_s, r.state, r.sensor)


@pytest.mark.parametrize("seed", (1, 2))
def test_absurd_baro_is_isolated_and_the_vehicle_flies_on(paper_gains_path, seed):
    """A pressure scaled by 1.1 (the baro 850 m below home): before the far gate the
    nominal estimate followed it, a loss of control at the onset and the vehicle upside
    down (tilt 178 deg, seeds 1-3); now isolated as baro within 0.5 s, no loss of control."""
    r, changes = _campaign_run(load(paper_gains_path), seed, "baro", "scale", 0.1, 14.0)
    first = next(c for c in changes if c.t_s >= 6.0 and c.state == "isolated")
    assert first.sensor == "baro" and first.t_s - 6.0 <= 0.5, changes
    assert r.loss_of_control_s is None and r.max_tilt_deg < 20.0


def test_isolation_hold_rules(paper_gains):
    """The isolation hold (bank_gate's ``hold`` bits, G_HOLD = H): nothing is replaced until
    the moving mean of nu / sigma (time constant ``hold_exit_s``) is beyond H / 2 (armed: a
    persistent offset; alternating samples of the same size never arm it); then every sample
    is, whatever its size, until the samples have been inside H / 2 for ``hold_exit_s``:
    G_ENDED is the hold's length and the sample that ends it goes through.  Within
    ``backoff_s`` of that end a new hold does not end that way; a cleared bit ends it."""
    bank = _bank(paper_gains)
    row = bank.index(observer_name("z"))       # the source: it does not read GNSS z
    pred = _prediction(bank, row)
    iz = paper_gains.channel_names.index("z")
    sig_z = paper_gains.channels[iz]["noise_std"]
    dt, tau = 0.004, 0.02
    a = 1.0 - math.exp(-dt / tau)
    gate = _gate_table(paper_gains, 0.0)
    gate[K.G_HOLD, iz] = 8.0
    up, down, back = pred.copy(), pred.copy(), pred.copy()
    up[iz] += 12.0 * sig_z
    down[iz] -= 12.0 * sig_z
    back[iz] += 1.0 * sig_z                   # inside half the limit
    bits = 1 << iz
    t = 0.0
    for k in range(50):                       # +-12 sigma in turn: a mean near 0, not armed
        n, y_sub = _step(gate, bank, row, t, up if k % 2 else down, held=bits,
                         hold_exit_s=tau)
        assert n == 0 and gate[K.G_ARMED, iz] == 0.0
        t += dt
    assert abs(gate[K.G_HMEAN, iz]) < 12.0 * a
    mean = gate[K.G_HMEAN, iz]
    k_arm = None
    for k in range(20):                       # +12 sigma held: the mean rises past 4
        n, y_sub = _step(gate, bank, row, t, up, held=bits, hold_exit_s=tau)
        mean += a * (12.0 - mean)
        assert gate[K.G_HMEAN, iz] == pytest.approx(mean, rel=1e-12)
        assert (n == 1) == (mean > 4.0)
        if n == 1 and k_arm is None:
            k_arm = k
            assert y_sub[iz] == pytest.approx(pred[iz], abs=1e-12)
            assert gate[K.G_DY, iz] == pytest.approx(12.0 * sig_z, rel=1e-9)
        t += dt
    assert k_arm is not None and gate[K.G_COUNT, iz] == 0     # a held sample is no outlier
    t_start = 0.0
    for k in range(5):                        # back inside: 0.02 s = 5 samples
        n, _ = _step(gate, bank, row, t, back, held=bits, hold_exit_s=tau)
        assert n == 1 and gate[K.G_ENDED, iz] == 0.0
        t += dt
    n, y_sub = _step(gate, bank, row, t, back, held=bits, hold_exit_s=tau)
    assert n == 0 and y_sub[iz] == back[iz]
    assert gate[K.G_ENDED, iz] == pytest.approx(t - t_start)
    assert gate[K.G_HEND, iz] == pytest.approx(t) and np.isnan(gate[K.G_HSINCE, iz])
    t_end = t
    # a new hold within the backoff: armed, held, but it does not end inside
    for k in range(40):
        t += dt
        n, _ = _step(gate, bank, row, t, up if k < 20 else back, held=bits,
                     hold_exit_s=tau, backoff_s=1.0)
        assert gate[K.G_ENDED, iz] == 0.0
    assert n == 1
    # after the backoff it does
    t = t_end + 1.0
    for k in range(20):
        _step(gate, bank, row, t + k * dt, up, held=bits, hold_exit_s=tau, backoff_s=1.0)
    n, _ = _step(gate, bank, row, t + 20 * dt, back, held=bits, hold_exit_s=0.0,
                 backoff_s=1.0)
    assert n == 0 and gate[K.G_ENDED, iz] > 0.0
    # the bit cleared (the isolation over): the hold ends, nothing replaced
    for k in range(20):
        _step(gate, bank, row, t + (21 + k) * dt, up, held=bits, hold_exit_s=tau)
    assert gate[K.G_ARMED, iz] == 1.0
    n, _ = _step(gate, bank, row, t + 42 * dt, up, held=0, hold_exit_s=tau)
    assert n == 0 and np.isnan(gate[K.G_HSINCE, iz])


def test_held_channels_are_the_units_that_the_source_does_not_read(paper_gains):
    """core_kernels._held_channels: of an isolated unit's channels, those the FTC source
    does not use (none while the source is still the nominal observer)."""
    from companion import core_kernels as ck
    from companion.decision import decision_from_gains

    dec = decision_from_gains(paper_gains, seconds=10.0, seed=0)
    mem = ck.build_memory(paper_gains, None, True, dec)
    names = [o.name for o in paper_gains.observers]
    ch = paper_gains.channel_names
    unit = mem.gate_units[ck.SENSOR_CODES.index("z")]
    assert unit == 1 << ch.index("z")
    assert ck._held_channels(unit, names.index(observer_name("z")), mem) == unit
    assert ck._held_channels(unit, names.index(observer_name(None)), mem) == 0
    mag = mem.gate_units[ck.SENSOR_CODES.index("mag")]
    assert ck._held_channels(mag, names.index(observer_name("mag")), mem) == mag
    holds = dict(zip(ch, mem.gate[K.G_HOLD]))
    assert holds["x"] == holds["y"] == 0.0    # gated channels have the gate instead
    # margin x P99.9 of a one-step innovation (Gaussian: 3.29 sigma; a 10 s run's estimate)
    assert all(holds[c] > DecisionConfig().gate_margin * 3.0 for c in ("z", "z_baro", "psi",
                                                                        "psi_mag"))


@pytest.mark.parametrize("sensor,magnitude", (("z", 0.5), ("psi", 0.2), ("mag", 0.2)))
def test_isolated_fault_clears_within_a_second_of_its_end(paper_gains_path, sensor,
                                                          magnitude):
    """A bias isolated with FTC on: its channels are held out of every observer, so none
    absorbs it and its end is seen at once: back to nominal within CLEAR_MAX_S (it took
    2.1-2.7 s before the hold: z 2.65 s, psi 2.14 s, mag 2.24 s on seeds 1-2)."""
    gains = load(paper_gains_path)
    for seed in (1, 2):
        r, changes = _campaign_run(gains, seed, sensor, "bias", magnitude, 16.0)
        iso = [c for c in changes if c.state == "isolated"]
        assert iso and iso[0].sensor == sensor and iso[0].t_s < 7.0, changes
        back = [c for c in changes if c.t_s >= 12.0 and c.state == "nominal"]
        assert back and back[0].t_s - 12.0 <= CLEAR_MAX_S, changes
        assert all(c.t_s <= back[0].t_s for c in changes), changes


@pytest.mark.parametrize("seed", (1, 2))
def test_stuck_magnetometer_stays_isolated_and_its_end_is_no_new_fault(paper_gains_path, seed):
    """A magnetometer stuck from 6 to 12 s on ``paper``: isolated as mag for the whole fault
    (the hold is armed by a persistent offset and only ends when the samples are back),
    nominal within CLEAR_MAX_S of its end and nothing after (the drift test's pairs
    restart with the hold's end; before, the return read as a new fault 0.6 s later, and
    a hold armed by one sample ended in the middle of the fault)."""
    r, changes = _campaign_run(load(paper_gains_path), seed, "mag", "stuck", 0.0, 16.0)
    during = [c for c in changes if 6.0 <= c.t_s < 12.0 and c.state != "detected"]
    assert during and all((c.state, c.sensor) == ("isolated", "mag") for c in during), changes
    after = [c for c in changes if c.t_s >= 12.0]
    assert [c.state for c in after] == ["nominal"], changes
    assert after[0].t_s - 12.0 <= CLEAR_MAX_S
