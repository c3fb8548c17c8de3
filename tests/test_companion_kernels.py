"""companion.kernels: the compiled bank and tracker against a plain numpy reference.

The references below are the numpy formulation the kernels replaced, kept minimal: the bank
as one dense ``[xhat; r] = E v`` for the correction and a per-vertex ``M_i v`` blended with
``mu`` for the propagation (v = [z; du; y]); the tracker as ``U = u0 - K(psi) [x; xi]``,
allocation, clipping and conditional integration.  Both are driven with the same few
thousand random steps (invalid and non-finite channels, yaw crossing +-pi and unwrapped
branches, schedule on one observer, estimate shifts, saturation with and without
anti-windup, an airframe that ignores saturation) and must agree to 1e-12 (summation order
differs; nothing else may).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from _fixture_gains import any_gains, cached_fixture_gains, design_gains, fixture_gains  # noqa: F401
from companion import kernels
from companion.kernels import DEFAULT_BLEND_STEP_RAD
from companion.control import Command, Tracker
from companion.estimation import ObserverBank, output_matrix_from_gains
from design.conventions import IPSI, N_INPUT, N_STATE, STATE_INDEX, wrap_pi
from design.gains import heading_transform, observer_name
from design.lpv import scheduling_weights
from design.vehicle import allocation_matrix, load_airframe, mixer_matrix

PAPER = load_airframe("paper")
TOL = dict(rtol=1e-12, atol=1e-12)


# =========================================================================== references
class RefBank:
    """The bank's math in numpy (dense E and per-vertex M), with the same measurement hygiene."""

    def __init__(self, g, x0: np.ndarray, schedule_source: str = "own",
                 blend_step: float = 0.0) -> None:
        self.g = g
        self.blend_step = blend_step
        self.names = [o.name for o in g.observers]
        n, ny, h = len(g.observers), len(g.channels), len(g.vertices_rad)
        self.n, self.ny, self.h, self.nz = n, ny, h, n * N_STATE
        col = {c: k for k, c in enumerate(g.channel_names)}
        self.C = output_matrix_from_gains(g)
        self.uses = np.zeros((n, ny), bool)
        T2 = np.zeros((n, N_STATE, ny))
        W = np.zeros((n, ny, ny))
        iy = self.nz + N_INPUT
        self.E = np.zeros((self.nz + n * ny, iy + ny))
        self.M = np.zeros((h, self.nz, iy + ny))
        for j, o in enumerate(g.observers):
            idx = [col[c] for c in o.channels]
            self.uses[j, idx] = True
            T2[j][:, idx] = o.T2
            W[j][np.ix_(idx, idx)] = o.W
            zs = slice(j * N_STATE, (j + 1) * N_STATE)
            rs = slice(self.nz + j * ny, self.nz + (j + 1) * ny)
            self.E[zs, zs] = np.eye(N_STATE)
            self.E[zs, iy:] = T2[j]
            self.E[rs, zs] = -W[j] @ self.C
            self.E[rs, iy:] = W[j] @ (np.eye(ny) - self.C @ T2[j])
            self.M[:, zs, zs] = o.Phi
            self.M[:, zs, self.nz:iy] = o.Gamma_u
            self.M[:, zs, iy + np.array(idx)] = o.Gamma_y
        self.T2 = T2
        self.p = self.uses.sum(axis=1)
        self.psi_ch = [k for k, c in enumerate(g.channels) if c["state"] == "psi"]
        yaw_sensors = [c["sensor"] for c in g.channels if c["state"] == "psi"]
        ref = next((observer_name(s) for s in yaw_sensors if s in g.monitored_sensors
                    and observer_name(s) in self.names), "nominal")
        self.unwrap_default = self.names.index(ref)
        self.set_schedule(schedule_source)
        self.v = np.zeros(iy + ny)
        x0 = np.asarray(x0, float)
        self.xhat = np.tile(x0, (n, 1))
        self.y = self.C @ x0
        self.x0 = x0
        self.started = False
        self.blend_psi = np.full(n, np.nan)
        self.mu = np.zeros((n, h))
        self.reblends = 0

    def set_schedule(self, name: str) -> None:
        self.sched = None if name == "own" else self.names.index(name)
        self.unwrap = self.unwrap_default if self.sched is None else self.sched

    def correct(self, y: np.ndarray, valid: np.ndarray) -> None:
        ok = np.isfinite(y) & valid
        if not self.started:
            y0 = np.where(ok, y, self.C @ self.x0)
            y0[self.psi_ch] = self.x0[IPSI] + wrap_pi(y0[self.psi_ch] - self.x0[IPSI])
            self.y = y0
            self.v[:self.nz] = (self.x0[None, :] - self.T2 @ y0).ravel()
            self.started = True
        yh = np.where(ok, y, self.y)
        ref = self.xhat[self.unwrap, IPSI]
        for k in self.psi_ch:
            yh[k] = ref + ((yh[k] - ref + math.pi) % (2 * math.pi) - math.pi)
        self.y, self.valid = yh, ok
        self.affected = (self.uses & ~ok).any(axis=1)
        self.v[self.nz + N_INPUT:] = yh
        out = self.E @ self.v
        self.xhat = out[:self.nz].reshape(self.n, N_STATE)
        r = out[self.nz:].reshape(self.n, self.ny)
        self.residual = r
        self.rms = np.sqrt((r * r).sum(axis=1) / self.p)
        self.peak = np.abs(r).max(axis=1)

    def propagate(self, du: np.ndarray) -> None:
        du = np.where(np.isfinite(du), du, 0.0)
        self.v[self.nz:self.nz + N_INPUT] = du
        psis = self.xhat[:, IPSI] if self.sched is None else \
            np.full(self.n, self.xhat[self.sched, IPSI])
        # the documented rule: observer j keeps its blend until its scheduling psi has moved
        # more than blend_step (wrapped) from the psi the blend was made at
        moved = np.abs(wrap_pi(psis - self.blend_psi))
        again = ~(moved <= self.blend_step)
        for j in np.flatnonzero(again):
            self.mu[j] = scheduling_weights(psis[j], self.g.vertices_rad, self.g.sigma_rad)
            self.blend_psi[j] = psis[j]
        self.reblends += int(again.sum())
        per_vertex = (self.M @ self.v).reshape(self.h, self.n, N_STATE)   # M_i v
        self.v[:self.nz] = np.einsum("ji,ijs->js", self.mu, per_vertex).ravel()

    def shift(self, j: int, d: np.ndarray) -> None:
        self.v[j * N_STATE:(j + 1) * N_STATE] += d
        self.xhat[j] = self.xhat[j] + d


