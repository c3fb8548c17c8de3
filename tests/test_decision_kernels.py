"""The decision filters against a dense reference, the compiled state machine's invariants.

The reference filters are the textbook definitions in Python floats (median of 3 or of a
longer window over a deque + EMA of the square, moving mean of a median of 3 with a
zero-filled start, the combine rule); the compiled statistic is compared within 1e-12
relative.  The state machine (written once, companion.core_kernels.decide) is checked by
invariants and determinism on random streams with faults, spikes, NaN/inf and huge values;
its exact fire / clear ticks by scripted streams in test_companion_core_decision.py.
"""

from __future__ import annotations

import copy
import math
import pickle
from collections import deque

import numpy as np
import pytest

from companion import core_kernels as ck
from companion.decision import DecisionConfig, FaultDecision, MeanFilter, ResidualFilter

SENSORS = ("x", "y", "z", "psi")
DT = 0.004
N_Y = 14
#: The compiled filters against the reference definitions: 1e-12 relative on the statistics.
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
        self.s2 = [0.0 for _ in self.m]          # from zero (the median's ring is kept)
        self.stat = [0.0 for _ in self.m]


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


class RefStat:
    """The decision statistic by the reference filters: moving RMS (of the restricted peak or
    of the norms), moving mean, both restarted at the end of the convergence window, then
    ``s_k = max(rms_k, mean_k x T_k / Tm_k)``."""

    def __init__(self, fd: FaultDecision) -> None:
        cfg = fd.config
        self.fd, self.cfg = fd, cfg
        self.rms = RefRMS(len(fd.sensors), fd.filter.alpha, cfg.median_window)
        self.mean = None if fd.mean_filter is None else RefMean(
            np.array(cfg.mean_weights, dtype=float), fd.mean_filter.alpha, fd.mean_filter.window)
        self.scale = ([t / m for t, m in zip(fd.thresholds, cfg.mean_thresholds)]
                      if self.mean is not None else [])
        self.t0 = None
        self.converged = False

    def update(self, t_s, norms, r) -> list[float]:
        if self.t0 is None:
            self.t0 = t_s
        if self.fd._rms_w is not None:
            self.rms.update(restricted_peak(np.asarray(r, dtype=float), self.fd._rms_w))
        else:
            self.rms.update(norms)
        if self.mean is not None:
            self.mean.update(np.asarray(r, dtype=float))
        if t_s - self.t0 >= self.cfg.t_conv_s and not self.converged:
            self.converged = True
            self.rms.restart()
            if self.mean is not None:
                self.mean.restart()
        return combine(self.rms.stat, None if self.mean is None else self.mean.stat,
                       self.scale)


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


def _memory(cfg: DecisionConfig):
    from _fixture_gains import cached_fixture_gains

    fd = FaultDecision(SENSORS, cfg)
    return fd, ck.build_memory(cached_fixture_gains(), None, False, fd)


def _close(a, b, k) -> None:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    same = (np.isnan(a) & np.isnan(b)) | (a == b) | np.isclose(a, b, rtol=REL, atol=0)
    assert same.all(), (k, a, b)


def _feed(mem, stream, events=True) -> list[tuple[int, int, int]]:
    """Codes (state, sensor, pattern) per step; overrides scripted at fixed steps."""
    out = []
    for k, (t, norms, r) in enumerate(stream):
        mask = (1 << ck.SENSOR_CODES.index("baro")) if events and 2000 <= k < 2300 else 0
        mem.ints[ck.I_LINK_LOST] = 1 if events and 2600 <= k < 2650 else 0
        st, se = ck.feed_decision(mem, t, r, norms, mask)
        out.append((st, se, int(mem.ints[ck.I_PATTERN_MASK])))
    return out


# --------------------------------------------------------------------------- tests
CASES = [("max", 0, {}), ("max", 1, {"median_window": 1}), ("max", 2, {"latch": True}),
         ("max-norms", 3, {}), ("rms", 4, {}), ("rms", 5, {"median_window": 5}),
         ("max", 6, {"clear_ratio": 1.0, "persistence_samples": 1, "stable_samples": 1})]


