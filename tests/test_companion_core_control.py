"""companion.control: tracker gains and sign conventions, closed loop with the observer in the
loop on the nonlinear model, anti-windup, FTC estimate selection (bumpless switching)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from _core_sim import PAPER_X0, PAPER_XHAT0, simulate, step_reference
from _fixture_gains import any_gains, cached_fixture_gains, design_gains, fixture_gains  # noqa: F401
from companion import core_kernels as ck
from companion import kernels
from companion.control import Tracker, airframe_of_gains
from companion.decision import DecisionConfig, FaultDecision, decision_from_gains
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
# The compiled selector (companion.core_kernels.select) driven by scripted diagnoses on a
# CoreMemory whose bank is advanced by the bank kernels.
ST = {n: i for i, n in enumerate(ck.STATE_CODES)}


class Sel:
    def __init__(self, g, x0, ftc, ramp_s=0.5):
        dec = FaultDecision(g.monitored_sensors, DecisionConfig(
            thresholds=(1.0,) * len(g.monitored_sensors)))
        self.mem = ck.build_memory(g, x0, ftc, dec, PAPER, ramp_s=ramp_s)
        self.names = tuple(o.name for o in g.observers)
        self.valid = np.ones(len(g.channels), dtype=bool)

    def correct(self, y):
        mem = self.mem
        if mem.ints[ck.I_BANK_INIT] == 0:
            ck._bank_initialise(y, self.valid, mem)
        kernels.bank_correct(y, self.valid, mem.bank_f, mem.bank_i, mem.bank_out)

    def propagate(self):
        kernels.bank_propagate(np.zeros(4), self.mem.bank_f, self.mem.bank_i)

    def xhat(self, name):
        j = self.names.index(name)
        return self.mem.bank_out[12 * j:12 * (j + 1)].copy()

    def update(self, state, sensor, t, onset=None):
        mem = self.mem
        mem.ints[ck.I_FDI_STATE] = ST[state] if state in ("detected", "isolated",
                                                          "ambiguous") else 0
        mem.fs[ck.F_EPISODE_ONSET] = np.nan if onset is None else onset
        ck.select(t, ST[state], -1 if sensor is None else ck.SENSOR_CODES.index(sensor), mem)
        return mem.sel_x[ck._X_FEED].copy()

    @property
    def source(self):
        return self.names[self.mem.ints[ck.I_SOURCE]]


def test_selector_off_is_always_nominal(fixture_gains):
    sel = Sel(fixture_gains, PAPER_X0, ftc=False)
    sel.correct(ObserverBank(fixture_gains).C @ PAPER_X0)
    for st, se, t in (("isolated", "y", 0.0), ("sensor-invalid", "z", 0.1), ("nominal", None, 0.2)):
        x = sel.update(st, se, t)
        assert sel.source == "nominal"
        np.testing.assert_array_equal(x, sel.xhat("nominal"))


def test_selector_targets(fixture_gains):
    """isolated / sensor-invalid on a monitored sensor -> its GOS observer; detected,
    ambiguous, link-lost and an unmonitored invalid sensor hold; nominal -> nominal."""
    sel = Sel(fixture_gains, PAPER_X0, ftc=True, ramp_s=0.0)
    sel.correct(ObserverBank(fixture_gains).C @ PAPER_X0)
    script = [("isolated", "y", "no_y"), ("detected", None, "no_y"),
              ("ambiguous", None, "no_y"), ("link-lost", None, "no_y"),
              ("sensor-invalid", "baro", "no_y"), ("sensor-invalid", "z", "no_z"),
              ("nominal", None, "nominal"), ("detected", None, "nominal")]
    for k, (st, se, want) in enumerate(script):
        sel.update(st, se, 0.004 * k)
        assert sel.source == want, (st, se)
    assert sel.mem.ints[ck.I_SWITCHES] == 3


def test_selector_switches_without_bump_and_reanchors(fixture_gains):
    """y biased by 0.3 m from 2 s: the nominal estimate follows it, no_y does not.

    Switching to no_y at 3 s: no_y's dead-reckoned y is re-anchored to the pre-fault nominal
    estimate and fed at once (no ramp there: the difference is the bias the nominal took),
    the other states without a jump; back to nominal at 6 s without a jump.
    """
    g = fixture_gains
    dt = g.sample_time_s
    C = ObserverBank(g).C
    sel = Sel(g, PAPER_XHAT0, ftc=True, ramp_s=0.5)     # y error 0.2 m at start: no_y keeps it
    rng = np.random.default_rng(6)
    iy = g.channel_names.index("y")
    noise = np.array([c["noise_std"] for c in g.channels])
    out, src = [], []
    for k in range(int(8.0 / dt)):
        t = k * dt
        y = C @ PAPER_X0 + rng.standard_normal(14) * noise
        if 2.0 <= t < 5.0:
            y[iy] += 0.3
        sel.correct(y)
        if 3.0 <= t < 6.0:
            out.append(sel.update("isolated", "y", t, onset=2.0))
        else:
            out.append(sel.update("nominal", None, t))
        src.append(sel.source)
        sel.propagate()
    out = np.array(out)
    k_on, k_off = int(round(3.0 / dt)), int(round(6.0 / dt))
    assert src[k_on - 1] == "nominal" and src[k_on] == "no_y" and src[k_off] == "nominal"
    steps = np.abs(np.diff(out, axis=0))
    quiet = steps[int(0.5 / dt):int(1.9 / dt)].max(axis=0)      # noise-level change per step
    others = np.arange(out.shape[1]) != IY
    assert (steps[k_on - 1, others] <= 2 * quiet[others] + 1e-12).all()
    assert (steps[k_off - 1] <= 2 * quiet + 1e-12).all()
    # re-anchored and fed at once: the true 0.5 m (not 0.3 = xhat0, not 0.8 = faulty)
    assert out[k_on - 1, IY] > PAPER_X0[IY] + 0.2               # the nominal took the bias
    assert abs(out[k_on, IY] - PAPER_X0[IY]) < 0.05
    assert abs(out[int(4.5 / dt), IY] - PAPER_X0[IY]) < 0.05
    assert sel.mem.ints[ck.I_SWITCHES] == 2


@pytest.mark.parametrize("window_s", [0.0, 1.0])
def test_reanchor_averages_the_nominal_over_its_window(fixture_gains, window_s):
    """Known answer of _reanchor: the dead-reckoned y of no_y moves by the mean of
    (nominal y - no_y y) over the history rows in [t_a - window, t_a] (window 0: the row at
    t_a), here a 0.3 m offset under +-0.1 m alternating noise: 0.3 + 0.1 / n over the n = 251
    rows of 1 s (odd: one more +0.1), 0.4 for the one row."""
    g = fixture_gains
    dt = g.sample_time_s
    mem = ck.build_memory(g, PAPER_X0, True, FaultDecision(
        g.monitored_sensors, DecisionConfig(thresholds=(1.0,) * len(g.monitored_sensors))),
        PAPER, anchor_window_s=window_s)
    names = tuple(o.name for o in g.observers)
    nom, j = names.index("nominal"), names.index("no_y")
    n = mem.hist_t.shape[0]
    k = np.arange(n)
    mem.hist_t[:] = k * dt
    mem.hist_x[:] = PAPER_X0
    mem.hist_x[:, j, IY] = 0.2
    mem.hist_x[:, nom, IY] = 0.5 + 0.1 * (-1.0) ** k
    mem.bank_out[12 * j:12 * (j + 1)] = PAPER_X0
    mem.bank_out[12 * j + IY] = 0.25
    t_a = 1000 * dt                                     # row 1000: +0.1
    ck._reanchor(j, t_a, mem)
    inside = (mem.hist_t >= t_a - window_s) & (mem.hist_t <= t_a)
    want = float(np.mean(mem.hist_x[inside, nom, IY] - 0.2))
    assert inside.sum() == (1 if window_s == 0.0 else int(round(window_s / dt)) + 1)
    assert want == pytest.approx(0.4 if window_s == 0.0 else 0.3 + 0.1 / inside.sum(), abs=1e-12)
    assert mem.bank_out[12 * j + IY] == pytest.approx(0.25 + want, abs=1e-12)
    # only the dead-reckoned state moves
    assert mem.bank_out[12 * j + STATE_INDEX["x"]] == PAPER_X0[STATE_INDEX["x"]]
    with pytest.raises(ValueError, match="anchor_window_s"):
        ck.build_memory(g, PAPER_X0, True, FaultDecision(g.monitored_sensors, DecisionConfig(
            thresholds=(1.0,) * len(g.monitored_sensors))), PAPER, anchor_window_s=7.0)


def test_ramp_is_linear_offset_decay(fixture_gains):
    """Known answer of the bumpless ramp: at a switch the fed estimate is
    x_new + (left / ramp_steps) (x_fed_before - x_new), left = ramp_steps .. 1."""
    g = fixture_gains
    sel = Sel(g, PAPER_X0, ftc=True, ramp_s=10 * g.sample_time_s)      # 10 steps
    C = ObserverBank(g).C
    sel.correct(C @ PAPER_X0)
    before = sel.update("nominal", None, 0.0)
    y = C @ PAPER_X0
    y[g.channel_names.index("z")] += 0.4            # no_z and nominal now differ
    sel.correct(y)
    off = before - sel.xhat("no_z")
    for left in range(10, 0, -1):
        x = sel.update("isolated", "z", 0.004, onset=0.0)
        np.testing.assert_allclose(x, sel.xhat("no_z") + left / 10 * off, rtol=1e-12,
                                   atol=1e-12)
    np.testing.assert_array_equal(sel.update("isolated", "z", 0.008), sel.xhat("no_z"))


def test_core_reset_forgets_source_ramp_and_history(fixture_gains):
    """After Core.reset (a new run) the memory is as built: nominal source, no history, no
    ramp; the next step feeds the nominal estimate itself."""
    from companion.app import Core

    g = fixture_gains
    dec = FaultDecision(g.monitored_sensors, DecisionConfig(
        thresholds=(1.0,) * len(g.monitored_sensors)))
    core = Core(g, PAPER_X0, True, decision=dec)
    C = ObserverBank(g).C
    for k in range(50):
        r = core.step(k * g.sample_time_s, C @ PAPER_X0, np.ones(14, bool), PAPER_X0[TRK],
                      ("y",))                        # sensor-invalid y: fed by no_y
        core.propagate(r.du)
    assert r.source == "no_y" and np.isfinite(core.mem.hist_t).any()
    core.reset(PAPER_XHAT0)                          # the new run starts elsewhere
    assert ck.fresh(core.mem) and core.mem.ints[ck.I_SOURCE] == 0
    assert not np.isfinite(core.mem.hist_t).any()
    r = core.step(0.0, C @ PAPER_XHAT0, np.ones(14, bool), PAPER_X0[TRK], ())
    assert r.source == "nominal"
    np.testing.assert_array_equal(r.xhat_source, r.xhat_nominal)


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
    # cleared before the z fault: with FTC off the vehicle chases the faulty y and every
    # residual fires for a while; the design's bank (baro, mag, gyro observers too) clears
    # at 13.48 s (the baro residual last), the paper-mode fixture's before 13 s
    assert (st[(t > 13.6) & (t < 14.0)] == "nominal").all()                  # cleared
    # what the bank reports for a z fault (companion.decision.verdict_table): "z" with a
    # baro observer (the design's bank), the group "z|baro" without one (the fixture's
    # paper-mode bank: a z fault's pattern is also a constant baro bias's)
    from companion.decision import verdict_table
    n = len(g.monitored_sensors)
    col_z = sum(1 << j for j in range(n) if g.monitored_sensors[j] != "z")
    want = "|".join(next(us for m, us in verdict_table(g) if m == col_z))
    first_z = next(i for i in range(len(t)) if t[i] >= 14.0 and st[i] == "isolated")
    assert se[first_z] == want and t[first_z] < 15.0
    assert st[-1] == "isolated" and se[-1] == want
    z_err = abs(run.x[-250:, 2].mean() - 1.0)
    target = f"no_{want}" if f"no_{want}" in [o.name for o in g.observers] else "nominal"
    if ftc:
        assert run.source[-1] == target
        if target != "nominal":
            assert z_err < 0.1
    else:
        assert z_err > 0.3                                                  # biased z followed


def test_selector_ramps_a_unit_invalid_in_the_anchor_window(fixture_gains):
    """The same switch to no_y, but y was sensor-invalid within the anchor's window (the
    anchor is then no better than no_y's own dead reckoning): the fed y ramps from the
    nominal estimate instead of jumping (core_kernels.select, mem.inv_t)."""
    g = fixture_gains
    dt = g.sample_time_s
    C = ObserverBank(g).C
    sel = Sel(g, PAPER_XHAT0, ftc=True, ramp_s=0.5)
    iy = g.channel_names.index("y")
    y_code = ck.SENSOR_CODES.index("y")
    out = []
    for k in range(int(3.6 / dt)):
        t = k * dt
        y = C @ PAPER_X0
        if t >= 2.0:
            y[iy] += 0.3
        sel.correct(y)
        if t >= 3.0:
            sel.mem.inv_t[y_code] = 1.0          # invalid at 1 s: inside [0.5, 1.5] s
            out.append(sel.update("isolated", "y", t, onset=2.0))
        else:
            out.append(sel.update("nominal", None, t))
        sel.propagate()
    out = np.array(out)
    k_on = int(round(3.0 / dt))
    assert sel.source == "no_y"
    # the first fed sample after the switch is the one before it (bumpless), then it ramps
    assert abs(out[k_on, IY] - out[k_on - 1, IY]) < 0.3 * dt / 0.5 + 1e-3
    assert out[k_on - 1, IY] > PAPER_X0[IY] + 0.2