class RefTracker:
    """U = u0 - K(psi)[x; xi], allocation, clipping, conditional integration (numpy)."""

    def __init__(self, g, af, anti_windup: bool = True) -> None:
        tr = g.tracker
        self.g, self.tr, self.af, self.aw = g, tr, af, anti_windup
        self.u0 = np.asarray(g.trim_input, float)
        self.tracked = [STATE_INDEX[s] for s in tr.tracked_states]
        self.psi_pos = list(tr.tracked_states).index("psi")
        self.alloc, self.mixer = allocation_matrix(af), mixer_matrix(af)
        self.xi = np.zeros(len(self.tracked))
        self.frozen = 0

    def gain(self, psi: float) -> np.ndarray:
        if self.tr.formulation == "paper-lpv":
            mu = scheduling_weights(psi, self.tr.vertices_rad, self.tr.sigma_rad)
            return np.tensordot(mu, self.tr.K, axes=1)
        return self.tr.K[0] @ heading_transform(psi)

    def step(self, x: np.ndarray, ref: np.ndarray):
        if not (np.isfinite(x).all() and np.isfinite(ref).all()):
            return None
        K = self.gain(x[IPSI])
        U_dem = self.u0 - K @ np.concatenate([x, self.xi])
        F = self.alloc @ U_dem
        af = self.af
        sat = (not af.ignore_saturation) and bool(
            (F > af.thrust_max_per_motor_N).any() or (F < af.thrust_min_per_motor_N).any())
        Fa = np.clip(F, af.thrust_min_per_motor_N, af.thrust_max_per_motor_N) if sat else F
        U = self.mixer @ Fa if sat else U_dem
        e = ref - x[self.tracked]
        e[self.psi_pos] = wrap_pi(e[self.psi_pos])
        dxi = self.g.sample_time_s * e
        if sat and self.aw:
            contrib = (self.alloc @ -K[:, N_STATE:]) * dxi[None, :]
            hi = (F > af.thrust_max_per_motor_N)[:, None]
            lo = (F < af.thrust_min_per_motor_N)[:, None]
            freeze = (((contrib > 0) & hi) | ((contrib < 0) & lo)).any(axis=0)
            self.frozen += int(freeze.sum())
            dxi[freeze] = 0.0
        self.xi = self.xi + dxi
        return U, Fa / af.thrust_max_per_motor_N, sat, U_dem, Fa


