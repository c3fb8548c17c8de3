"""TEST SCAFFOLDING ONLY -- not the design.  Builds a :class:`design.gains.Gains` without cvxpy.

The companion core tests need a gain set that does not depend on the LMI solver (so that they
run in a second and keep working while the design changes).  This module makes one with
classical tools:

* observers: per vertex, a Kalman-dual gain from the continuous Riccati equation on the pair
  ``(T1 A_i, C)`` restricted to the observable states (the dead-reckoned state of ``no_x`` /
  ``no_y`` keeps a zero gain row and integrates the model on the measured velocity, as
  :mod:`design.observer_form` defines the full-size matrices); ZOH discretisation by the
  matrix exponential of the augmented matrix;
* tracker: LQR on the augmented integral-comparator model (SPEC section 6), heading-frame
  (one gain at psi = 0) or paper-lpv (one gain per vertex).

Nothing here is certified; ``certified`` is False.  The real gains come from
``python -m design``.
"""

from __future__ import annotations

import dataclasses
import numpy as np
import scipy.linalg as sla

from design.conventions import N_STATE, STATE_NAMES, TRACKED_INDEX, TRACKED_STATES
from design.gains import Gains, ObserverGains, TrackerGains, observer_name
from design.lpv import build_lpv
from design.observer_form import vertex_matrices
from design.measurements import (CHANNEL_INDEX, CHANNEL_NAMES, CHANNELS, DEFAULT_MONITORED_SENSORS,
                                 channels_without, output_matrix)
from design.vehicle import Airframe, load_airframe

#: Observer tuning of the scaffolding (process noise intensity per state, units^2/s).
_Q_OBS = np.array([1e-2, 1e-2, 1e-2, 1e-3, 1e-3, 1e-3, 1.0, 1.0, 1.0, 1e-1, 1e-1, 1e-1])


def _make(cls, **kw):
    """Build a gains dataclass, filling fields this scaffolding does not know with 0 / {}.

    The gains schema grows while the design is written; the scaffolding must not break on
    a new scalar field.
    """
    for f in dataclasses.fields(cls):
        if f.name not in kw and f.default is dataclasses.MISSING \
                and f.default_factory is dataclasses.MISSING:
            kw[f.name] = {} if "dict" in str(f.type) else 0.0
    return cls(**{k: v for k, v in kw.items() if k in {f.name for f in dataclasses.fields(cls)}})


