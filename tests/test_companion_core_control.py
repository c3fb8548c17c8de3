"""companion.control: tracker gains and sign conventions, closed loop with the observer in the
loop on the nonlinear model, anti-windup, FTC estimate selection (bumpless switching)."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest

from _core_sim import PAPER_X0, PAPER_XHAT0, simulate, step_reference
from _fixture_gains import any_gains, cached_fixture_gains, design_gains, fixture_gains  # noqa: F401
from companion.control import EstimateSelector, Tracker, airframe_of_gains
from companion.decision import decision_from_gains
from companion.estimation import ObserverBank
from design.conventions import IPSI, IY, STATE_INDEX
from design.gains import heading_transform
from design.lpv import scheduling_weights
from design.vehicle import MOTOR_NAMES, allocation_matrix, load_airframe

PAPER = load_airframe("paper")
TRK = [STATE_INDEX[s] for s in ("x", "y", "z", "psi")]


# --------------------------------------------------------------------------- gains, signs
@pytest.mark.parametrize("psi", [-7.0, -2.0, 0.0, 0.7, 3.1, 10.0])
def test_heading_frame_gain_is_k0_times_transform(fixture_gains, psi):
    trk = Tracker(fixture_gains, PAPER)
    K = fixture_gains.tracker.K[0] @ heading_transform(psi)
    np.testing.assert_allclose(trk.gain(psi), K, atol=1e-12)


def test_feedback_path_equals_gain(fixture_gains):
    trk = Tracker(fixture_gains, PAPER)
    rng = np.random.default_rng(2)
    trk.xi = rng.standard_normal(4)
    x = rng.standard_normal(12)
    x[IPSI] = 0.9
    xi = trk.xi.copy()
    fb = trk.u0 - trk.step(x, x[TRK]).U_demand          # the kernel's K(psi) [x; xi]
    np.testing.assert_allclose(fb, trk.gain(0.9) @ np.concatenate([x, xi]), atol=1e-10)
    np.testing.assert_array_equal(trk.xi, xi)            # reference = C_t x: no increment


def test_paper_lpv_gain_is_the_blend():
    g = cached_fixture_gains("paper", "paper-lpv")
    trk = Tracker(g, PAPER)
    for psi in (0.0, 0.4, 2.0, -2.5):
        mu = scheduling_weights(psi, g.tracker.vertices_rad, g.tracker.sigma_rad)
        np.testing.assert_allclose(trk.gain(psi), np.tensordot(mu, g.tracker.K, axes=1), atol=1e-12)


def test_reset_starts_at_hover_trim(fixture_gains):
    trk = Tracker(fixture_gains, PAPER)
    trk.reset(PAPER_XHAT0)
    cmd = trk.step(PAPER_XHAT0, PAPER_XHAT0[TRK])
    np.testing.assert_allclose(cmd.U, fixture_gains.trim_input, atol=1e-9)
    hover = allocation_matrix(PAPER) @ fixture_gains.trim_input / PAPER.thrust_max_per_motor_N
    np.testing.assert_allclose(cmd.motor_normalised, hover, atol=1e-9)
    assert len(cmd.motor_normalised) == len(MOTOR_NAMES) and not cmd.saturated


def test_psi_error_is_wrapped(fixture_gains):
    trk = Tracker(fixture_gains, PAPER)
    x = np.zeros(12)
    x[IPSI] = -3.1
    e = trk.tracking_error(x, np.array([0.0, 0.0, 0.0, 3.1]))
    assert e[3] == pytest.approx(6.2 - 2 * math.pi)       # -0.083: a small turn
    x[IPSI] = -3.1 + 4 * math.pi                            # an unwrapped estimate
    assert trk.tracking_error(x, np.array([0, 0, 0, 3.1]))[3] == pytest.approx(6.2 - 2 * math.pi)


def test_integrator_sign_gives_zero_steady_state_error(fixture_gains):
    """Linear closed loop of [A - B K_x, -B K_xi; -C_t, 0] with xi' = w - C_t x: C_t x -> w."""
    g = fixture_gains
    trk = Tracker(g, PAPER)
    K = trk.gain(0.0)
    A, B = g.A[0], g.B[0]
    Ct = np.zeros((4, 12))
    Ct[range(4), TRK] = 1.0
    Acl = np.block([[A - B @ K[:, :12], -B @ K[:, 12:]], [-Ct, np.zeros((4, 4))]])
    assert np.linalg.eigvals(Acl).real.max() < 0
    w = np.array([1.0, -2.0, 0.5, 0.3])
    xs = np.linalg.solve(Acl, -np.concatenate([np.zeros(12), w]))
    np.testing.assert_allclose(Ct @ xs[:12], w, atol=1e-9)