# =========================================================================== the bank
def _noise(g) -> np.ndarray:
    return np.array([c["noise_std"] for c in g.channels])


@pytest.mark.parametrize("blend_step", [0.0, DEFAULT_BLEND_STEP_RAD])
@pytest.mark.parametrize("schedule", ["own", "nominal", "no_psi"])
def test_bank_matches_numpy_reference(any_gains, schedule, blend_step):
    g = any_gains
    rng = np.random.default_rng(11)
    x0 = np.array([0.2, 0.5, 0.0, 2.9, 0, 0, 0, 0, 0, 0, 0, 0], float)
    bank = ObserverBank(g, x0, schedule_source=schedule, blend_step_rad=blend_step)
    ref = RefBank(g, x0, schedule, blend_step)
    C, noise = ref.C, _noise(g)
    w_max = max(np.abs(o.W).max() for o in g.observers)
    n_steps = 3000
    # yaw sweeps through +-pi several times (and the estimate's branch with it)
    psi_true = 2.9 + np.cumsum(rng.normal(0.004, 0.01, n_steps))
    nonfinite = held = 0
    for k in range(n_steps):
        x = x0.copy()
        x[IPSI] = psi_true[k]
        x[:3] += 0.3 * np.sin(0.01 * k + np.arange(3))
        y = C @ x + noise * rng.standard_normal(len(noise))
        y[ref.psi_ch] = wrap_pi(y[ref.psi_ch])
        valid = rng.random(len(y)) > 0.05
        if rng.random() < 0.02:
            y[rng.integers(len(y))] = rng.choice([np.nan, np.inf, -np.inf])
            nonfinite += 1
        held += int(not valid.all())
        if k == 1500 and schedule != "own":
            bank.schedule_source = "own"
            ref.set_schedule("own")
        bank.correct(y, valid)
        ref.correct(y, valid)
        np.testing.assert_allclose(bank.xhat, ref.xhat, **TOL)
        # The reference's r = -W C z + W (I - C T2) y cancels terms of size |W| |y| (the
        # unwrapped yaw grows to ~15 rad here); the kernel forms the innovation first.  So
        # the residuals agree to rounding on that scale, not on |r|'s.
        r_tol = 100 * np.finfo(float).eps * w_max * max(1.0, np.abs(ref.y).max())
        np.testing.assert_allclose(bank.residual, ref.residual, rtol=1e-12, atol=r_tol)
        np.testing.assert_allclose(bank.residual_rms, ref.rms, rtol=1e-12, atol=r_tol)
        np.testing.assert_allclose(bank.residual_peak, ref.peak, rtol=1e-12, atol=r_tol)
        assert bank.residual_norm is bank.residual_peak
        np.testing.assert_array_equal(bank.valid, ref.valid)
        np.testing.assert_array_equal(bank.affected, ref.affected)
        np.testing.assert_allclose(bank.y_used, ref.y, **TOL)
        if k % 700 == 350:              # a re-anchoring shift between correct and propagate
            d = np.zeros(N_STATE)
            d[:2] = rng.normal(0.0, 0.1, 2)
            bank.shift_estimate("no_x", d)
            ref.shift(bank.index("no_x"), d)
        du = rng.normal(0.0, 0.5, N_INPUT)
        if rng.random() < 0.01:
            du[rng.integers(N_INPUT)] = np.nan
        bank.propagate(du)
        ref.propagate(du)
        # mu is the weight function of the bank's own psi estimates (to 1e-14), and it is
        # the reference's to what the psi estimates' agreement allows: they agree to
        # TOL (1e-12 of |psi| <= ~20 rad) and |d mu / d psi| <= 2 pi / sigma^2 (about 10
        # for sigma = pi / 4), so 1e-9
        # (before this propagate's correct: propagate schedules on the corrected estimate)
        psis = bank.xhat[:, IPSI] if ref.sched is None else \
            np.full(ref.n, bank.xhat[ref.sched, IPSI])
        # every blend is within the step of the psi it serves, and mu is mu(blend_psi)
        assert (np.abs(wrap_pi(psis - bank.blend_psi)) <= blend_step).all()
        own = np.array([scheduling_weights(p, g.vertices_rad, g.sigma_rad)
                        for p in bank.blend_psi])
        np.testing.assert_allclose(bank.mu, own, rtol=0, atol=1e-14)
        np.testing.assert_allclose(bank.mu, ref.mu, rtol=0, atol=1e-9)
        z = bank.z
        assert np.isfinite(z).all()
        np.testing.assert_allclose(z, ref.v[:ref.nz].reshape(ref.n, N_STATE), **TOL)
    assert nonfinite > 20 and held > 1000
    assert abs(psi_true[-1] - psi_true[0]) > 2 * math.pi          # crossed +-pi both ways
    # the step is what the kept blends are for: with it, far fewer re-blends than steps;
    # without it, a blend whenever psi changes (every step of this random walk)
    if blend_step > 0.0:
        assert ref.reblends < 0.5 * n_steps * ref.n
    else:
        assert ref.reblends == n_steps * ref.n
    # one branch for all that measure psi (a group's safe observer no_psi|mag dead-reckons
    # it from this test's random inputs)
    meas = [j for j, o in enumerate(g.observers) if "psi" not in o.dead_reckoned_states]
    assert np.ptp(bank.xhat[meas, IPSI]) < 0.5