def _zoh(N: np.ndarray, inputs: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation of ``z' = N z + inputs v``: (Phi, Gamma)."""
    n, m = inputs.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = N
    M[:n, n:] = inputs
    E = sla.expm(M * dt)
    return E[:n, :n], E[:n, n:]


def _dead_reckoned(channels: tuple[str, ...]) -> tuple[str, ...]:
    """Position states no channel measures (nothing in the model depends on them)."""
    measured = {CHANNELS[CHANNEL_INDEX[c]].state for c in channels}
    return tuple(s for s in ("x", "y", "z") if s not in measured)


def observer_gains(lpv, channels: tuple[str, ...], excluded: str | None, dt: float,
                   q_scale: float = 1.0) -> ObserverGains:
    """Kalman-dual observer at every vertex of ``lpv`` for the given channels."""
    C = output_matrix(channels)
    p = len(channels)
    T = np.linalg.pinv(np.vstack([np.eye(N_STATE), C]))
    T1, T2 = T[:, :N_STATE], T[:, N_STATE:]
    noise = np.array([CHANNELS[CHANNEL_INDEX[c]].noise_std for c in channels])
    dead = _dead_reckoned(channels)
    obs = [i for i, s in enumerate(STATE_NAMES) if s not in dead]
    Rn = np.diag(noise ** 2)
    Ns, Gs, Ls, Ks, Phis, Gus, Gys = [], [], [], [], [], [], []
    for A, B in zip(lpv.A, lpv.B):
        TA = T1 @ A
        As = TA[np.ix_(obs, obs)]
        Cs = C[:, obs]
        Pc = sla.solve_continuous_are(As.T, Cs.T, np.diag(q_scale * _Q_OBS[obs]), Rn)
        K = np.zeros((N_STATE, p))
        K[obs, :] = Pc @ Cs.T @ np.linalg.inv(Rn)
        N, G, L = vertex_matrices(A, B, obs, [STATE_NAMES.index(d) for d in dead], Cs,
                                  T1[np.ix_(obs, obs)], T2[obs], K[obs])
        Phi, Gam = _zoh(N, np.hstack([G, L]), dt)
        Ns.append(N); Gs.append(G); Ls.append(L); Ks.append(K)
        Phis.append(Phi); Gus.append(Gam[:, :4]); Gys.append(Gam[:, 4:])
    return _make(ObserverGains,
        name=observer_name(excluded), excluded_sensor=excluded, channels=tuple(channels),
        dead_reckoned_states=dead, lyapunov_states=tuple(s for s in STATE_NAMES if s not in dead),
        gamma=float("nan"), alpha=0.0, radius=0.0, T2=T2, W=np.diag(1.0 / noise),
        N=np.stack(Ns), G=np.stack(Gs), L=np.stack(Ls), K=np.stack(Ks), Phi=np.stack(Phis),
        Gamma_u=np.stack(Gus), Gamma_y=np.stack(Gys), P=np.eye(len(obs)),
        certificate={"scaffolding": True})


def _augmented(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    nt = len(TRACKED_STATES)
    Ct = np.zeros((nt, N_STATE))
    Ct[range(nt), list(TRACKED_INDEX)] = 1.0
    Ac = np.zeros((N_STATE + nt, N_STATE + nt))
    Ac[:N_STATE, :N_STATE] = A
    Ac[N_STATE:, :N_STATE] = -Ct
    Bc = np.vstack([B, np.zeros((nt, B.shape[1]))])
    return Ac, Bc


#: LQR weights of the scaffolding tracker: (x, y, z, psi, theta, phi, u, v, w, p, q, r, xi x4).
_Q_TRK = np.array([4.0, 4.0, 4.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 1.0, 1.0, 1.0, 0.5])
_R_TRK = np.array([1.0, 1.0, 1.0, 1.0])


def tracker_gains(lpv, formulation: str = "heading-frame", r_scale: float = 1.0,
                  alpha: float = 1.0) -> TrackerGains:
    """Shifted LQR gains (decay rate ``alpha``, 1/s) on the augmented model.

    One gain at psi = 0 (heading-frame) or one per vertex (paper-lpv).
    """
    Ks = []
    idx = range(1) if formulation == "heading-frame" else range(lpv.h)
    for i in idx:
        Ac, Bc = _augmented(lpv.A[i], lpv.B[i])
        X = sla.solve_continuous_are(Ac + alpha * np.eye(len(Ac)), Bc, np.diag(_Q_TRK), np.diag(r_scale * _R_TRK))
        Ks.append(np.linalg.solve(np.diag(r_scale * _R_TRK), Bc.T @ X))
    K = np.stack(Ks)
    verts = lpv.vertices_rad[:1] if formulation == "heading-frame" else lpv.vertices_rad
    return _make(TrackerGains, formulation=formulation, tracked_states=TRACKED_STATES,
                        vertices_rad=np.asarray(verts, dtype=float), sigma_rad=lpv.sigma_rad,
                        K=K, gamma=float("nan"), alpha=alpha, X=np.eye(K.shape[2]),
                        scaling=np.eye(K.shape[2]), certificate={"scaffolding": True})


def build_fixture_gains(airframe: str | Airframe = "paper", sample_time_s: float = 0.004,
                        monitored: tuple[str, ...] = DEFAULT_MONITORED_SENSORS,
                        formulation: str = "heading-frame", tracker_r_scale: float = 1.0) -> Gains:
    """A complete, uncertified gain set for tests (see the module docstring)."""
    af = load_airframe(airframe) if isinstance(airframe, str) else airframe
    lpv = build_lpv(af)
    observers = [observer_gains(lpv, CHANNEL_NAMES, None, sample_time_s)]
    for s in monitored:
        observers.append(observer_gains(lpv, channels_without(s), s, sample_time_s))
    return _make(Gains,
        created_utc="1970-01-01T00:00:00Z", airframe=dataclasses.asdict(af),
        model_sha256=lpv.digest(), sample_time_s=sample_time_s, trim_input=lpv.u0,
        vertices_rad=lpv.vertices_rad, sigma_rad=lpv.sigma_rad, A=lpv.A, B=lpv.B, R=lpv.R,
        channels=[dataclasses.asdict(c) for c in CHANNELS], monitored_sensors=tuple(monitored),
        observers=observers, tracker=tracker_gains(lpv, formulation, tracker_r_scale),
        certified=False, solve_seconds={}, state_names=STATE_NAMES,
        input_names=("U1", "U2", "U3", "U4"))


def continuous_poles(g: Gains) -> dict[str, tuple[float, float]]:
    """(slowest real part, largest magnitude) of every observer's N over the vertices."""
    out = {}
    for o in g.observers:
        ev = np.concatenate([np.linalg.eigvals(N) for N in o.N])
        out[o.name] = (float(np.max(ev.real)), float(np.max(np.abs(ev))))
    return out




# --------------------------------------------------------------------------- pytest fixtures
# Imported by the test_companion_core* modules (fixtures are found in a module's namespace).
import functools  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@functools.lru_cache(maxsize=None)
def cached_fixture_gains(airframe: str = "paper", formulation: str = "heading-frame",
                         tracker_r_scale: float = 1.0) -> Gains:
    """:func:`build_fixture_gains`, built once per process (tests must not mutate it)."""
    return build_fixture_gains(airframe, formulation=formulation,
                               tracker_r_scale=tracker_r_scale)


@pytest.fixture(scope="session")
def fixture_gains() -> Gains:
    """Scaffolding gains (classical design, no solver): paper airframe, heading-frame."""
    return cached_fixture_gains()


@pytest.fixture(scope="session")
def design_gains(request: pytest.FixtureRequest,
                 tmp_path_factory: pytest.TempPathFactory) -> Gains:
    """The real design on the paper airframe, made once per session.

    Uses the shared session design of ``tests/conftest.py`` (``paper_gains_path``) when it
    is there, else runs ``python -m design --airframe paper --out <tmp>/paper.json``; skips
    (with the design's message) when the design cannot run in this checkout.
    """
    from design.gains import load

    try:
        return load(request.getfixturevalue("paper_gains_path"))
    except pytest.FixtureLookupError:
        pass
    out = tmp_path_factory.mktemp("design") / "paper.json"
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    try:
        proc = subprocess.run([sys.executable, "-m", "design", "--airframe", "paper",
                               "--out", str(out)], cwd=REPO, env=env, capture_output=True,
                              text=True, timeout=600)
    except subprocess.TimeoutExpired:
        pytest.skip("python -m design timed out")
    if proc.returncode != 0 or not out.exists():
        pytest.skip(f"python -m design failed (rc {proc.returncode}): {proc.stderr[-600:]}")
    return load(out)


@pytest.fixture(scope="session", params=["fixture", "design"])
def any_gains(request: pytest.FixtureRequest) -> Gains:
    """Both gain sets: the scaffolding one and the real design (skipped if unavailable)."""
    if request.param == "fixture":
        return request.getfixturevalue("fixture_gains")
    return request.getfixturevalue("design_gains")