def test_airframe_of_gains_round_trip(fixture_gains):
    assert airframe_of_gains(fixture_gains) == PAPER


# --------------------------------------------------------------------------- closed loop
def test_tracker_reaches_steps_with_observer_in_loop(any_gains):
    g = any_gains
    target = (0.8, -0.4, 1.0, PAPER_X0[IPSI] + 0.6)
    ref = step_reference([(0.0, tuple(PAPER_X0[TRK])), (1.0, target)])
    run = simulate(g, PAPER, 14.0, PAPER_X0, PAPER_XHAT0, ref, seed=3)
    final = run.x[-250:][:, TRK].mean(axis=0)
    np.testing.assert_allclose(final[:3], target[:3], atol=0.05)
    assert abs(final[3] - target[3]) < 0.02
    assert np.abs(run.x[:, 4:6]).max() < math.radians(45)     # no violent attitude


def test_tracker_turns_the_short_way_through_pi(fixture_gains):
    x0 = PAPER_X0.copy()
    x0[IPSI] = 3.0
    ref = step_reference([(0.0, (0.2, 0.5, 0.0, 3.0)), (0.5, (0.2, 0.5, 0.0, -3.0))])
    run = simulate(fixture_gains, PAPER, 10.0, x0, x0, ref, seed=4)
    psi = run.x[:, IPSI]
    assert psi.min() > 2.9 and psi.max() < 3.4                 # +0.28 rad, not -6 rad
    assert abs(math.remainder(psi[-1] - (-3.0), 2 * math.pi)) < 0.02


def test_anti_windup_keeps_saturation_bounded():
    """A 4 m climb with 0.26 N of thrust margin per motor (small quad, 2.1 N motors).

    Without anti-windup the integrator winds up while the motors are pinned and the loop is
    lost; with conditional integration it stays bounded and the climb completes.
    """
    g = cached_fixture_gains("small_quad", "heading-frame", 10.0)
    af = dataclasses.replace(load_airframe("small_quad"), thrust_max_per_motor_N=2.1)
    x0 = np.zeros(12)
    ref = step_reference([(0.0, (0.0, 0.0, 0.0, 0.0)), (0.5, (0.0, 0.0, 4.0, 0.0))])
    runs = {}
    for aw in (True, False):
        trk = Tracker(g, af, anti_windup=aw)
        runs[aw] = simulate(g, af, 16.0, x0, x0, ref, tracker=trk, seed=5)
    on, off = runs[True], runs[False]
    assert on.saturated[: int(4.0 / g.sample_time_s)].mean() > 0.3      # the climb saturates
    assert abs(on.x[-250:, 2].mean() - 4.0) < 0.05
    assert np.abs(on.xi).max() < 10.0
    assert np.abs(off.xi).max() > 100.0                                   # wind-up without it
    assert on.saturated.mean() < off.saturated.mean()


# --------------------------------------------------------------------------- FTC selector
def fake(state: str, sensor: str | None, t: float, onset: float | None = None):
    return SimpleNamespace(state=state, sensor=sensor, t_s=t, onset_s=onset)


def test_selector_off_is_always_nominal(fixture_gains):
    bank = ObserverBank(fixture_gains, PAPER_X0)
    bank.correct(bank.C @ PAPER_X0)
    sel = EstimateSelector(fixture_gains, ftc=False)
    for d in (fake("isolated", "y", 0.0), fake("sensor-invalid", "z", 0.1), fake("nominal", None, 0.2)):
        sel.update(d, bank)
        assert sel.source == "nominal"