def test_bank_rms_kind_and_reset_match(fixture_gains):
    g = fixture_gains
    bank = ObserverBank(g, None, residual_kind="rms")
    x = np.array([0.0, 0.0, 1.0, -3.1, 0, 0, 0, 0, 0, 0, 0, 0])
    rng = np.random.default_rng(3)
    for _ in range(2):
        y = output_matrix_from_gains(g) @ x + _noise(g) * rng.standard_normal(14)
        bank.correct(y)
        ref = RefBank(g, bank.xhat[0].copy())
        ref.correct(y, np.ones(14, bool))
        np.testing.assert_allclose(bank.xhat, ref.xhat, **TOL)
        assert bank.residual_norm is bank.residual_rms
        np.testing.assert_allclose(bank.residual_norm, ref.rms, **TOL)
        bank.reset(None)


def test_bank_published_arrays_are_fresh(fixture_gains):
    """Callers keep last step's arrays (companion.app's StepResult): never overwritten."""
    g = fixture_gains
    bank = ObserverBank(g, np.zeros(12))
    y = output_matrix_from_gains(g) @ np.zeros(12)
    bank.correct(y)
    bank.propagate(np.zeros(4))
    kept = {a: getattr(bank, a) for a in ("xhat", "residual", "residual_norm", "residual_rms",
                                          "residual_peak", "mu")}
    copies = {a: v.copy() for a, v in kept.items()}
    valid = np.ones(14, bool)
    valid[0] = False
    bank.correct(y + 0.3, valid)
    bank.propagate(np.ones(4))
    for a, v in kept.items():
        assert getattr(bank, a) is not v
        np.testing.assert_array_equal(v, copies[a])
    assert bank.affected[0] and not bank.valid[0]
    bank.correct(y)
    assert bank.valid.all() and not bank.affected.any()
    with pytest.raises(ValueError):           # shared all-valid constant: read-only
        bank.valid[0] = False


def test_bank_rejects_wrong_shapes(fixture_gains):
    bank = ObserverBank(fixture_gains, np.zeros(12))
    with pytest.raises(ValueError):
        bank.correct(np.zeros(13))
    with pytest.raises(ValueError):
        bank.correct(np.zeros(14), np.ones(3, bool))
    bank.correct(np.zeros(14))
    with pytest.raises(ValueError):
        bank.propagate(np.zeros(5))
    bank.correct(np.zeros(14, dtype=np.float32), [True] * 14)    # converted, not rejected


