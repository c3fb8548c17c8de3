"""Design pipeline: model, LPV, syntheses, certificate, gains file, CLI (no sockets)."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from design import gains as gains_io
from design.certificate import certify, certify_observer, certify_tracker
from design.conventions import (IPSI, IX, IY, IZ, N_STATE, attitude_enu_to_ned,
                                attitude_ned_to_enu, enu_to_ned, euler_zyx_from_rotation,
                                heading_from_mag, ned_to_enu, rotation_world_body, T_FRD_FLU,
                                T_NED_ENU, wrap_pi)
from design.errors import AirframeError, InfeasibleLMIError
from design.lpv import (DEFAULT_VERTICES_RAD, build_lpv, finite_difference_jacobians,
                        hover_state, linearise, scheduling_weights)
from design.measurements import (CHANNEL_NAMES, CHANNELS, DEFAULT_MONITORED_SENSORS,
                                 PAPER_OUTPUT_CHANNELS, channels_without, output_matrix)
from design.synthesis import (REQUIRED_MARGIN, SOLVER_FEAS_TOL, MarginPolicy, observer_structure,
                              pinv_T, synthesize_observer)
from design.vehicle import (airframe_from_dict, allocation_matrix, dynamics, load_airframe,
                            mixer_matrix)

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- model
@pytest.mark.parametrize("airframe", ["paper", "small_quad"])
@pytest.mark.parametrize("psi", [0.0, 0.7, -2.5, math.pi])
def test_linearisation_matches_finite_differences(airframe, psi):
    af = load_airframe(airframe)
    A, B = linearise(af, psi)
    Afd, Bfd = finite_difference_jacobians(af, hover_state(psi), af.trim_input())
    np.testing.assert_allclose(A, Afd, atol=1e-7)
    np.testing.assert_allclose(B, Bfd, atol=1e-7)


def test_hover_is_an_equilibrium_and_free_fall_is_g():
    af = load_airframe("paper")
    np.testing.assert_allclose(dynamics(hover_state(0.3), af.trim_input(), af), 0.0, atol=1e-12)
    dx = dynamics(hover_state(0.3), np.zeros(4), af)
    assert dx[8] == pytest.approx(-af.gravity_m_s2)


def test_mixer_signs_follow_flu():
    af = load_airframe("paper")
    M = mixer_matrix(af)
    np.testing.assert_allclose(M @ allocation_matrix(af), np.eye(4), atol=1e-12)
    # left motor (2) up -> +U2 -> +p (left side rises); back motor (4) up -> +U3 -> +q (nose
    # down in FLU) -> +theta -> +x acceleration, as eq. 3 says.
    assert (M @ np.array([0, 1.0, 0, 0]))[1] > 0
    assert (M @ np.array([0, 0, 0, 1.0]))[2] > 0
    x = hover_state(0.0)
    x[4] = 0.1  # theta
    assert dynamics(x, af.trim_input(), af)[6] > 0


def test_scheduling_weights_sum_to_one_and_wrap():
    v = np.asarray(DEFAULT_VERTICES_RAD)
    sig = 0.5 * math.pi / 2
    for psi in np.linspace(-3 * math.pi, 3 * math.pi, 97):
        mu = scheduling_weights(psi, v, sig)
        assert mu.min() >= 0
        assert mu.sum() == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(mu, scheduling_weights(psi + 2 * math.pi, v, sig), atol=1e-12)
    np.testing.assert_allclose(scheduling_weights(math.pi - 1e-9, v, sig),
                               scheduling_weights(-math.pi + 1e-9, v, sig), atol=1e-7)
    assert np.argmax(scheduling_weights(v[2] + 0.01, v, sig)) == 2


def test_frame_conventions_round_trip_and_match_rotation_matrices():
    rng = np.random.default_rng(0)
    for _ in range(50):
        psi, theta, phi = rng.uniform(-math.pi, math.pi), rng.uniform(-1.4, 1.4), \
            rng.uniform(-math.pi, math.pi)
        roll, pitch, yaw = attitude_enu_to_ned(psi, theta, phi)
        back = attitude_ned_to_enu(roll, pitch, yaw)
        assert wrap_pi(back[0] - psi) == pytest.approx(0.0, abs=1e-12)
        assert back[1:] == pytest.approx((theta, phi))
        # The NED/FRD rotation built from matrices has exactly these Euler angles.
        R_ned_frd = T_NED_ENU @ rotation_world_body(psi, theta, phi) @ T_FRD_FLU
        y2, p2, r2 = euler_zyx_from_rotation(R_ned_frd)
        assert wrap_pi(y2 - yaw) == pytest.approx(0.0, abs=1e-9)
        assert p2 == pytest.approx(pitch, abs=1e-9)
        assert wrap_pi(r2 - roll) == pytest.approx(0.0, abs=1e-9)
        v = rng.standard_normal(3)
        np.testing.assert_allclose(ned_to_enu(enu_to_ned(v)), v)
        np.testing.assert_allclose(enu_to_ned(v), T_NED_ENU @ v)


def test_heading_from_mag_inverts_the_field_model():
    field = np.array([0.05, 0.2, -0.43])
    for psi, th, ph in [(0.3, 0.1, -0.2), (-2.9, -0.3, 0.4), (1.5, 0.0, 0.0)]:
        mag_flu = rotation_world_body(psi, th, ph).T @ field
        assert wrap_pi(heading_from_mag(mag_flu, th, ph, field) - psi) == pytest.approx(0, abs=1e-9)


def test_bad_airframe_names_file_and_field(tmp_path):
    good = (ROOT / "design" / "airframes" / "paper.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(good.replace("mass_kg = 0.7", "mass_kg = -1"))
    with pytest.raises(AirframeError, match=r"bad\.toml.*mass_kg"):
        load_airframe(bad)
    bad.write_text(good + "\nwingspan_m = 2\n")
    with pytest.raises(AirframeError, match=r"bad\.toml.*wingspan_m"):
        load_airframe(bad)
    bad.write_text(good.replace("inertia_kg_m2 = [1.241, 1.241, 1.241]", "inertia_kg_m2 = [1, 2]"))
    with pytest.raises(AirframeError, match="inertia_kg_m2"):
        load_airframe(bad)
    with pytest.raises(AirframeError, match="unknown airframe"):
        load_airframe("no-such-frame")


# --------------------------------------------------------------------------- observers
def test_t1_plus_t2_c_is_identity():
    for sensor in (None, *DEFAULT_MONITORED_SENSORS):
        C = output_matrix(channels_without(sensor))
        T1, T2 = pinv_T(C)
        np.testing.assert_allclose(T1 + T2 @ C, np.eye(N_STATE), atol=1e-12)


def test_gos_structure_dead_reckons_only_unreachable_states():
    model = build_lpv(load_airframe("paper"))
    dead = {s: observer_structure(model, channels_without(s), s).dead_reckoned
            for s in (None, *DEFAULT_MONITORED_SENSORS)}
    assert dead == {None: (), "x": (IX,), "y": (IY,), "z": (), "psi": ()}


def test_paper_outputs_alone_leave_gos_observers_unobservable():
    """SPEC section 5: with only x, y, z, psi, dropping z leaves z and w unobservable."""
    model = build_lpv(load_airframe("paper"))
    with pytest.raises(InfeasibleLMIError, match=r"observer z.*unobservable.*(z|w)"):
        observer_structure(model, channels_without("z", PAPER_OUTPUT_CHANNELS), "z")
    with pytest.raises(InfeasibleLMIError, match="psi"):
        observer_structure(model, channels_without("psi", PAPER_OUTPUT_CHANNELS), "psi")


def test_infeasible_region_names_the_lmi_and_what_to_relax():
    model = build_lpv(load_airframe("paper"))
    st = observer_structure(model, CHANNEL_NAMES, None)
    # A decay rate above the disk radius is impossible: the solver must say so.
    with pytest.raises(InfeasibleLMIError, match=r"observer nominal.*relax the pole region"):
        synthesize_observer(model, st, alpha=50.0, radius=10.0)


def test_design_is_certified(paper_gains):
    g = paper_gains
    assert g.certified
    # the design's choice of units (design.isolability), then the groups' safe observers
    assert g.monitored_sensors == ("x", "y", "z", "psi", "gyro", "baro", "mag")
    assert [o.name for o in g.observers] == ["nominal", *(f"no_{u}" for u in
                                                         g.monitored_sensors),
                                             "no_z|baro", "no_psi|mag"]
    for o in g.observers:
        ck = o.certificate
        assert ck["passed"], ck["failures"]
        assert ck["max_lmi_eig"] < 0
        assert ck["max_pole_real"] <= -o.alpha * (1 - 1e-6)
        assert ck["max_pole_abs"] <= o.radius * (1 + 1e-6)
        assert ck["discrete_spectral_radius"] < 1
    assert g.tracker.certificate["passed"]
    assert g.tracker.certificate["max_pole_real"] <= -g.tracker.alpha * (1 - 1e-6)
    # every LMI strict by 100 x the solver tolerance, relative to its own scale, with gamma at
    # most 5 % above its minimum
    assert REQUIRED_MARGIN >= 100 * SOLVER_FEAS_TOL
    for rec, gamma in [*((o.certificate, o.gamma) for o in g.observers),
                       (g.tracker.certificate, g.tracker.gamma)]:
        assert rec["min_margin"] >= REQUIRED_MARGIN, rec
        assert rec["synthesis_margin"] >= REQUIRED_MARGIN
        assert rec["gamma_min"] <= gamma <= 1.05 * rec["gamma_min"] + 1e-12
    # heading-frame tracker is certified over a full turn
    lo, hi = g.tracker.certificate["heading_range_rad"]
    assert lo <= -math.pi + 1e-9 and hi >= math.pi - 0.1


def test_gains_file_round_trip(paper_gains_path):
    g = gains_io.load(paper_gains_path)
    d = json.loads(Path(paper_gains_path).read_text())
    assert d["schema"] == "quadfdi.gains" and d["version"] == gains_io.VERSION
    assert d["airframe"]["sha256"] == load_airframe("paper").digest()
    g2 = gains_io.from_dict(gains_io.to_dict(g))
    for o1, o2 in zip(g.observers, g2.observers):
        np.testing.assert_array_equal(o1.Phi, o2.Phi)
    assert g.channel_names == CHANNEL_NAMES


def test_gains_loading_imports_no_solver(paper_gains_path):
    code = ("import sys; from design import gains; gains.load(sys.argv[1]); "
            "import design.certificate; assert 'cvxpy' not in sys.modules, 'cvxpy imported'")
    subprocess.run([sys.executable, "-c", code, str(paper_gains_path)], check=True)


def _perturb_observer(g: gains_io.Gains, name: str, factor: float) -> None:
    """Scale one observer's K and rebuild N, L, Phi consistently (structure stays right)."""
    from design.synthesis import zoh

    o = g.observer(name)
    S = [i for i in range(N_STATE) if np.any(o.K[:, i] != 0)]
    o.K = o.K * factor
    C = output_matrix(o.channels)
    for i in range(len(g.vertices_rad)):
        Ns = o.N[i][np.ix_(S, S)] + (o.K[i][S] / factor - o.K[i][S]) @ C[:, S]
        o.N[i][np.ix_(S, S)] = Ns
        o.L[i][S] = o.K[i][S] + Ns @ o.T2[S]
    o.Phi, o.Gamma_u, o.Gamma_y = zoh(o.N, o.G, o.L, g.sample_time_s)