def test_selector_switches_without_bump_and_reanchors(fixture_gains):
    """y biased by 0.3 m from 2 s: the nominal estimate follows it, no_y does not.

    Switching to no_y at 3 s and back at 6 s must not jump the fed estimate, and no_y's
    dead-reckoned y must be re-anchored to the pre-fault nominal estimate.
    """
    g = fixture_gains
    dt = g.sample_time_s
    bank = ObserverBank(g, PAPER_XHAT0)          # y error 0.2 m at start: no_y keeps it
    sel = EstimateSelector(g, ftc=True, ramp_s=0.5)
    rng = np.random.default_rng(6)
    iy = bank.channel_names.index("y")
    noise = np.array([c["noise_std"] for c in g.channels])
    out, src = [], []
    for k in range(int(8.0 / dt)):
        t = k * dt
        y = bank.C @ PAPER_X0 + rng.standard_normal(14) * noise
        if 2.0 <= t < 5.0:
            y[iy] += 0.3
        bank.correct(y)
        if t < 3.0:
            d = fake("nominal", None, t)
        elif t < 6.0:
            d = fake("isolated", "y", t, onset=2.0)
        else:
            d = fake("nominal", None, t)
        out.append(sel.update(d, bank).copy())
        src.append(sel.source)
        bank.propagate(np.zeros(4))
    out = np.array(out)
    k_on, k_off = int(round(3.0 / dt)), int(round(6.0 / dt))
    assert src[k_on - 1] == "nominal" and src[k_on] == "no_y" and src[k_off] == "nominal"
    steps = np.abs(np.diff(out[:, IY]))
    quiet = steps[int(0.5 / dt):int(1.9 / dt)].max()             # noise-level change per step
    assert steps[k_on - 1] <= 2 * quiet and steps[k_off - 1] <= 2 * quiet
    assert steps[k_on:k_on + int(0.5 / dt)].max() < 0.3 * dt / 0.5 + 2 * quiet
    # re-anchored: after the ramp the fed y is the true 0.5 m (not 0.3 = xhat0, not 0.8 = faulty)
    assert abs(out[int(4.5 / dt), IY] - PAPER_X0[IY]) < 0.05
    assert sel.switches == 2


def test_selector_reset_forgets_source_ramp_and_history(fixture_gains):
    """After reset (a new run) the next step feeds the nominal estimate itself: no ramp from
    the old output, no switch back from an old source, no history to re-anchor from."""
    g = fixture_gains
    bank = ObserverBank(g, PAPER_X0)
    sel = EstimateSelector(g, ftc=True, ramp_s=0.5)
    for k in range(50):
        bank.correct(bank.C @ PAPER_X0)
        sel.update(fake("isolated", "y", k * g.sample_time_s, onset=0.0), bank)
    assert sel.source == "no_y" and sel.output is not None
    sel.reset(bank)
    assert sel.source == "nominal" and sel.output is None
    assert not np.isfinite(sel._hist_t).any()
    bank.reset(PAPER_XHAT0)                       # the new run starts elsewhere
    bank.correct(bank.C @ PAPER_XHAT0)
    x = sel.update(fake("nominal", None, 0.0), bank)
    np.testing.assert_array_equal(x, bank.xhat[bank.index("nominal")])
    assert sel.switches == 1                      # the reset is not a switch


@pytest.mark.parametrize("ftc", [True, False])
def test_paper_like_faults_isolated_and_ftc_keeps_tracking(any_gains, ftc):
    """Shortened paper scenario: y sinusoid 6-9 s, z bias from 14 s (0.5 m), d on x."""
    g = any_gains
    dec = decision_from_gains(g, seconds=30.0, seed=0)
    ref = step_reference([(0.0, tuple(PAPER_X0[TRK])), (4.0, (1.0, 1.0, 1.0, 1.2217))])
    iy, iz = g.channel_names.index("y"), g.channel_names.index("z")

    def fault(t, y):
        y = y.copy()
        if 6.0 <= t < 9.0:
            y[iy] += 0.5 * math.sin(2 * math.pi * (t - 6.0))
        if t >= 14.0:
            y[iz] += 0.5
        return y

    run = simulate(g, PAPER, 18.0, PAPER_X0, PAPER_XHAT0, ref, fault=fault, decision=dec,
                   ftc=ftc, seed=7, disturbance_amplitude=0.5)
    t = run.t
    st = np.array(run.state)
    se = np.array([s or "" for s in run.sensor])
    assert (st[(t > 3.0) & (t < 6.0)] == "nominal").all()                    # no false alarm
    first_y = next(i for i in range(len(t)) if t[i] >= 6.0 and st[i] == "isolated")
    assert se[first_y] == "y" and t[first_y] < 7.0
    assert (st[(t > 13.0) & (t < 14.0)] == "nominal").all()                  # cleared
    first_z = next(i for i in range(len(t)) if t[i] >= 14.0 and st[i] == "isolated")
    assert se[first_z] == "z" and t[first_z] < 15.0
    assert st[-1] == "isolated" and se[-1] == "z"
    z_err = abs(run.x[-250:, 2].mean() - 1.0)
    if ftc:
        assert run.source[-1] == "no_z"
        assert z_err < 0.1
    else:
        assert z_err > 0.3                                                  # biased z followed