def test_bank_and_tracker_accept_any_array_form(fixture_gains):
    """The kernels are called without the dispatcher's type checks: the wrappers must
    convert lists, other dtypes and accept strided views with the same result."""
    g = fixture_gains
    rng = np.random.default_rng(4)
    y = output_matrix_from_gains(g) @ np.zeros(12) + _noise(g) * rng.standard_normal(14)
    valid = np.ones(14, bool)
    valid[5] = False
    a, b = ObserverBank(g, np.zeros(12)), ObserverBank(g, np.zeros(12))
    strided = np.zeros(28)
    strided[::2] = y
    for _ in range(3):
        a.correct(y, valid)
        b.correct(strided[::2], valid.astype(np.int8))          # strided view, int mask
        np.testing.assert_array_equal(a.xhat, b.xhat)
        np.testing.assert_array_equal(a.residual, b.residual)
        a.propagate(np.ones(4))
        b.propagate([1, 1, 1, 1])                                # list of ints
        np.testing.assert_array_equal(a.z, b.z)
    t1, t2 = Tracker(g, PAPER), Tracker(g, PAPER)
    x = rng.normal(0.0, 0.2, 12).astype(np.float32).astype(float)   # exact in float32
    c1 = t1.step(x, np.array([0.5, 0.0, 1.0, 0.2]))
    c2 = t2.step(x.astype(np.float32), [0.5, 0.0, 1.0, 0.2])       # float32, list
    np.testing.assert_array_equal(c1.U, c2.U)
    xs = np.zeros(24)
    xs[::2] = x
    c3 = Tracker(g, PAPER).step(xs[::2], (0.5, 0.0, 1.0, 0.2))   # strided, tuple
    np.testing.assert_array_equal(c1.U, c3.U)


def test_fresh_outputs_are_distinct_views_of_one_row():
    rows = kernels.fresh_outputs(((2, 3), (4,), (1,)), n=5)
    assert len(rows) == 5
    seen = []
    for row, a, b, c in rows:
        assert row.shape == (11,) and a.shape == (2, 3) and b.shape == (4,) and c.shape == (1,)
        assert all(v.flags.c_contiguous for v in (row, a, b, c))
        row[:] = np.arange(11.0)
        np.testing.assert_array_equal(a.ravel(), np.arange(6.0))
        np.testing.assert_array_equal(b, np.arange(6.0, 10.0))
        assert c[0] == 10.0
        assert not any(np.shares_memory(row, r) for r in seen)
        seen.append(row)


# =========================================================================== the tracker
def _tracker_cases():
    small = dataclasses.replace(load_airframe("small_quad"), thrust_max_per_motor_N=2.1)
    return [
        pytest.param("paper", "heading-frame", None, True, id="paper-ignores-saturation"),
        pytest.param("paper", "paper-lpv", None, True, id="paper-lpv"),
        pytest.param("small_quad", "heading-frame", small, True, id="small-quad-anti-windup"),
        pytest.param("small_quad", "heading-frame", small, False, id="small-quad-no-anti-windup"),
    ]


@pytest.mark.parametrize("airframe, formulation, af, aw", _tracker_cases())
def test_tracker_matches_numpy_reference(airframe, formulation, af, aw):
    g = cached_fixture_gains(airframe, formulation, 10.0 if airframe == "small_quad" else 1.0)
    af = af if af is not None else load_airframe(airframe)
    trk = Tracker(g, af, anti_windup=aw)
    ref = RefTracker(g, af, anti_windup=aw)
    rng = np.random.default_rng(5)
    x0 = np.zeros(12)
    trk.reset(x0)
    ref.xi = trk.xi.copy()
    n_sat = n_bad = 0
    prev = None
    for k in range(3000):
        x = x0 + rng.normal(0.0, 0.3, 12)
        x[IPSI] = rng.uniform(-math.pi - 0.2, math.pi + 0.2) + 2 * math.pi * rng.integers(-2, 3)
        r = np.array([rng.normal(0, 1), rng.normal(0, 1), rng.normal(0, 2),
                      rng.uniform(-math.pi, math.pi) + 2 * math.pi * rng.integers(-1, 2)])
        if rng.random() < 0.01:
            (x if rng.random() < 0.5 else r)[rng.integers(4)] = rng.choice([np.nan, np.inf])
        xi_before = trk.xi.copy()
        cmd = trk.step(x, r)
        want = ref.step(x, r)
        if want is None:                            # non-finite: hold, integrator untouched
            n_bad += 1
            assert cmd is (prev if prev is not None else cmd)
            np.testing.assert_array_equal(trk.xi, xi_before)
            continue
        U, m, sat, U_dem, F = want
        assert isinstance(cmd, Command) and cmd.saturated is sat
        np.testing.assert_allclose(cmd.U_demand, U_dem, **TOL)
        np.testing.assert_allclose(cmd.U, U, **TOL)
        np.testing.assert_allclose(cmd.thrust_N, F, **TOL)
        np.testing.assert_allclose(cmd.motor_normalised, m, **TOL)
        np.testing.assert_allclose(trk.xi, ref.xi, **TOL)
        assert np.isfinite(trk.xi).all()
        n_sat += sat
        prev = cmd
    assert n_bad > 10
    if af.ignore_saturation:
        assert n_sat == 0
    else:
        assert n_sat > 300
        assert (ref.frozen > 50) if aw else (ref.frozen == 0)