def test_certificate_rejects_perturbed_gains(paper_gains):
    g = copy.deepcopy(paper_gains)
    assert certify_observer(g, g.observer("no_y")).passed
    _perturb_observer(g, "no_y", 8.0)        # poles leave the disk
    ck = certify_observer(g, g.observer("no_y"))
    assert not ck.passed
    assert any("LMI" in f or "magnitude" in f for f in ck.failures)
    g = copy.deepcopy(paper_gains)
    g.observer("nominal").Phi[0] *= 1.01     # stored discrete matrix inconsistent
    assert not certify_observer(g, g.observer("nominal")).passed
    g = copy.deepcopy(paper_gains)
    g.tracker.K = -g.tracker.K               # destabilising tracker
    assert not certify_tracker(g).passed


def _observer_with_margin(fixed: float) -> gains_io.ObserverGains:
    """The no_z observer solved with its relative margin imposed (min gamma at that margin)."""
    from design.pipeline import DesignOptions, stage_model, stage_observers

    opts = DesignOptions(airframe="paper", monitored_sensors=("z",), fixed_margin=fixed)
    _, model = stage_model(opts)
    observers, _ = stage_observers(model, opts)
    return observers[1]


def test_a_solve_just_outside_the_margin_is_rejected(paper_gains):
    """A real solve told to land at half the required margin fails the certificate, naming
    the LMI; the same solve at five times the requirement passes."""
    g = copy.deepcopy(paper_gains)
    k = [o.name for o in g.observers].index("no_z")
    g.observers[k] = _observer_with_margin(0.5 * REQUIRED_MARGIN)
    ck = certify_observer(g, g.observers[k])
    assert not ck.passed
    assert 0 < ck.figures["min_margin"] < REQUIRED_MARGIN
    assert any("too little margin" in f and "required 1e-06" in f for f in ck.failures), \
        ck.failures
    g.observers[k] = _observer_with_margin(5.0 * REQUIRED_MARGIN)
    ck = certify_observer(g, g.observers[k])
    assert ck.passed, ck.failures
    assert ck.figures["min_margin"] >= REQUIRED_MARGIN


