"""The alternative fault detectors (companion.detectors, issue 15).

* the Kalman predictors: the Riccati solution, innovation covariance and gain of every
  vertex against the dense numpy Kalman equations (1e-9 relative), and one step of the
  compiled bank they run in against the blended numpy predictor;
* companion.kernels.detector_step: the gate test ratio of a scripted innovation, the
  rejection (the prediction replaces the measurement), the N-of-M rule with its exact
  first alarmed set, yaw wrapping; CUSUM on a scripted sequence with its exact fire tick,
  the saturation, the exclusion of an alarmed unit, the reset on clear; no gating:
  nothing;
* the CUSUM limit solves its run-length equation;
* threshold_scale and bad names;
* the in-process engine: every detector isolates a 1 m z step as z and stays nominal on
  60 s of paper-fault-free;
* ``gos`` builds the core's memory as before; the runner passes ``--detector`` on.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from companion import detectors
from companion.kernels import DET_CUSUM, DET_GATES, detector_step
from design.conventions import STATE_NAMES
from design.gains import load as load_gains
from design.lpv import scheduling_weights
from design.measurements import output_matrix
from shared.scenario import load_scenario, parse_scenario, scenario_path
from tools.inprocess import CoreFactory, InProcessLoop
from tools import metrics


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


# --------------------------------------------------------------------------- Kalman filters
def test_kalman_gains_solve_the_riccati_equation(paper_gains) -> None:
    """Per observer and vertex, on the filtered states (dense numpy, 1e-9 relative):
    ``P = Ad (P - P C' S^-1 C P) Ad' + Qd``, ``S = C P C' + Rn``, ``K = P C' S^-1``, the
    dead-reckoned states open loop, and the bank form ``Phi = Ad (I - K C)``,
    ``Gamma_y = Ad K``, ``T2 = 0``, ``W = diag(S_cc)^-1/2`` (vertex mean)."""
    g = paper_gains
    dt = g.sample_time_s
    sigma = {c["name"]: c["noise_std"] for c in g.channels}
    for o in g.observers[:3]:
        rec, K, S, P = detectors.kalman_observer(g, o)
        C = detectors._output_matrix(g, tuple(o.channels))
        Rn = np.diag([sigma[c] ** 2 for c in o.channels])
        dr = [STATE_NAMES.index(s) for s in o.dead_reckoned_states]
        ob = [i for i in range(12) if i not in dr]
        w = o.noise_input_weight or 1.0
        for i in range(len(g.vertices_rad)):
            Ad, _ = detectors._zoh(g.A[i], g.B[i], dt)
            Qc = g.R[i] @ g.R[i].T / w ** 2 + np.diag(detectors.Q_MODEL)
            Qd = detectors._van_loan(g.A[i], Qc, dt)
            A, Co, Q, Po = Ad[np.ix_(ob, ob)], C[:, ob], Qd[np.ix_(ob, ob)], P[i][np.ix_(ob, ob)]
            S_ref = Co @ Po @ Co.T + Rn
            riccati = A @ (Po - Po @ Co.T @ np.linalg.inv(S_ref) @ Co @ Po) @ A.T + Q
            assert _rel(riccati, Po) < 1e-9
            assert _rel(S[i], S_ref) < 1e-9
            K_ref = np.zeros((12, len(o.channels)))
            K_ref[ob] = Po @ Co.T @ np.linalg.inv(S_ref)
            assert _rel(K[i], K_ref) < 1e-9
            assert np.all(K[i][dr] == 0.0) and np.all(P[i][dr] == 0.0)
            assert _rel(rec.Phi[i], Ad @ (np.eye(12) - K[i] @ C)) < 1e-12
            assert _rel(rec.Gamma_y[i], Ad @ K[i]) < 1e-12
        assert np.all(rec.T2 == 0.0)
        np.testing.assert_allclose(np.diag(rec.W) ** -2,
                                   np.mean(np.diagonal(S, axis1=1, axis2=2), axis=0),
                                   rtol=1e-12)


def test_the_compiled_bank_runs_the_blended_kalman_predictor(paper_gains) -> None:
    """One correct + propagate of the Kalman bank (companion.kernels) equals
    ``z+ = sum_i mu_i(psi) (Ad_i (z + K_i (y - C z)) + Bd_i du)`` and its residual is the
    normalised innovation ``W (y - C z)`` (1e-9 relative)."""
    from companion.estimation import ObserverBank

    g = paper_gains
    kal = detectors.kalman_gains(g, bank=False)
    nominal = kal.observers[0]
    rng = np.random.default_rng(4)
    x0 = rng.normal(0.0, 0.3, 12)
    x0[3] = 0.7                                          # psi between two vertices
    bank = ObserverBank(kal, x0=x0)
    C = output_matrix(g.channel_names)
    y = C @ x0 + rng.normal(0.0, 0.05, C.shape[0])
    du = rng.normal(0.0, 0.2, 4)
    bank.correct(y)
    r = bank.residual[0].copy()
    np.testing.assert_allclose(r, nominal.W @ (y - C @ x0), rtol=1e-9, atol=1e-12)
    bank.propagate(du)
    mu = scheduling_weights(x0[3], g.vertices_rad, g.sigma_rad)
    z_ref = np.zeros(12)
    for i, m in enumerate(mu):
        Ad, Bd = detectors._zoh(g.A[i], g.B[i], g.sample_time_s)
        z_ref += m * (Ad @ (x0 + nominal.K[i] @ (y - C @ x0)) + Bd @ du)
    bank.correct(y)
    assert _rel(bank.xhat[0], z_ref) < 1e-9


# --------------------------------------------------------------------------- detector_step
def _tables(ny: int = 3, units=(0, 0, 1), yaw=(0, 0, 1), inv_s=(2.0, 4.0, 10.0),
            limit=(5.0, 5.0, 2.6), k: float = 0.0):
    params = np.zeros((3, ny))
    params[0], params[1], params[2] = inv_s, limit, k
    chan = np.array([units, [0, 1, 3], yaw], dtype=np.int64)
    return params, chan


def test_gate_test_ratio_rejection_and_n_of_m() -> None:
    params, chan = _tables()
    state, yo = np.zeros((2, 3)), np.empty(3)
    m, n_of = 5, 3
    ring = np.zeros((2, m + 2), dtype=np.int64)
    z = np.zeros(12)
    z[1], z[3] = 0.5, 0.1
    valid = np.ones(3, dtype=np.bool_)
    # channel 0: innovation 2 -> nu 4, ratio 16/25 (accepted); channel 1: 1.5 -> nu 6,
    # ratio 36/25 (rejected); channel 2 (yaw): y = psi + 2 pi + 0.2 -> nu 2, ratio 4/2.6^2
    y = np.array([2.0, 0.5 + 1.5, 0.1 + 2 * math.pi + 0.2])
    alarm = detector_step(y, valid, z, params, chan, state, ring, DET_GATES, n_of, True, yo)
    np.testing.assert_allclose(state[0], [4.0, 6.0, 2.0], rtol=1e-12)
    np.testing.assert_allclose(state[1], [16 / 25, 36 / 25, 4 / 2.6 ** 2], rtol=1e-12)
    assert yo[0] == y[0] and yo[2] == y[2]
    assert yo[1] == pytest.approx(z[1], abs=1e-15)       # rejected: the prediction
    assert alarm == 0 and ring[0, m + 1] == 1
    # unit 0 fails on sets 1, 2 (above), then passes once, fails again: alarmed at the
    # third failure in the last m = 5 sets, i.e. at set 4
    seq = [y, np.array([0.0, 0.5, 0.1]), y]
    alarms = [detector_step(v, valid, z, params, chan, state, ring, DET_GATES, n_of, True, yo)
              for v in seq]
    assert alarms == [0, 0, 1]
    # alarmed: every channel of unit 0 kept out, also the one within its gate
    assert yo[0] == pytest.approx(z[0]) and yo[1] == pytest.approx(z[1])
    assert yo[2] == y[2]
    # five passing sets clear the ring
    for _ in range(m):
        a = detector_step(np.array([0.0, 0.5, 0.1]), valid, z, params, chan, state, ring,
                          DET_GATES, n_of, True, yo)
    assert a == 0 and ring[0, m + 1] == 0


def test_gates_do_nothing_without_gating() -> None:
    params, chan = _tables()
    state, yo = np.zeros((2, 3)), np.empty(3)
    ring = np.zeros((2, 7), dtype=np.int64)
    y = np.array([100.0, 100.0, 3.0])
    for _ in range(10):
        a = detector_step(y, np.ones(3, dtype=np.bool_), np.zeros(12), params, chan, state,
                          ring, DET_GATES, 1, False, yo)
        assert a == 0
        np.testing.assert_array_equal(yo, y)


def test_cusum_fires_at_the_exact_tick_and_saturates() -> None:
    """|nu| = k + 1 every set: g = t after t sets, so with h = 4.5 it fires at the fifth."""
    k, h = 1.5, 4.5
    params, chan = _tables(inv_s=(1.0, 1.0, 1.0), limit=(h, h, h), k=k)
    state, yo = np.zeros((2, 3)), np.empty(3)
    ring = np.zeros((2, 3), dtype=np.int64)
    valid = np.ones(3, dtype=np.bool_)
    z = np.zeros(12)
    y = np.array([-(k + 1.0), 0.0, 0.0])          # unit 0 channel 0; |nu| counts
    fired = []
    for t in range(1, 13):
        a = detector_step(y, valid, z, params, chan, state, ring, DET_CUSUM, 1, True, yo)
        fired.append(a)
        assert state[1, 0] == min(float(t), 2 * h)    # saturated at 2 h
        assert state[1, 1] == 0.0 and state[1, 2] == 0.0
    assert fired.index(1) == 4 and all(f == 1 for f in fired[4:])
    assert yo[0] == 0.0 and yo[1] == 0.0                  # unit 0 kept out
    # the fault ends: |nu| = 0 lowers g by k a set, 9 -> 7.5 -> 6 -> 4.5 (= h: clear), reset
    quiet = np.zeros(3)
    got = [detector_step(quiet, valid, z, params, chan, state, ring, DET_CUSUM, 1, True, yo)
           for _ in range(3)]
    assert got == [1, 1, 0] and state[1, 0] == 0.0
    # a scripted sequence against the recursion in numpy
    rng = np.random.default_rng(1)
    nus = rng.normal(0.0, 2.0, 200)
    g, ref_fire, was = 0.0, None, False
    state[:] = 0.0
    ring[:] = 0
    got_fire = None
    for t, nu in enumerate(nus):
        g = min(max(0.0, g + abs(nu) - k), 2 * h)
        if ref_fire is None and g > h:
            ref_fire = t
        if was and not g > h:
            g = 0.0                                      # reset on clear
        was = g > h
        a = detector_step(np.array([nu, 0.0, 0.0]), valid, z, params, chan, state, ring,
                          DET_CUSUM, 1, True, yo)
        assert state[1, 0] == pytest.approx(g, rel=1e-12, abs=1e-12)
        if got_fire is None and a & 1:
            got_fire = t
    assert ref_fire is not None and got_fire == ref_fire


def test_cusum_limit_solves_its_run_length_equation() -> None:
    from scipy import integrate

    k, s = 1.5, 1.5
    h = detectors.cusum_limit(k, s, 3600.0, 0.004)
    theta = math.log(3600.0 / 0.004) / h
    # E exp(theta (|nu| - k)) = 1 for nu ~ N(0, s^2), by quadrature
    f = lambda x: 2 * math.exp(theta * (x - k)) * math.exp(-0.5 * (x / s) ** 2) / (  # noqa: E731
        s * math.sqrt(2 * math.pi))
    val, _ = integrate.quad(f, 0.0, 60.0)
    assert val == pytest.approx(1.0, rel=1e-8)
    with pytest.raises(ValueError, match="deadband"):
        detectors.cusum_limit(1.0, 1.5)


# --------------------------------------------------------------------------- set-up
def test_unknown_detector_names_the_choices(paper_gains) -> None:
    with pytest.raises(ValueError, match="gos, ekf-gates, cusum, kf-bank"):
        CoreFactory(paper_gains, "px4")
    with pytest.raises(ValueError, match="threshold_scale"):
        detectors.setup(paper_gains, "cusum", 0.0)


def test_threshold_scale_multiplies_every_threshold(paper_gains) -> None:
    base = detectors.setup(paper_gains, "gos")
    two = detectors.setup(paper_gains, "gos", 2.0, decision=base.decision)
    np.testing.assert_allclose(two.decision.thresholds, 2 * np.asarray(base.decision.thresholds))
    np.testing.assert_allclose(two.decision.config.mean_thresholds,
                               2 * np.asarray(base.decision.config.mean_thresholds))
    g1 = detectors.setup(paper_gains, "ekf-gates")
    g3 = detectors.setup(paper_gains, "ekf-gates", 3.0)
    tested = g1.chan[0] >= 0
    np.testing.assert_allclose(g3.params[1, tested], 3 * g1.params[1, tested])
    assert g1.params[1, list(paper_gains.channel_names).index("psi")] == 2.6
    c1 = detectors.setup(paper_gains, "cusum")
    c2 = detectors.setup(paper_gains, "cusum", 2.0)
    np.testing.assert_allclose(c2.params[1, tested], 2 * c1.params[1, tested])


# --------------------------------------------------------------------------- in process
def _z_step(duration_s: float = 14.0):
    path = scenario_path("paper-fault-free")
    text = path.read_text() + ('\n[[fault]]\nsensor = "z"\nkind = "bias"\nstart_s = 10.0\n'
                               'magnitude = 1.0\n')
    return parse_scenario(text, source=str(path)).with_overrides(duration_s=duration_s)


@pytest.fixture(scope="module")
def factories(paper_gains_path: Path) -> dict:
    g = load_gains(paper_gains_path)
    return {d: (g, CoreFactory(g, d)) for d in detectors.DETECTORS}


@pytest.mark.parametrize("detector", detectors.DETECTORS)
def test_every_detector_isolates_a_1m_z_step(detector: str, factories: dict) -> None:
    g, factory = factories[detector]
    sc = _z_step()
    res = InProcessLoop(sc, g, factory(np.asarray(sc.initial_estimate, float), True)).run()
    changes = metrics.changes_from_samples(res.t_s, res.state, res.sensor)
    before = [c for c in changes if c.t_s < 10.0]
    assert [c.state for c in before] == ["nominal"]
    first = next(c for c in changes if c.state == "isolated")
    assert first.sensor == "z" and 10.0 <= first.t_s < 10.5
    assert res.state[-1] == "isolated" and res.sensor[-1] == "z"


@pytest.mark.parametrize("detector", detectors.DETECTORS)
def test_every_detector_is_quiet_on_60s_fault_free(detector: str, factories: dict) -> None:
    g, factory = factories[detector]
    sc = load_scenario("paper-fault-free").with_overrides(duration_s=60.0)
    res = InProcessLoop(sc, g, factory(np.asarray(sc.initial_estimate, float), True)).run()
    assert set(res.state) == {"nominal"}


def test_gos_setup_builds_the_default_memory(paper_gains) -> None:
    """``detector="gos"`` is the core as it was: the same memory, placeholders for the rest."""
    from companion import core_kernels as ck
    from companion.decision import decision_from_gains

    dec = decision_from_gains(paper_gains)
    x0 = np.zeros(12)
    a = ck.build_memory(paper_gains, x0, True, dec)
    b = ck.build_memory(paper_gains, x0, True, dec,
                        detector=detectors.setup(paper_gains, "gos", 1.0, dec))
    for name, u, v in zip(ck.CoreMemory._fields, a, b):
        np.testing.assert_array_equal(u, v, err_msg=name)
    assert a.ints[ck.I_DETECTOR] == 0 and a.det_f.shape == (1,)


def test_the_runner_passes_the_detector_to_the_companion(tmp_path: Path,
                                                         paper_gains_path: Path) -> None:
    from tools import sitl

    cfg = sitl.SitlConfig(scenario="paper", run_dir=tmp_path / "r", gains=paper_gains_path,
                          detector="cusum")
    run = sitl.SitlRun(cfg)
    run.prepare_gains()
    argv = run.companion_argv()
    assert argv[argv.index("--detector") + 1] == "cusum"
    run_gos = sitl.SitlRun(sitl.SitlConfig(scenario="paper", run_dir=tmp_path / "g",
                                           gains=paper_gains_path))
    run_gos.prepare_gains()
    assert "--detector" not in run_gos.companion_argv()
    assert sitl.build_parser().parse_args(["--detector", "kf-bank"]).detector == "kf-bank"
    with pytest.raises(SystemExit):
        sitl.build_parser().parse_args(["--detector", "px4"])