@pytest.mark.parametrize("formulation", ["heading-frame", "paper-lpv"])
def test_tracker_gain_matches_reference(formulation):
    g = cached_fixture_gains("paper", formulation)
    trk = Tracker(g, PAPER)
    ref = RefTracker(g, PAPER)
    for psi in np.linspace(-12.0, 12.0, 97):
        np.testing.assert_allclose(trk.gain(psi), ref.gain(psi), **TOL)


def test_tracker_command_arrays_fresh_and_xi_assignable(fixture_gains):
    trk = Tracker(fixture_gains, PAPER)
    trk.reset(np.zeros(12))
    a = trk.step(np.zeros(12), np.array([1.0, 0.0, 0.0, 0.0]))
    kept = [a.U.copy(), a.motor_normalised.copy(), a.thrust_N.copy(), a.U_demand.copy()]
    xi_a = trk.xi
    xi_a_copy = xi_a.copy()
    b = trk.step(np.zeros(12), np.array([2.0, 0.0, 0.0, 0.0]))
    for old, arr in zip(kept, (a.U, a.motor_normalised, a.thrust_N, a.U_demand)):
        np.testing.assert_array_equal(arr, old)
    assert b.U is not a.U and trk.xi is not xi_a
    np.testing.assert_array_equal(xi_a, xi_a_copy)
    with pytest.raises(dataclasses.FrozenInstanceError):
        b.U = np.zeros(4)
    assert a == a and repr(b).startswith("Command(")
    trk.xi = [0.0, 0.0, 5.0, 0.0]                  # an assigned integrator is used
    ref = RefTracker(fixture_gains, PAPER)
    ref.xi = np.array([0.0, 0.0, 5.0, 0.0])
    c = trk.step(np.zeros(12), np.zeros(4))
    np.testing.assert_allclose(c.U_demand, ref.step(np.zeros(12), np.zeros(4))[3], **TOL)
    with pytest.raises(ValueError):
        trk.step(np.zeros(11), np.zeros(4))


def test_tracker_flags_assignable_after_construction():
    g = cached_fixture_gains("small_quad", "heading-frame", 10.0)
    af = dataclasses.replace(load_airframe("small_quad"), thrust_max_per_motor_N=2.1)
    trk = Tracker(g, af)
    assert trk.clip and trk.anti_windup
    x = np.zeros(12)
    r = np.array([0.0, 0.0, 4.0, 0.0])                    # a climb the motors cannot give
    trk.anti_windup = False
    ref = RefTracker(g, af, anti_windup=False)
    for _ in range(20):
        cmd = trk.step(x, r)
        ref.step(x, r)
        np.testing.assert_allclose(trk.xi, ref.xi, **TOL)
    assert cmd.saturated and ref.frozen == 0
    trk.clip = False                                      # demand passed through unclipped
    cmd = trk.step(x, r)
    assert not cmd.saturated and not trk.clip
    np.testing.assert_array_equal(cmd.U, cmd.U_demand)
    assert cmd.thrust_N.max() > af.thrust_max_per_motor_N


# =========================================================================== small products
def _ref_desaturate(U, alloc, f_max):
    """The wire clamp in numpy (the formulation companion.app.desaturate had)."""
    U = np.where(np.isfinite(U), U, 0.0)
    F = alloc @ U
    if F.min() >= 0.0 and F.max() <= f_max:
        return F

    def max_step(F0, g):
        s = 1.0
        for f, d in zip(F0, g):
            if d > 0.0 and f + d > f_max:
                s = min(s, (f_max - f) / d)
            elif d < 0.0 and f + d < 0.0:
                s = min(s, -f / d)
        return max(s, 0.0)

    u1 = float(np.clip(U[0], 0.0, 4.0 * f_max if math.isfinite(f_max) else U[0]))
    base = alloc[:, 0] * u1
    tilt = alloc[:, 1] * U[1] + alloc[:, 2] * U[2]
    s_tilt = max_step(base, tilt)
    F0 = base + s_tilt * tilt
    if s_tilt < 1.0:
        return np.clip(F0, 0.0, f_max)
    yaw = alloc[:, 3] * U[3]
    return np.clip(F0 + max_step(F0, yaw) * yaw, 0.0, f_max)


