"""companion.decision's compiled kernels and short paths against a pure-Python reference.

The reference keeps the filters as they were written before the numba kernels (median of 3
or of a longer window over a deque + EMA of the square, moving mean of a median of 3 with
zero-filled start, the combine rule) and runs the full state machine
(``_step_residuals`` -> ``_evaluate_pattern`` -> ``_emit``) every step, so the decision's
short paths (settled residuals, unchanged pattern, unchanged diagnosis) are checked too.
Streams are random with faults, spikes, NaN/inf and huge values; the convergence-window
restart and ``reset()`` fall inside them.
"""

from __future__ import annotations

import copy
import math
import pickle
from collections import deque

import numpy as np
import pytest

from companion.decision import (DecisionConfig, Diagnosis, FaultDecision, MeanFilter,
                                ResidualFilter)

SENSORS = ("x", "y", "z", "psi")
DT = 0.004
N_Y = 14
#: The compiled filters against the Python reference (two implementations): 1e-12 relative
#: on the statistics; every discrete field of a diagnosis (state, sensor, onset, fired,
#: candidates, ...) exactly.  Copies of one decision (the same code) are compared exactly.
REL = 1e-12


# --------------------------------------------------------------------------- the reference
class RefRMS:
    """Running median (deque) then exponential moving RMS, per residual, in Python floats."""

    def __init__(self, n: int, alpha: float, window: int) -> None:
        self.n, self.alpha, self.window = n, alpha, window
        self.hist = [deque(maxlen=window) for _ in range(n)]
        self.s2 = [0.0] * n
        self.m = [0.0] * n
        self.stat = [0.0] * n

    def update(self, values) -> list[float]:
        for k in range(self.n):
            v = float(values[k])
            if not math.isfinite(v):
                v = 0.0
            h = self.hist[k]
            h.append(v)
            m = sorted(h)[len(h) // 2]
            self.m[k] = m
            self.s2[k] = self.s2[k] + self.alpha * (m * m - self.s2[k])
            self.stat[k] = math.sqrt(self.s2[k])
        return self.stat

    def restart(self) -> None:
        self.s2 = [m * m for m in self.m]
        self.stat = [abs(m) for m in self.m]


class RefMean:
    """Per-channel median of the last three samples (zeros before) + moving mean, in floats."""

    def __init__(self, weights: np.ndarray, alpha: float, window: int) -> None:
        self.w = weights.tolist()
        self.n, self.ny = weights.shape
        self.alpha, self.window = alpha, window
        self.ring = [[[0.0] * self.ny for _ in range(self.n)] for _ in range(3)]
        self.count = 0
        self.mean = [[0.0] * self.ny for _ in range(self.n)]
        self.stat = [0.0] * self.n

    def update(self, r: np.ndarray) -> list[float]:
        slot = self.count % 3
        self.count += 1
        for k in range(self.n):
            for c in range(self.ny):
                v = float(r[k, c])
                if not math.isfinite(v):
                    v = 0.0
                if self.window == 3:
                    self.ring[slot][k][c] = v
                    a, b, d = (self.ring[i][k][c] for i in range(3))
                    v = max(min(a, b), min(max(a, b), d))
                self.mean[k][c] = self.mean[k][c] + self.alpha * (v - self.mean[k][c])
        self._stat()
        return self.stat

    def restart(self) -> None:
        self.mean = [[0.0] * self.ny for _ in range(self.n)]
        self._stat()

    def _stat(self) -> None:
        for k in range(self.n):
            p = [abs(m) * w for m, w in zip(self.mean[k], self.w[k])]
            self.stat[k] = math.nan if any(math.isnan(x) for x in p) else max(p)


def combine(rms: list[float], mean: list[float] | None, scale: list[float]) -> list[float]:
    if mean is None:
        return list(rms)
    return [r if r >= m * c else m * c for r, m, c in zip(rms, mean, scale)]


def restricted_peak(r: np.ndarray, w: np.ndarray) -> list[float]:
    """max_c w |r| per row; NaN if any product is NaN (numpy's max), as the decision."""
    out = []
    for row, wr in zip(r.tolist(), w.tolist()):
        p = [abs(x) * y for x, y in zip(row, wr)]
        out.append(math.nan if any(math.isnan(x) for x in p) else max(p))
    return out


class RefDecision(FaultDecision):
    """FaultDecision with the reference filters and the full state machine every step."""

    def __init__(self, sensors, config: DecisionConfig) -> None:
        super().__init__(sensors, config)
        self._ref_new()

    def _ref_new(self) -> None:
        cfg = self.config
        self.ref_rms = RefRMS(len(self.sensors), self.filter.alpha, cfg.median_window)
        self.ref_mean = None if self.mean_filter is None else RefMean(
            np.array(cfg.mean_weights, dtype=float), self.mean_filter.alpha,
            self.mean_filter.window)

    def reset(self) -> None:
        super().reset()
        if hasattr(self, "ref_rms"):
            self._ref_new()

    def update(self, t_s, residual_norm_gos, residual_gos=None) -> Diagnosis:
        if self._t0 is None:
            self._t0 = t_s
        if self._rms_w is not None:
            self.ref_rms.update(restricted_peak(np.asarray(residual_gos, dtype=float),
                                                self._rms_w))
        else:
            self.ref_rms.update(residual_norm_gos)
        if self.ref_mean is not None:
            self.ref_mean.update(np.asarray(residual_gos, dtype=float))
        converged = t_s - self._t0 >= self.config.t_conv_s
        if converged and not self._converged:
            self._converged = True
            self.ref_rms.restart()
            if self.ref_mean is not None:
                self.ref_mean.restart()
        self._stats = combine(self.ref_rms.stat,
                              None if self.ref_mean is None else self.ref_mean.stat,
                              self._mean_scale)
        if converged:
            self._step_residuals(t_s, self._stats)
        self._evaluate_pattern()
        return self._emit(t_s)


# --------------------------------------------------------------------------- streams
def _config(rng: np.random.Generator, kind: str, **over) -> DecisionConfig:
    base = dict(sample_time_s=DT, thresholds=(2.0, 2.5, 1.8, 3.0), t_conv_s=0.4,
                persistence_samples=6, stable_samples=8, clear_time_s=0.3)
    if kind == "max":
        w = np.where(rng.random((4, N_Y)) < 0.6, rng.uniform(0.2, 2.0, (4, N_Y)), 0.0)
        rw = (rng.random((4, N_Y)) < 0.5).astype(float)
        base.update(mean_weights=tuple(map(tuple, w)), mean_thresholds=(1.0, 0.8, 1.2, 0.9),
                    rms_channels=tuple(map(tuple, rw)))
    elif kind == "max-norms":          # mean part on, moving RMS of the bank's norms
        w = np.where(rng.random((4, N_Y)) < 0.6, 1.0, 0.0)
        base.update(mean_weights=tuple(map(tuple, w)), mean_thresholds=(1.0, 0.8, 1.2, 0.9))
    else:
        base.update(statistic="rms")
    base.update(over)
    return DecisionConfig(**base)


def _stream(rng: np.random.Generator, steps: int) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """(t, norms, vectors) with fault episodes on random sensors, spikes, NaN/inf, huge values."""
    out = []
    level = np.ones(4)
    bias = np.zeros((4, N_Y))
    for k in range(steps):
        if k % 150 == 0:                                   # a new episode every 0.6 s
            level = np.ones(4)
            bias = np.zeros((4, N_Y))
            u = rng.random()
            if u < 0.5:                                    # sensor j: all residuals but j
                j = rng.integers(4)
                mask = np.arange(4) != j
                level[mask] = rng.uniform(1.0, 6.0)
                bias[mask, rng.integers(N_Y)] = rng.uniform(-3.0, 3.0)
            elif u < 0.7:                                  # some other pattern
                mask = rng.random(4) < 0.5
                level[mask] = rng.uniform(1.0, 6.0)
        r = rng.standard_normal((4, N_Y)) * level[:, None] * 0.5 + bias
        u = rng.random()
        if u < 0.01:
            r[rng.integers(4), rng.integers(N_Y)] = np.nan
        elif u < 0.02:
            r[rng.integers(4), rng.integers(N_Y)] = rng.choice([np.inf, -np.inf])
        elif u < 0.025:
            r[rng.integers(4)] = 1e6                       # single-sample spike
        elif u < 0.027:
            r[rng.integers(4), rng.integers(N_Y)] = 1e200  # overflows the square
        norms = np.abs(r).max(axis=1)
        if rng.random() < 0.01:
            norms[rng.integers(4)] = rng.choice([np.nan, np.inf])
        out.append((k * DT, norms, r))
    return out


def _fields(d: Diagnosis) -> tuple:
    return (d.t_s, d.state, d.sensor, d.onset_s, d.fired, d.thresholds, d.changed,
            d.candidates, d.invalid_sensors)


def _assert_same(a: Diagnosis, b: Diagnosis, k: int) -> None:
    """The same diagnosis (every discrete field exactly), statistics within REL."""
    assert _fields(a) == _fields(b), (k, a, b)
    sa, sb = np.array(a.statistics), np.array(b.statistics)
    both_nan = np.isnan(sa) & np.isnan(sb)
    assert (both_nan | (sa == sb) | np.isclose(sa, sb, rtol=REL, atol=0)).all(), (k, sa, sb)


# --------------------------------------------------------------------------- tests
@pytest.mark.parametrize("kind,seed,over", [
    ("max", 0, {}), ("max", 1, {"median_window": 1}), ("max", 2, {"latch": True}),
    ("max-norms", 3, {}), ("rms", 4, {}), ("rms", 5, {"median_window": 5}),
    ("max", 6, {"clear_ratio": 1.0, "persistence_samples": 1, "stable_samples": 1}),
])
def test_decision_matches_the_reference(kind, seed, over):
    rng = np.random.default_rng(seed)
    cfg = _config(rng, kind, **over)
    fast, ref = FaultDecision(SENSORS, cfg), RefDecision(SENSORS, cfg)
    states = set()
    for k, (t, norms, r) in enumerate(_stream(rng, 6000)):
        if k == 3500:                                      # a restart mid-stream
            fast.reset()
            ref.reset()
        if k == 2000:
            for d in (fast, ref):
                d.mark_sensor_invalid("baro")
        if k == 2300:
            for d in (fast, ref):
                d.clear_sensor_invalid()
        if k == 2600:
            for d in (fast, ref):
                d.set_link_lost(True)
        if k == 2650:
            for d in (fast, ref):
                d.set_link_lost(False)
        a, b = fast.update(t, norms, r), ref.update(t, norms, r)
        _assert_same(a, b, k)
        states.add(a.state)
    # the stream exercises the whole state machine
    want = {"nominal", "detected", "isolated", "ambiguous", "sensor-invalid", "link-lost"}
    if cfg.stable_samples == 1:
        want.discard("detected")                           # isolates at the first sample
    assert want <= states
    assert fast.refresh(99.0) == ref.refresh(99.0)


def test_filters_alone_match_the_reference():
    rng = np.random.default_rng(7)
    for window in (1, 3, 5, 7):
        f = ResidualFilter(4, DT, 0.2, window)
        g = RefRMS(4, f.alpha, window)
        for k in range(800):
            v = rng.standard_normal(4) * 3
            if k % 97 == 0:
                v[1] = np.nan
            if k == 400:
                f.restart()
                g.restart()
            if k == 600:
                f.reset()
                g = RefRMS(4, f.alpha, window)
            np.testing.assert_allclose(f.update(v), g.update(v), rtol=REL, atol=0)
    w = np.where(rng.random((3, 5)) < 0.7, rng.random((3, 5)), 0.0)
    for window in (1, 3):
        m = MeanFilter(w, DT, 0.2, window)
        h = RefMean(w, m.alpha, window)
        for k in range(800):
            r = rng.standard_normal((3, 5))
            if k % 89 == 0:
                r[0, 2] = np.inf
            if k == 500:
                m.restart()
                h.restart()
            np.testing.assert_allclose(m.update(r), h.update(r), rtol=REL, atol=0)
        np.testing.assert_allclose(m.mean, np.array(h.mean), rtol=REL, atol=0)


def test_statistic_arrays_are_live_views():
    """The filters' statistic is the same storage after every update (as the old list was)."""
    f = ResidualFilter(2, DT, 0.2)
    s = f.update([1.0, 2.0])
    f.update([3.0, 4.0])
    assert np.shares_memory(s, f.statistic) and s.tolist() == f.statistic.tolist()
    dec = FaultDecision(SENSORS, _config(np.random.default_rng(0), "max"))
    assert np.shares_memory(dec.filter.statistic, dec._res)       # one state array
    dec.update(0.0, None, np.ones((4, N_Y)))
    assert dec.filter.statistic.tolist() != [0.0] * 4


@pytest.mark.parametrize("clone", [copy.deepcopy, lambda d: pickle.loads(pickle.dumps(d))])
def test_copies_keep_their_state_together(clone):
    """tools/inprocess.py deep-copies a calibrated decision per run; a copy must run as the
    original (its filters on its own state arrays, not on copies made apart)."""
    rng = np.random.default_rng(8)
    cfg = _config(rng, "max")
    stream = _stream(rng, 3000)
    orig = FaultDecision(SENSORS, cfg)
    for t, n, r in stream[:1000]:
        orig.update(t, n, r)
    twin = clone(orig)
    ref = clone(orig)
    assert twin.filter._res is twin._res and twin.mean_filter._chan is twin._chan
    for k, (t, n, r) in enumerate(stream[1000:]):
        a, b = twin.update(t, n, r), orig.update(t, n, r)
        _assert_same(a, b, k)
    assert twin.filter.statistic.tolist() == orig.filter.statistic.tolist()
    assert ref.filter.statistic.tolist() != orig.filter.statistic.tolist()


def test_norms_may_be_omitted_with_the_restricted_peak():
    cfg = _config(np.random.default_rng(9), "max")
    dec = FaultDecision(SENSORS, cfg)
    assert not dec.uses_residual_norms and dec.uses_residual_vectors
    dec.update(0.0, None, np.zeros((4, N_Y)))
    assert FaultDecision(SENSORS, _config(np.random.default_rng(9), "rms")).uses_residual_norms
    with pytest.raises(ValueError):
        dec.update(0.004, None, np.zeros((4, N_Y - 1)))      # the kernel does not check bounds
    with pytest.raises(ValueError):
        FaultDecision(SENSORS, _config(np.random.default_rng(9), "rms")).update(0.0, [1.0] * 3)
    with pytest.raises(ValueError):
        ResidualFilter(4, DT, 0.2).update([1.0] * 5)


def test_kernels_are_compiled_at_import():
    """No lazy compile in the control loop: the decision's kernel (and the Core's motor-lag
    kernel) have their one signature at import, and the inputs the loop passes match it."""
    import companion.app as app
    import companion.decision as d

    for k in (d._decision_step, app._lagged_input):
        assert len(k.signatures) == 1, k
    dec = FaultDecision(SENSORS, _config(np.random.default_rng(10), "max"))
    r = np.zeros((5, N_Y))
    dec.update(0.0, None, r[1:])                          # a view of the bank's rows
    r.setflags(write=False)
    dec.update(0.004, None, r[1:])                        # read-only
    dec.update(0.008, None, np.zeros((4, 2 * N_Y))[:, ::2])   # strided
    rms = FaultDecision(SENSORS, _config(np.random.default_rng(10), "rms"))
    rms.update(0.0, np.zeros(5)[1:])
    rms.update(0.004, [0.5] * 4)
    assert len(d._decision_step.signatures) == 1
    out = app._lagged_input(np.zeros(4), np.ones(4), np.eye(4), np.eye(4), np.ones(4), 0.5, 0.5)
    np.testing.assert_array_equal(out, np.zeros(4))
    assert len(app._lagged_input.signatures) == 1
