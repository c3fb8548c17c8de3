"""The fault decision (compiled, companion.core_kernels.decide): incidence matrix,
persistence, hysteresis, isolation, overrides, thresholds.

Residual streams here are scripted (the decision only sees numbers), fed to the compiled
decision on a CoreMemory (:func:`companion.core_kernels.feed_decision`); the bank-driven
tests are in test_companion_core_estimation.py / test_companion_core_control.py.  Known
answers: exact fire / isolate / clear ticks on streams with binary-exact sample times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from _fixture_gains import cached_fixture_gains, fixture_gains  # noqa: F401  (pytest fixture)
from companion import core_kernels as ck
from companion.decision import (AMBIGUOUS, DETECTED, ISOLATED, LINK_LOST, NOMINAL,
                                SENSOR_INVALID, STATES, DecisionConfig, FaultDecision,
                                MeanFilter, ResidualFilter, calibrate_thresholds,
                                consistent_sensors, decision_from_gains, incidence_matrix)

SENSORS = ("x", "y", "z", "psi")
#: What the paper-mode bank (the fixture: x, y, z, psi monitored, all 14 channels) reports
#: for a fault on each monitored sensor (design.isolability, known answers): a z fault's
#: pattern is also a constant baro bias's (no_z has only the baro for z), a psi fault's
#: also a constant mag bias's; every residual firing is the signature of the five
#: unmonitored units, reported as their group.
VERDICT = {"x": "x", "y": "y", "z": "z|baro", "psi": "psi|mag"}
ALL_FIRE = "attitude|velocity|gyro|baro|mag"
DT = 0.004
THR = (1.0, 1.0, 1.0, 1.0)
N_Y = 14


@dataclass
class Out:
    """One decision, decoded from the codes and the memory."""

    t_s: float
    state: str
    sensor: str | None
    fired: tuple[bool, ...]          # the pattern the verdict is on
    onset_s: float | None
    statistics: tuple[float, ...]

    @property
    def candidates(self) -> tuple[str, ...]:
        return tuple(SENSORS[k] for k in consistent_sensors(self.fired, incidence_matrix(SENSORS)))


class Dec:
    """The compiled decision on a fresh CoreMemory of the fixture gains (x, y, z, psi)."""

    def __init__(self, config: DecisionConfig) -> None:
        self.config = config
        self.fd = FaultDecision(SENSORS, config)
        g = cached_fixture_gains()
        assert tuple(g.monitored_sensors) == SENSORS
        self.mem = ck.build_memory(g, None, False, self.fd)
        self.thresholds = self.fd.thresholds
        self.names = ck.SENSOR_CODES + ck.verdict_codes(g)[2]

    def update(self, t_s: float, norms, vectors=None, invalid: tuple[str, ...] = ()) -> Out:
        mem = self.mem
        vec = np.zeros((len(SENSORS), N_Y)) if vectors is None else vectors
        mask = sum(1 << ck.SENSOR_CODES.index(s) for s in invalid)
        state, sensor = ck.feed_decision(mem, t_s, vec, np.asarray(norms, dtype=float), mask)
        pattern = int(mem.ints[ck.I_PATTERN_MASK])
        onset = float(mem.fs[ck.F_EPISODE_ONSET])
        return Out(t_s, ck.STATE_CODES[state], None if sensor < 0 else self.names[sensor],
                   tuple(bool((pattern >> k) & 1) for k in range(len(SENSORS))),
                   None if mem.ints[ck.I_FDI_STATE] == 0 or onset != onset else onset,
                   tuple(mem.dec_res[mem.ints[ck.I_STAT_ROW]].tolist()))


def run(dec: Dec, values: np.ndarray, t0: float = 0.0, dt: float = DT):
    """Feed rows of ``values`` every ``dt``; return the list of decisions."""
    return [dec.update(t0 + k * dt, row) for k, row in enumerate(values)]


def stream(seconds: float, low: float = 0.3) -> np.ndarray:
    return np.full((int(round(seconds / DT)), len(SENSORS)), low)


def fault_rows(values: np.ndarray, t_from: float, t_to: float, sensor: str, level: float = 3.0):
    """Raise every residual except the one ignoring ``sensor`` (its incidence column)."""
    k = SENSORS.index(sensor)
    a, b = int(round(t_from / DT)), int(round(t_to / DT))
    for j in range(len(SENSORS)):
        if j != k:
            values[a:b, j] = level
    return values


@pytest.fixture()
def dec() -> Dec:
    return Dec(DecisionConfig(sample_time_s=DT, thresholds=THR))


# --------------------------------------------------------------------------- pure helpers
def test_incidence_matrix_is_table_ii():
    inc = incidence_matrix(SENSORS)
    assert inc.shape == (4, 4)
    assert not inc.diagonal().any() and inc.sum() == 12


@pytest.mark.parametrize("k", range(4))
def test_each_incidence_column_maps_to_its_sensor(k):
    inc = incidence_matrix(SENSORS)
    assert consistent_sensors(inc[:, k], inc) == (k,)
    col = ck.build_memory(cached_fixture_gains(), None, False,
                          FaultDecision(SENSORS, DecisionConfig(thresholds=THR))).dec_col
    assert [int(c) for c in col] == [sum(1 << j for j in range(4) if j != i) for i in range(4)]


def test_unmatched_patterns():
    inc = incidence_matrix(SENSORS)
    assert consistent_sensors([True, False, False, False], inc) == (1, 2, 3)
    assert consistent_sensors([False] * 4, inc) == ()


def test_states_are_the_schema_strings():
    schema = pytest.importorskip("companion.schema")
    assert set(STATES) == set(schema.STATES)


def test_filter_median_removes_single_spike():
    f = ResidualFilter(1, DT, 0.2, median_window=3)
    out = [f.update([v])[0] for v in [0.5] * 50 + [1e6] + [0.5] * 50]
    assert max(out) < 0.5 + 1e-12


def test_filter_moving_rms_of_constant():
    f = ResidualFilter(2, DT, 0.2, median_window=1)
    for _ in range(2000):
        s = f.update([2.0, float("nan")])
    assert s[0] == pytest.approx(2.0, rel=1e-6) and s[1] == 0.0


# --------------------------------------------------------------------------- the decision
@pytest.mark.parametrize("sensor", SENSORS)
def test_fault_on_each_sensor_is_isolated(dec, sensor):
    v = fault_rows(stream(6.0), 4.0, 6.0, sensor)
    out = run(dec, v)
    assert out[int(3.9 / DT)].state == NOMINAL
    last = out[-1]
    assert (last.state, last.sensor) == (ISOLATED, VERDICT[sensor])
    assert last.fired == tuple(j != SENSORS.index(sensor) for j in range(4))
    states = [d.state for d in out]
    first_alarm = next(i for i, s in enumerate(states) if s != NOMINAL)
    assert states[first_alarm] == DETECTED  # pattern not yet stable
    assert 4.0 <= last.onset_s <= out[first_alarm].t_s


def test_unmatched_pattern_is_ambiguous(dec):
    v = stream(6.0)
    v[int(4.0 / DT):, [0, 1]] = 3.0   # residuals x and y: no unit's nor group's signature
    last = run(dec, v)[-1]
    assert last.state == AMBIGUOUS and last.sensor is None
    assert last.candidates == ("z", "psi")


def test_every_residual_is_the_unmonitored_group(dec):
    v = stream(6.0)
    v[int(4.0 / DT):, :] = 3.0        # every residual: the unmonitored units' signature
    last = run(dec, v)[-1]
    assert (last.state, last.sensor) == (ISOLATED, ALL_FIRE)


def test_subset_pattern_is_ambiguous_with_candidates(dec):
    v = stream(6.0)
    v[int(4.0 / DT):, 0] = 3.0        # only residual 0
    last = run(dec, v)[-1]
    assert last.state == AMBIGUOUS
    assert last.candidates == ("y", "z", "psi")


def test_fault_that_ends_clears_after_hysteresis(dec):
    cfg = dec.config
    v = fault_rows(stream(12.0), 4.0, 6.0, "y")
    out = run(dec, v)
    at = {round(d.t_s, 3): d for d in out}
    assert at[5.9].state == ISOLATED and at[5.9].sensor == "y"
    # still held for clear_time_s after the residuals fell (plus the filter's decay)
    assert at[round(6.0 + 0.9 * cfg.clear_time_s, 3)].state == ISOLATED
    assert out[-1].state == NOMINAL and out[-1].onset_s is None
    cleared = next(d.t_s for d in out if d.t_s > 6.0 and d.state == NOMINAL)
    assert 6.0 + cfg.clear_time_s <= cleared <= 6.0 + cfg.clear_time_s + 1.0
    # isolated stays isolated while the residuals clear one by one (subset of its column)
    assert all(d.state == ISOLATED for d in out if 4.6 < d.t_s < cleared)


def test_fading_episode_is_not_reisolated(dec):
    """All residuals fire (the unmonitored group); residual 1 clears first, so the fading
    pattern equals column 'y' for a while: that must not turn into an isolation of y."""
    v = stream(12.0)
    v[int(4.0 / DT):int(6.0 / DT), :] = 3.0
    v[int(6.0 / DT):int(7.5 / DT), [0, 2, 3]] = 3.0
    out = run(dec, v)
    assert any(d.sensor == ALL_FIRE for d in out)
    assert not any(d.sensor == "y" for d in out)
    assert out[-1].state == NOMINAL


def test_fading_ambiguous_episode_is_not_reisolated(dec):
    """Residuals x, y fire (ambiguous); residual 1 clears first, so the fading pattern is
    residual x alone: still the ambiguous episode, never an isolation."""
    v = stream(12.0)
    v[int(4.0 / DT):int(6.0 / DT), [0, 1]] = 3.0
    v[int(6.0 / DT):int(7.5 / DT), [0]] = 3.0
    out = run(dec, v)
    assert any(d.state == AMBIGUOUS for d in out)
    assert not any(d.state == ISOLATED for d in out)
    assert out[-1].state == NOMINAL


def test_single_sample_spike_does_not_alarm(dec):
    v = stream(6.0)
    v[int(4.0 / DT), :] = 1e6
    assert all(d.state == NOMINAL and not any(d.fired) for d in run(dec, v))


def test_persistence_counts_samples():
    cfg = DecisionConfig(sample_time_s=DT, thresholds=THR, tau_s=1e-6, median_window=1,
                         persistence_samples=10, t_conv_s=0.0)
    for n, fires in ((9, False), (10, True)):
        d = Dec(cfg)
        v = stream(1.0)
        v[100:100 + n, :3] = 2.0
        assert any(x.fired[0] for x in run(d, v)) is fires


def test_no_decision_in_convergence_window(dec):
    v = stream(6.0)
    v[: int(2.9 / DT), :] = 50.0          # the initial-error transient
    out = run(dec, v)
    assert all(d.state == NOMINAL for d in out)


def test_filters_restart_from_zero_at_the_end_of_the_convergence_window():
    """At the window's end the moving RMS restarts from zero, not from the last sample: a
    level of 1.2 x threshold in the samples around the restart (what a still-settling
    residual leaves) does not fire; a level of 3 x threshold that stays fires after the
    RMS has risen past the threshold (6 samples, tau = 0.2 s: 9 (1 - 0.98^n) > 1) and the
    10 samples of persistence."""
    cfg = DecisionConfig(sample_time_s=DT, thresholds=THR, t_conv_s=1.0)
    k0 = int(round(1.0 / DT))                  # first sample with t - t0 >= t_conv
    v = stream(3.0)
    v[k0 - 3:k0 + 2, :3] = 1.2
    out = run(Dec(cfg), v)
    assert out[k0].statistics[0] == 0.0        # restarted from zero, median ring kept
    assert all(d.state == NOMINAL for d in out)
    v = stream(3.0)
    v[k0 - 3:, :3] = 3.0                       # a fault present at the window's end
    out = run(Dec(cfg), v)
    first = next(i for i, d in enumerate(out) if d.state != NOMINAL)
    assert first - k0 == 6 + 9
    assert out[first].fired == (True, True, True, False)


def test_latch_keeps_the_verdict():
    d = Dec(DecisionConfig(sample_time_s=DT, thresholds=THR, latch=True))
    v = fault_rows(stream(10.0), 4.0, 5.0, "z")
    last = run(d, v)[-1]
    assert (last.state, last.sensor) == (ISOLATED, VERDICT["z"])


# Binary-exact sample times (2^-8 s) so that "1 s below the lower threshold" is exactly
# 256 samples; a filter with no memory (tau ~ 0, no median), no convergence window.
EXACT = 2.0 ** -8


def _exact_decision(**kw) -> Dec:
    return Dec(DecisionConfig(sample_time_s=EXACT, thresholds=THR, tau_s=1e-9,
                              median_window=1, t_conv_s=0.0, **kw))


def test_scripted_stream_fires_isolates_and_clears_at_exact_ticks():
    """y fault (residuals x, z, psi at 2.0) on samples [100, 300), 0.3 elsewhere:
    fired at 109 (10th sample above), detected there, isolated y at 133 (the pattern stable
    for 25 samples), cleared at 556 (256 samples = 1 s below the lower threshold 0.5),
    onset back-tracked to sample 100."""
    d = _exact_decision()
    v = np.full((700, 4), 0.3)
    v[100:300, [0, 2, 3]] = 2.0
    out = run(d, v, dt=EXACT)
    states = [o.state for o in out]
    assert set(states[:109]) == {NOMINAL}
    assert states[109:133] == [DETECTED] * 24
    assert set(states[133:556]) == {ISOLATED} and {o.sensor for o in out[133:556]} == {"y"}
    assert set(states[556:]) == {NOMINAL}
    assert out[109].onset_s == 100 * EXACT and out[555].onset_s == 100 * EXACT
    assert out[556].onset_s is None and out[555].fired == (True, False, True, True)


def test_scripted_ambiguous_episode_then_nominal():
    d = _exact_decision()
    v = np.full((700, 4), 0.3)
    v[100:300, [0, 1]] = 2.0                  # residuals x, y: no unit's or group's column
    out = run(d, v, dt=EXACT)
    states = [o.state for o in out]
    assert states[109:133] == [DETECTED] * 24 and set(states[133:556]) == {AMBIGUOUS}
    assert {o.sensor for o in out[133:556]} == {None} and set(states[556:]) == {NOMINAL}


def test_scripted_overrides_sensor_invalid_and_link_lost():
    """sensor-invalid wins over the residual verdict and link-lost over both; the residual
    logic runs underneath (the isolation is back when the overrides end)."""
    d = _exact_decision()
    out = []
    for k in range(400):
        v = np.full(4, 0.3)
        if k >= 100:
            v[[0, 2, 3]] = 2.0                # y fault from 100 on
        invalid = ("baro",) if 140 <= k < 160 else (("mag", "baro") if 160 <= k < 170 else ())
        d.mem.ints[ck.I_LINK_LOST] = 1 if 150 <= k < 155 else 0
        out.append(d.update(k * EXACT, v, invalid=invalid))
    assert (out[139].state, out[139].sensor) == (ISOLATED, "y")
    assert (out[140].state, out[140].sensor) == (SENSOR_INVALID, "baro")
    assert (out[150].state, out[150].sensor) == (LINK_LOST, None)
    assert (out[155].state, out[155].sensor) == (SENSOR_INVALID, "baro")
    assert (out[165].state, out[165].sensor) == (SENSOR_INVALID, "baro")   # first marked
    assert (out[170].state, out[170].sensor) == (ISOLATED, "y")
    assert (out[399].state, out[399].sensor) == (ISOLATED, "y")


def test_newly_invalid_sensors_are_marked_in_code_order():
    d = _exact_decision()
    both = tuple(s for s in ck.SENSOR_CODES if s in ("mag", "baro"))
    o = d.update(0.0, np.full(4, 0.3), invalid=both[::-1])
    assert (o.state, o.sensor) == (SENSOR_INVALID, both[0])


def test_config_validation():
    with pytest.raises(ValueError):
        FaultDecision(SENSORS, DecisionConfig())          # thresholds missing
    with pytest.raises(ValueError):
        FaultDecision(SENSORS, DecisionConfig(thresholds=(1.0, 1.0)))
    with pytest.raises(ValueError):
        DecisionConfig(median_window=2)


# --------------------------------------------------------------------------- thresholds
def test_calibration_is_deterministic_and_positive(fixture_gains):
    a = calibrate_thresholds(fixture_gains, seconds=8.0, seed=4)
    b = calibrate_thresholds(fixture_gains, seconds=8.0, seed=4)
    assert a == b and len(a) == len(fixture_gains.monitored_sensors)
    assert all(t > 0 and np.isfinite(t) for t in a)
    # margin scales the rule linearly
    c = calibrate_thresholds(fixture_gains, seconds=8.0, seed=4, config=DecisionConfig(margin=1.5))
    assert np.allclose(np.array(a) / np.array(c), 2.0)


def test_calibrated_thresholds_no_false_alarm_on_fresh_noise(fixture_gains):
    """Fault-free linear run with another seed: nothing fires after the convergence window."""
    from companion.decision import _fault_free_statistics

    dec = decision_from_gains(fixture_gains, seconds=20.0, seed=1)
    s = _fault_free_statistics(fixture_gains, 20.0, np.random.default_rng(99), dec.config,
                               np.array([c["noise_std"] for c in fixture_gains.channels]),
                               0.0, 0.3, "peak")
    assert (s.max(axis=0) < 0.5 * np.array(dec.thresholds)).all()


# --------------------------------------------------------------------------- moving mean
def _white(seconds: float, seed: int, n_y: int = N_Y) -> np.ndarray:
    """(steps, 4, n_y) unit white noise: the weighted residual vectors of a healthy bank."""
    rng = np.random.default_rng(seed)
    return rng.standard_normal((int(round(seconds / DT)), len(SENSORS), n_y))


def _norms(vectors: np.ndarray) -> np.ndarray:
    return np.abs(vectors).max(axis=2)                     # the bank's "peak" residual norm


def _mean_decision(n_y: int = N_Y) -> Dec:
    """Statistic "max" on synthetic white residual vectors, thresholds by the module's rule
    (3 x P99.9 of each statistic on a noise-only run), channel weights 1."""
    cal = _white(40.0, seed=0, n_y=n_y)
    warm = int(2.0 / DT)
    rms = ResidualFilter(4, DT, 0.2)
    mean = MeanFilter(np.ones((4, n_y)), DT, 0.2)
    s_r = np.array([rms.update(v) for v in _norms(cal)])[warm:]
    s_m = np.array([mean.update(v).copy() for v in cal])[warm:]
    cfg = DecisionConfig(sample_time_s=DT,
                         thresholds=tuple(3.0 * np.percentile(s_r, 99.9, axis=0)),
                         mean_weights=tuple((1.0,) * n_y for _ in SENSORS),
                         mean_thresholds=tuple(3.0 * np.percentile(s_m, 99.9, axis=0)))
    return Dec(cfg)


def _run_vectors(dec: Dec, vectors: np.ndarray):
    norms = _norms(vectors)
    return [dec.update(k * DT, norms[k], vectors[k]) for k in range(len(vectors))]


def test_mean_filter_constant_median_and_nonfinite():
    f = MeanFilter(np.array([[1.0, 1.0], [0.0, 2.0]]), DT, 0.2)
    for _ in range(2000):
        s = f.update(np.array([[-0.7, 0.2], [5.0, float("nan")]]))
    np.testing.assert_allclose(f.mean, [[-0.7, 0.2], [5.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(s, [0.7, 0.0], atol=1e-6)       # weight 0 drops channel 0
    g = MeanFilter(np.ones((1, 1)), DT, 0.2)
    out = [g.update(np.array([[v]]))[0] for v in [0.5] * 50 + [1e6] + [0.5] * 50]
    assert max(out) < 0.5 + 1e-12                              # a single spike is removed
    g.restart()
    assert g.statistic[0] == 0.0


@pytest.mark.parametrize("k_sigma", [2.0, 3.0])
def test_mean_statistic_detects_a_small_bias_that_rms_misses(k_sigma):
    """A bias of k sigma in one channel of every residual but the faulty sensor's: below the
    moving RMS's threshold (about 5 sigma here: the noise, not the bias, sets it), isolated
    by the moving mean (its threshold is about 1.2 sigma: tau = 0.2 s averages 100 samples)."""
    dec = _mean_decision()
    v = _white(8.0, seed=5)
    k = SENSORS.index("z")
    v[int(4.0 / DT):, [j for j in range(4) if j != k], 2] += k_sigma
    out = _run_vectors(dec, v)
    assert all(d.state == NOMINAL for d in out if d.t_s < 4.0)
    last = out[-1]
    assert (last.state, last.sensor) == (ISOLATED, VERDICT["z"])
    first = next(d.t_s for d in out if d.state != NOMINAL)
    assert first - 4.0 < (0.3 if k_sigma >= 3.0 else 0.6)
    # the moving RMS alone stays below its threshold
    rms = ResidualFilter(4, DT, 0.2)
    s = np.array([rms.update(n) for n in _norms(v)])
    assert (s[int(4.0 / DT):].max(axis=0) < np.array(dec.thresholds)).all()


def test_mean_statistic_noise_alone_does_not_alarm():
    dec = _mean_decision()
    out = _run_vectors(dec, _white(30.0, seed=11))
    assert all(d.state == NOMINAL and not any(d.fired) for d in out)
    stats = np.array([d.statistics for d in out if d.t_s > 4.0])
    assert (stats.max(axis=0) < 0.6 * np.array(dec.thresholds)).all()


def test_mean_statistic_single_spike_does_not_alarm():
    dec = _mean_decision()
    v = _white(6.0, seed=2)
    v[int(4.0 / DT)] = 1e6
    v[int(5.0 / DT), :, 0] = -1e6
    assert all(d.state == NOMINAL and not any(d.fired) for d in _run_vectors(dec, v))


def test_mean_statistic_keeps_the_rms_sensitivity():
    """An oscillating fault (zero mean) still fires through the RMS part of "max"."""
    dec = _mean_decision()
    v = _white(8.0, seed=6)
    t = np.arange(len(v)) * DT
    osc = 8.0 * np.sin(2 * np.pi * 5.0 * t)        # 5 Hz, averages out in the moving mean
    for j in range(4):
        if j != SENSORS.index("x"):
            v[int(4.0 / DT):, j, 0] += osc[int(4.0 / DT):]
    last = _run_vectors(dec, v)[-1]
    assert (last.state, last.sensor) == (ISOLATED, "x")


def test_mean_statistic_needs_both_settings():
    dec = _mean_decision()
    assert dec.fd.uses_residual_vectors
    with pytest.raises(ValueError):
        DecisionConfig(thresholds=THR, mean_thresholds=THR)              # weights missing
    with pytest.raises(ValueError):
        DecisionConfig(statistic="mean-ish")
    rms_only = FaultDecision(SENSORS, DecisionConfig(sample_time_s=DT, thresholds=THR))
    assert not rms_only.uses_residual_vectors                # not calibrated: moving RMS only


def test_calibration_of_the_mean_statistic(fixture_gains):
    from companion.decision import calibrate, mean_channel_mask

    a = calibrate(fixture_gains, seconds=8.0, seed=4)
    b = calibrate(fixture_gains, seconds=8.0, seed=4)
    assert a == b
    # without the mean part: the moving RMS of the bank's norm over every channel
    assert calibrate(fixture_gains, seconds=8.0, seed=4, means=False).thresholds == \
        calibrate_thresholds(fixture_gains, seconds=8.0, seed=4)
    # with it: the moving RMS of the peak over the channels of x, y, z, psi
    rms_ch = np.array(a.rms_channels)
    assert ((rms_ch > 0) == mean_channel_mask(fixture_gains, ("x", "y", "z", "psi"))).all()
    w = np.array(a.mean_weights)
    mask = mean_channel_mask(fixture_gains, DecisionConfig().mean_states)
    assert ((w > 0) == mask).all()
    names = fixture_gains.channel_names
    used = {names[c] for c in np.flatnonzero(mask.any(axis=0))}
    assert used == {c["name"] for c in fixture_gains.channels if c["state"] in ("x", "y", "z")}
    for k, s in enumerate(fixture_gains.monitored_sensors):   # observer no_s ignores s
        assert not mask[k, names.index(s)]
    c = calibrate(fixture_gains, seconds=8.0, seed=4, config=DecisionConfig(margin=1.5))
    assert np.allclose(np.array(a.mean_thresholds) / np.array(c.mean_thresholds), 2.0)
    dec = decision_from_gains(fixture_gains, seconds=8.0, seed=4)
    assert dec.uses_residual_vectors and dec.config.mean_thresholds == a.mean_thresholds
    assert dec.thresholds == a.thresholds and dec.config.rms_channels == a.rms_channels
    assert not decision_from_gains(fixture_gains, DecisionConfig(statistic="rms"),
                                   seconds=8.0, seed=4).uses_residual_vectors


# --------------------------------------------------------------------------- the Core shell
def test_core_propagate_rejects_a_wrong_input_length(fixture_gains):
    """The compiled propagate reads four values without bounds checks: a du that is not
    four numbers is refused before it (not read past its end)."""
    from companion.app import Core

    g = fixture_gains
    core = Core(g, np.zeros(12), True, decision=decision_from_gains(g, seconds=8.0, seed=4))
    with pytest.raises(ValueError, match="shape"):
        core.propagate(np.arange(100.0)[:2])
    core.propagate(np.zeros(4))                              # the right shape still works