def test_matvec_and_wire_clamp_against_numpy():
    """matvec_into: numpy's product within the rounding bound of a 4-term sum; the wire
    clamp (desaturate_into) against its numpy formulation within 1e-12 relative."""
    from companion.app import desaturate

    rng = np.random.default_rng(21)
    A, M = allocation_matrix(PAPER), mixer_matrix(PAPER)
    out = np.empty(4)
    n_clamped = 0
    for _ in range(3000):
        x = rng.normal(0.0, 1.0, 4) * rng.choice([1.0, 1e-3, 1e4], 4)
        kernels.matvec_into(A, x, out)
        assert np.all(np.abs(out - A @ x) <= 6 * np.finfo(float).eps * (np.abs(A) @ np.abs(x)))
        U = np.array([rng.uniform(-5.0, 40.0), *rng.normal(0.0, 1.5, 2), rng.normal(0.0, 0.5)])
        if rng.random() < 0.02:
            U[rng.integers(4)] = np.nan
        f_max = float(rng.choice([4.0, 8.0, np.inf]))
        want = _ref_desaturate(U, A, f_max)
        F = desaturate(U, A, f_max)
        n_clamped += not np.allclose(want, A @ np.where(np.isfinite(U), U, 0.0))
        np.testing.assert_allclose(F, want, rtol=1e-12, atol=1e-12)
        assert F.min() >= 0.0 and F.max() <= f_max
        kernels.matvec_into(M, F, out)                  # what the core applies: U = M F
        np.testing.assert_allclose(out, M @ F, rtol=1e-12, atol=1e-12)
    assert n_clamped > 500


def test_bank_initialise_starts_every_observer_at_x0(fixture_gains):
    """The first set moves z so that xhat = x0 whatever y; channels not valid are held at
    C x0; the kernel is what ObserverBank.correct calls (the same numbers)."""
    g = fixture_gains
    rng = np.random.default_rng(22)
    x0 = rng.normal(0.0, 1.0, 12)
    x0[IPSI] = 3.0
    C = output_matrix_from_gains(g)
    y = C @ x0 + rng.normal(0.0, 0.5, 14)
    y[[k for k, c in enumerate(g.channels) if c["state"] == "psi"]] -= 2 * math.pi
    valid = np.ones(14, bool)
    valid[[0, 5]] = False
    bank = ObserverBank(g, x0)
    bank.correct(y, valid)
    np.testing.assert_allclose(bank.xhat, np.tile(x0, (bank.n_obs, 1)), rtol=1e-12, atol=1e-12)
    held = bank.y_used
    assert held[[0, 5]].tolist() == [x0[STATE_INDEX[g.channels[k]["state"]]] for k in (0, 5)]
    ref = RefBank(g, x0)
    ref.correct(y, valid)
    np.testing.assert_allclose(bank.z, ref.v[:ref.nz].reshape(ref.n, N_STATE), **TOL)
    # the kernel alone, on a fresh bank's memory: the same numbers as the bank (same code)
    fresh = ObserverBank(g, x0)
    xs = x0.copy()
    kernels.bank_initialise(y, valid, xs, True, fresh._fmem, fresh._imem)
    b2 = ObserverBank(g, x0)
    b2._initialise(y, valid)
    np.testing.assert_array_equal(fresh._fmem, b2._fmem)


# =========================================================================== compilation
def test_kernels_compiled_at_import_never_lazily():
    """Explicit signatures: compiled (or loaded from cache) at import, no JIT in a step."""
    for f in (kernels.bank_correct, kernels.bank_propagate, kernels.tracker_step,
              kernels.tracker_gain, kernels.weights, kernels.bank_initialise,
              kernels.tracker_reset, kernels.matvec_into, kernels.desaturate_into,
              kernels.lagged_input_into):
        assert len(f.signatures) == 1 and len(f.overloads) == 1
        assert not f._can_compile                 # a new type raises instead of compiling
        assert not f.targetoptions.get("fastmath", False)