def test_margin_not_reached_names_the_lmi_and_the_slacks_tried():
    model = build_lpv(load_airframe("paper"))
    st = observer_structure(model, CHANNEL_NAMES, None)
    with pytest.raises(InfeasibleLMIError, match=r"H-infinity LMI keeps a relative margin .* "
                                                 r"gamma fixed at \+0%.*--gamma-slacks"):
        synthesize_observer(model, st, margin=MarginPolicy(slacks=(0.0,)))


def test_design_cli_writes_no_gains_without_the_margin(tmp_path):
    out = tmp_path / "g.json"
    r = subprocess.run([sys.executable, "-m", "design", "--airframe", "paper", "--gamma-slacks",
                        "0", "--out", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2
    assert "margin not reached" in r.stderr and "gamma fixed at +0%" in r.stderr
    assert not out.exists()


def test_verify_cli_fails_on_a_perturbed_file(paper_gains, tmp_path):
    g = copy.deepcopy(paper_gains)
    _perturb_observer(g, "no_z", 0.05)       # too slow: decay rate violated
    path = gains_io.save(g, tmp_path / "bad.json")
    r = subprocess.run([sys.executable, "-m", "design", "verify", str(path), "--json"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 1, r.stderr
    out = json.loads(r.stdout)
    assert out["certified"] is False
    bad = [o for o in out["observers"] if not o["certified"]]
    assert [o["name"] for o in bad] == ["no_z"]


def test_design_cli_json_keys(tmp_path):
    out = tmp_path / "g.json"
    r = subprocess.run([sys.executable, "-m", "design", "--airframe", "small_quad", "--out",
                        str(out), "--json"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert set(d) >= {"observers", "tracker", "solve_seconds", "certified"}
    assert d["certified"] is True
    for o in d["observers"] + [d["tracker"]]:
        assert set(o) >= {"gamma", "gamma_min", "min_margin", "max_lmi_eig", "max_pole_real",
                          "min_pole_real"}
        assert o["min_margin"] >= d["required_margin"] == REQUIRED_MARGIN
    # the slowest block's decay: alpha = 2 where the noise-to-input bound allows (issue 16)
    assert 0.2 <= d["tracker"]["alpha"] <= 2.0
    tc = gains_io.load(out).tracker.certificate
    assert max(tc["block_alpha"]) == 2.0 and min(tc["block_alpha"]) == d["tracker"]["alpha"]
    assert gains_io.load(out).airframe["name"] == "small_quad"


def test_paper_lpv_tracker_full_turn_is_reported_infeasible(tmp_path):
    r = subprocess.run([sys.executable, "-m", "design", "--tracker", "paper-lpv",
                        "--tracker-vertices-deg", "0", "90", "180", "270"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2
    assert "tracker (paper-lpv)" in r.stderr and "narrow the yaw span" in r.stderr


# --------------------------------------------------------------------------- incidence
def _simulate_bank(g: gains_io.Gains, fault_channel: str | None, fault,
                   seconds: float = 12.0, onset: float = 6.0, psi: float = 1.2, seed: int = 3):
    """Linear hover plant + the designed discrete bank; returns residual RMS before/after."""
    rng = np.random.default_rng(seed)
    dt = g.sample_time_s
    steps = int(seconds / dt)
    mu = scheduling_weights(psi, g.vertices_rad, g.sigma_rad)
    noise = np.array([c["noise_std"] for c in g.channels])
    C_all = output_matrix(g.channel_names)
    x = np.zeros(N_STATE)
    x[IPSI] = psi
    x[IZ] = 1.0
    idx = {o.name: [g.channel_names.index(c) for c in o.channels] for o in g.observers}
    Phi = {o.name: np.tensordot(mu, o.Phi, axes=1) for o in g.observers}
    Gy = {o.name: np.tensordot(mu, o.Gamma_y, axes=1) for o in g.observers}
    z = {}
    res = {o.name: np.zeros(steps) for o in g.observers}
    for k in range(steps):
        t = k * dt
        x[IX] += dt * rng.uniform(-0.5, 0.5)     # the paper's d through R = e1
        y = C_all @ x + noise * rng.standard_normal(len(noise))
        if fault_channel is not None and t >= onset:
            y[g.channel_names.index(fault_channel)] += fault(t - onset)
        for o in g.observers:
            yj = y[idx[o.name]]
            if o.name not in z:
                z[o.name] = x - o.T2 @ yj
            xhat = z[o.name] + o.T2 @ yj
            r = o.W @ (yj - output_matrix(o.channels) @ xhat)
            res[o.name][k] = math.sqrt(float(r @ r) / len(r))
            z[o.name] = Phi[o.name] @ z[o.name] + Gy[o.name] @ yj
    k0, k1 = int((onset - 3.0) / dt), int(onset / dt)
    k2 = int((onset + 1.0) / dt)
    before = {n: float(np.sqrt(np.mean(r[k0:k1] ** 2))) for n, r in res.items()}
    after = {n: float(np.sqrt(np.mean(r[k2:] ** 2))) for n, r in res.items()}
    return before, after


def test_incidence_matrix_emerges_from_the_designed_bank(paper_gains):
    """Paper Table II, numerically, for every monitored unit: a fault on unit k leaves
    residual k at its fault-free level, raises every GOS residual its signature reaches
    (design.isolability, in the gains file) and leaves the others where they were.

    x and y have no redundant source, so a *constant* bias on them is indistinguishable
    from a displaced vehicle once the transient has passed; they (and the gyro) are faulted
    with the paper's kind of time-varying fault (1 Hz sinusoid), whose signature is the
    ``any`` one.  The others get a step bias, whose signature is the ``bias`` one: a z bias
    is hidden from no_baro (z's only source there), a baro bias from no_z, psi / mag alike.
    """
    g = paper_gains
    a = g.isolability
    wave = lambda t: 0.5 * math.sin(2 * math.pi * t)  # noqa: E731
    cases = {"x": ("x", wave, "any"), "y": ("y", wave, "any"),
             "gyro": ("r", lambda t: 0.2 * math.sin(2 * math.pi * t), "any"),
             "z": ("z", lambda t: 0.3, "bias"), "psi": ("psi", lambda t: 0.1, "bias"),
             "baro": ("z_baro", lambda t: 0.6, "bias"), "mag": ("psi_mag", lambda t: 0.2, "bias")}
    assert set(g.monitored_sensors) <= set(cases)
    col = {u: k for k, u in enumerate(a["units"])}
    for sensor in g.monitored_sensors:
        channel, fault, kind = cases[sensor]
        sig = np.array(a[f"signature_{kind}"])
        before, after = _simulate_bank(g, channel, fault)
        for j, other in enumerate(g.monitored_sensors):
            name = gains_io.observer_name(other)
            ratio = after[name] / before[name]
            if sig[j, col[sensor]]:
                assert ratio > 2.0, (sensor, other, ratio)
            else:
                assert ratio < 1.3, (sensor, other, ratio)


# --------------------------------------------------------------------------- tracker
def test_tracker_settles_as_alpha_says_on_the_nonlinear_model(paper_gains):
    """Nonlinear model in-process (no UDP), nominal observer in the loop, steps in x, y, z
    and psi at t = 1 s: every axis enters and stays in a 5 % band within 2 ln(20) / alpha
    (3.0 s for alpha = 2: the ln(20)/alpha of a single mode at -alpha, doubled for the
    several closed-loop poles that sit on the alpha boundary)."""
    from _core_sim import simulate, step_reference

    from design.conventions import TRACKED_INDEX
    from design.vehicle import load_airframe

    g = paper_gains
    x0 = np.zeros(N_STATE)
    x0[[IX, IY, IPSI]] = 0.2, 0.5, 1.2217
    xhat0 = np.zeros(N_STATE)
    xhat0[[IX, IY]] = 0.2, 0.3
    trk = list(TRACKED_INDEX)
    target = np.array([0.8, -0.4, 1.0, 1.2217 + 0.6])
    ref = step_reference([(0.0, tuple(x0[trk])), (1.0, tuple(target))])
    bound = 2 * math.log(20) / g.tracker.alpha
    # the run lasts past the settling bound (alpha is the slowest block's, issue 16)
    run = simulate(g, load_airframe("paper"), max(10.0, 1.0 + bound + 2.0), x0, xhat0, ref,
                   seed=3)
    t = np.arange(len(run.x)) * g.sample_time_s
    for j, name in enumerate(("x", "y", "z", "psi")):
        err = np.abs(run.x[:, trk[j]] - target[j])
        outside = np.flatnonzero(err > 0.05 * abs(target[j] - x0[trk[j]]))
        settle = t[outside[-1]] - 1.0
        assert settle <= bound, (name, settle, bound)
        assert err[-250:].mean() < 0.01 * abs(target[j] - x0[trk[j]]) + 0.005, name


@pytest.fixture(scope="module")
def bounded_gains() -> gains_io.Gains:
    """The default design on small_quad (thrust limits: the tracker has the noise bound)."""
    import warnings

    from design.pipeline import DesignOptions, run_design

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        report = run_design(DesignOptions(airframe="small_quad"))
    assert report.certified, report.summary()
    return report.gains


def test_thrust_authority_known_answers():
    """The paper airframe's physical limit (issue 16), by hand from Table I: 0.7 kg, 4 N per
    motor, 0.3 m arm, 1.241 kg m^2, k = 0.016 m; hover 0.7 x 9.81 / 4 = 1.71675 N per motor."""
    from design.vehicle import thrust_authority

    a = thrust_authority(load_airframe("paper"))
    assert a["motor_headroom_N"] == pytest.approx(1.71675)      # min(1.71675, 4 - 1.71675)
    assert a["roll_pitch_rad_s2"] == pytest.approx(2 * 1.71675 * 0.3 / 1.241)   # 0.830
    assert a["yaw_rad_s2"] == pytest.approx(4 * 0.016 * 1.71675 / 1.241)        # 0.0885
    # U3 = 5 a^4 / (g l / J) per metre within 2 d  <=>  a^4 = g x 0.830 / 5
    assert a["horizontal_pole_max"] == pytest.approx((9.81 * 0.83002 / 5) ** 0.25, rel=1e-4)
    assert a["horizontal_pole_max"] < 2.0 and a["ignores_saturation"] is True
    # a motor's headroom is the nearer limit: an airframe hovering at 3/4 of its thrust
    heavy = dataclasses.replace(load_airframe("paper"), mass_kg=4 * 3.0 / 9.81)
    assert thrust_authority(heavy)["motor_headroom_N"] == pytest.approx(1.0)
    r = subprocess.run([sys.executable, "-m", "design", "--airframe", "paper"],
                       capture_output=True, text=True, cwd=ROOT)
    assert "alpha 2 is beyond this airframe's thrust" in r.stdout, r.stdout[-2000:]


def test_paper_airframe_tracker_has_no_noise_bound_by_default(paper_gains):
    """The paper airframe ignores saturation; its tracker keeps alpha = 2 without the bound
    (its thrust cannot give that speed: docs/design.md), and the runner flags its setpoints."""
    assert paper_gains.tracker.certificate.get("motor_std") == 0.0
    assert paper_gains.tracker.alpha == 2.0


def test_tracker_noise_to_input_bound_is_certified(bounded_gains):
    """Issue 16: every tracker block carries its noise-to-input bound; the certificate
    recomputes the LMIs and K Sigma K^T per input directly, and the motor setpoint noise the
    gains pass (channel noise through K and the allocation) is within the bound asked."""
    from design.synthesis import motor_input_coefficients

    paper_gains = bounded_gains
    t = paper_gains.tracker
    ib = t.certificate["input_bound"]
    assert len(ib) == 4 and all(b["nu"] > 0 for b in ib)
    assert t.alpha == pytest.approx(min(t.certificate["block_alpha"]))
    assert max(t.certificate["block_alpha"]) <= t.certificate["alpha_asked"]
    ck = certify_tracker(paper_gains)
    assert ck.passed, ck.failures
    for b in ib:
        assert ck.figures["input_noise_std"]["/".join(b["inputs"])] <= b["nu"] * (1 + 1e-9)
    # the motor figure: each motor mixes three inputs, each within its share of motor_std
    coef = motor_input_coefficients(_gains_af(paper_gains))
    for b in ib:
        k = ["U1", "U2", "U3", "U4"].index(b["inputs"][0])
        assert b["nu"] * coef[k] == pytest.approx(b["motor_std"] / math.sqrt(3))


def test_certificate_rejects_gains_over_the_noise_bound(bounded_gains):
    g = copy.deepcopy(bounded_gains)
    g.tracker.K = g.tracker.K * 3.0
    ck = certify_tracker(g)
    assert not ck.passed
    assert any("input bound" in f or "input noise std" in f for f in ck.failures), ck.failures


def _gains_af(g):
    return airframe_from_dict({k: v for k, v in g.airframe.items() if k != "sha256"})