@pytest.mark.parametrize("kind,seed,over", CASES)
def test_decision_statistic_matches_the_reference_filters(kind, seed, over):
    """The compiled decision's statistic, step by step, within 1e-12 relative of the
    reference filters (random streams with faults, spikes, NaN/inf, huge values)."""
    rng = np.random.default_rng(seed)
    cfg = _config(rng, kind, **over)
    fd, mem = _memory(cfg)
    ref = RefStat(fd)
    for k, (t, norms, r) in enumerate(_stream(rng, 3000)):
        ck.feed_decision(mem, t, r, norms)
        _close(mem.dec_res[mem.ints[ck.I_STAT_ROW]], ref.update(t, norms, r), k)


@pytest.mark.parametrize("kind,seed,over", CASES)
def test_decision_invariants_on_random_streams(kind, seed, over):
    """Invariants of the state machine: nominal exactly when nothing is fired (without an
    override); isolated on k only on a pattern inside column k (every residual but k);
    isolated on a group only on a pattern inside the group's signature; the overrides rank
    link-lost > sensor-invalid > the residual verdict; every state but loss-of-control
    (which needs the core's estimate) is visited; the same stream on a fresh memory gives the same codes (determinism)."""
    rng = np.random.default_rng(seed)
    cfg = _config(rng, kind, **over)
    stream = _stream(rng, 6000)
    mem = _memory(cfg)[1]
    codes = _feed(ck.copy_memory(mem), stream)
    S = {n: i for i, n in enumerate(ck.STATE_CODES)}
    mon = [ck.SENSOR_CODES.index(s) for s in SENSORS]
    for k, (st, se, pat) in enumerate(codes):
        if 2600 <= k < 2650:
            assert (st, se) == (S["link-lost"], -1), k
        elif 2000 <= k < 2300:
            assert (st, se) == (S["sensor-invalid"], ck.SENSOR_CODES.index("baro")), k
        else:
            assert (st == S["nominal"]) == (pat == 0), (k, st, pat)
            if st == S["isolated"]:
                # on a pattern inside its verdict's signature (a unit's or a group's)
                rows = [v for v in range(len(mem.ver_code)) if mem.ver_code[v] == se]
                assert rows and any(pat & ~int(mem.ver_mask[v]) == 0 for v in rows), \
                    (k, se, pat)
                if se in mon:
                    assert pat & (1 << mon.index(se)) == 0, (k, se, pat)
            else:
                assert se == -1, k
    want = set(ck.STATE_CODES) - {"loss-of-control"}
    # (ambiguous is optional: most four-residual patterns are a unit's or a group's now)
    want.discard("ambiguous")
    if cfg.stable_samples == 1:
        want.discard("detected")                           # isolates at the first sample
    assert {ck.STATE_CODES[c[0]] for c in codes} >= want
    assert _feed(_memory(cfg)[1], stream) == codes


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


@pytest.mark.parametrize("clone", [copy.deepcopy, lambda d: pickle.loads(pickle.dumps(d))])
def test_copies_keep_their_state_together(clone):
    """tools/inprocess.py deep-copies a calibrated decision per run: a copy keeps its
    filters on its own state arrays (not on copies made apart) and builds the same memory."""
    cfg = _config(np.random.default_rng(8), "max")
    orig = FaultDecision(SENSORS, cfg)
    twin = clone(orig)
    assert twin.filter._res is twin._res and twin.mean_filter._chan is twin._chan
    assert twin._res is not orig._res
    np.testing.assert_array_equal(twin._res, orig._res)
    np.testing.assert_array_equal(twin._chan, orig._chan)


def test_filter_rejects_a_wrong_length():
    with pytest.raises(ValueError):
        ResidualFilter(4, DT, 0.2).update([1.0] * 5)


def test_kernels_are_compiled_at_import():
    """No lazy compile of the decision filters: one signature at import, matched by the
    strided / read-only residual views a caller may pass."""
    import companion.decision as d

    assert len(d._decision_step.signatures) == 1
    fd = FaultDecision(SENSORS, _config(np.random.default_rng(10), "max"))
    r = np.zeros((5, N_Y))
    r.setflags(write=False)
    d._decision_step(r[1:], np.zeros(4), fd._res, fd._chan, fd._alpha, fd._alpha_mean,
                     fd._window, fd._mean_window, fd._flags)
    d._decision_step(np.zeros((4, 2 * N_Y))[:, ::2], np.zeros(5)[1:], fd._res, fd._chan,
                     fd._alpha, fd._alpha_mean, fd._window, fd._mean_window, fd._flags)
    assert len(d._decision_step.signatures) == 1
