"""Independent certificate check of a gain set (numpy + scipy; never the solver).

Run after every synthesis and on its own (``python -m design verify GAINS``).  Everything is
recomputed from the matrices in the gains file, whatever status the solver reported:

Observers, for each vertex i, on the feedback states S (the dead-reckoned ones excluded):

1. structure: ``T1 + T2 C = I``; ``N = T1 A - K C``, ``L = K + N T2``, ``G = T1 B`` and the
   discrete matrices equal the ZOH of (N, G, L) at the sample time;
2. LMIs: with ``Phi_i = P K_i`` the H-infinity LMI (paper eq. 18 with the noise channel, its
   ``[C, 0, 0, -I]`` row Schur-complemented as the synthesis writes it: exact, since the
   ``-I`` block is exact), the decay-rate LMI and the disk LMI have largest eigenvalue below
   ``-margin * scale``, ``scale`` being the norm of the matrix (at least 1);
   ``margin`` is :data:`design.synthesis.REQUIRED_MARGIN`, 100 times the solver's
   feasibility tolerance, so no point passes or fails by the solver's rounding;
3. poles of the blended error matrix ``sum mu_i(psi) N_i`` at the vertices and at
   ``samples`` interior headings: ``Re <= -alpha`` and ``|lambda| <= radius`` (tolerance
   ``pole_tol``);
4. discrete: ``Phi_i^T P Phi_i - P < 0`` at every vertex, which by convexity proves every blend
   ``sum mu_i Phi_i`` the companion runs is stable with the common P; and the spectral radius
   of the blends at the sampled headings is below 1.

Tracker:

1. the input matrices ``B_ci`` are equal at every vertex (so the vertex conditions are
   sufficient, no cross terms);
2. Corollary 4.1 LMI (with the input weight) and the disk LMI, recomputed with
   ``Xi_i = K_i X``; for a block with a noise-to-input bound (``tracker.certificate
   ["input_bound"]``, issue 16, :class:`design.synthesis.InputBound`) the input-bound LMI
   ``[[nu^2 I, Xi], [Xi^T, 2X - Sigma]] > 0``, the step LMIs, the decay LMI with the weighted
   disturbance where the block had the quiet objective, and ``K Sigma K^T`` per input directly
   (figure ``input_noise_std``, must be below ``nu``);
3. continuous closed-loop poles at sampled headings in the region (``heading-frame``: the full
   turn, with the yaw-rotated model; ``paper-lpv``: the span of its vertices);
4. discrete closed loop as the companion runs it (plant ZOH at dt, forward-Euler integrator):
   spectral radius below 1 at every sampled heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla

from design.conventions import N_STATE, STATE_INDEX
from design.gains import Gains, ObserverGains, TrackerGains, heading_transform
from design.lpv import linearise, scheduling_weights
from design.measurements import output_matrix
from design.observer_form import vertex_matrices
# numpy only: synthesis imports cvxpy lazily
from design.synthesis import REQUIRED_MARGIN, decoupled_blocks, lmi_extremes
from design.vehicle import airframe_from_dict

DEFAULT_MARGIN = REQUIRED_MARGIN   # LMI strictness demanded, relative to the matrix norm
DEFAULT_POLE_TOL = 1.0e-6    # relative tolerance on the pole region
DEFAULT_SAMPLES = 72         # interior headings checked (every 5 deg of a full turn)
DEFAULT_STRUCT_TOL = 1.0e-8


@dataclass
class Check:
    """Result of certifying one observer or the tracker."""

    name: str
    passed: bool = True
    failures: list[str] = field(default_factory=list)
    figures: dict[str, float] = field(default_factory=dict)

    def fail(self, msg: str) -> None:
        self.passed = False
        self.failures.append(msg)

    def as_dict(self) -> dict[str, Any]:
        return {"passed": self.passed, "failures": list(self.failures), **self.figures}


def _lmax(M: np.ndarray) -> tuple[float, float]:
    """(largest eigenvalue, its value relative to the norm of M) of the symmetric part."""
    lm, margin = lmi_extremes(M)
    return lm, -margin


def _shortfall(lm: float, rel: float, margin: float) -> str:
    """Why an LMI fails: not negative definite at all, or not by the required margin."""
    if lm >= 0:
        return (f"not negative definite (largest eigenvalue {lm:.3e}, {rel:.3e} of its "
                f"scale)")
    return (f"negative definite with too little margin: relative margin {-rel:.3e} < "
            f"required {margin:.0e} (largest eigenvalue {lm:.3e})")


def _pinv_T(C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = C.shape[1]
    T = np.linalg.pinv(np.vstack([np.eye(n), C]))
    return T[:, :n], T[:, n:]


def _zoh(N: np.ndarray, G: np.ndarray, L: np.ndarray, dt: float):
    n, m, p = N.shape[0], G.shape[1], L.shape[1]
    M = np.zeros((n + m + p, n + m + p))
    M[:n, :n], M[:n, n:n + m], M[:n, n + m:] = N, G, L
    E = sla.expm(M * dt)
    return E[:n, :n], E[:n, n:n + m], E[:n, n + m:]


def _headings(vertices: np.ndarray, samples: int, span_only: bool) -> np.ndarray:
    if span_only and len(vertices) > 1:
        lo, hi = float(np.min(vertices)), float(np.max(vertices))
        grid = np.linspace(lo, hi, samples + 1)
    else:
        grid = np.linspace(-math.pi, math.pi, samples, endpoint=False)
    return np.unique(np.concatenate([grid, vertices]))


def _observer_blocks(g: Gains, o: ObserverGains, S: list[int], Cs: np.ndarray, P: np.ndarray,
                     ck: Check) -> list[tuple[list[int], list[int]]]:
    """Decoupled blocks of an observer (indices into S, and the channels of each), as the
    synthesis splits it; fails ``ck`` when P, the gains or the stored matrices couple two
    blocks (the per-block LMIs would then not be the whole LMI)."""
    As = g.A[:, S][:, :, S]
    blocks = decoupled_blocks(As, Cs, np.transpose(g.R[:, S], (0, 2, 1)))
    n, p = len(S), Cs.shape[0]
    smask, cmask = np.zeros((n, n), bool), np.zeros((n, p), bool)
    out = []
    for blk in blocks:
        rows = [k for k in range(p) if np.any(Cs[k, blk] != 0)]
        smask[np.ix_(blk, blk)] = True
        cmask[np.ix_(blk, rows)] = True
        out.append((blk, rows))
    scale = max(1.0, float(np.abs(P).max()))
    off_p = float(np.abs(P[~smask]).max()) if np.any(~smask) else 0.0
    off_k = max((float(np.abs(o.K[i][S][~cmask]).max()) if np.any(~cmask) else 0.0)
                for i in range(len(o.K)))
    ck.figures["off_block_coupling"] = max(off_p / scale, off_k)
    if off_p > 1e-12 * scale or off_k > 0:
        ck.fail(f"P or K couples decoupled blocks (largest off-block entry P {off_p:.2e}, "
                f"K {off_k:.2e})")
    return out


def certify_observer(g: Gains, o: ObserverGains, *, margin: float = DEFAULT_MARGIN,
                     pole_tol: float = DEFAULT_POLE_TOL, samples: int = DEFAULT_SAMPLES,
                     noise_std: np.ndarray | None = None) -> Check:
    """Certify one observer of a gain set (see the module docstring for what is checked)."""
    ck = Check(o.name)
    S = [STATE_INDEX[s] for s in o.lyapunov_states]
    D = [STATE_INDEX[s] for s in o.dead_reckoned_states]
    C = output_matrix(o.channels)
    Cs = C[:, S]
    h = len(g.vertices_rad)
    dt = g.sample_time_s
    T1, T2 = _pinv_T(Cs)
    err = np.abs(T1 + T2 @ Cs - np.eye(len(S))).max()
    ck.figures["t1_t2c_error"] = float(err)
    if err > DEFAULT_STRUCT_TOL:
        ck.fail(f"T1 + T2 C differs from I by {err:.2e}")
    if np.abs(o.T2[S] - T2).max() > DEFAULT_STRUCT_TOL or (D and np.abs(o.T2[D]).max() > 0):
        ck.fail("stored T2 is not pinv([I; C]) of the observer's channels")
    P = 0.5 * (o.P + o.P.T)
    if np.linalg.eigvalsh(P)[0] <= 0:
        ck.fail("P is not positive definite")
    if noise_std is None:
        noise_std = np.array([c["noise_std"] for c in g.channels
                              if c["name"] in o.channels])
        order = [c["name"] for c in g.channels if c["name"] in o.channels]
        noise_std = noise_std[[order.index(c) for c in o.channels]]
    Sv = o.noise_input_weight * np.diag(noise_std)
    gam2 = o.gamma ** 2
    worst = -np.inf
    worst_rel = -np.inf
    Ns_list, Phis = [], []
    struct_err = 0.0
    worst_disc = -np.inf
    blocks = _observer_blocks(g, o, S, Cs, P, ck)
    for i in range(h):
        A, B, R = g.A[i], g.B[i], g.R[i]
        As, Rs = A[np.ix_(S, S)], R[S]
        Ks = o.K[i][S]
        # structure of the stored full-size matrices (design.observer_form's definition)
        N_ref, G_ref, L_ref = vertex_matrices(A, B, S, D, Cs, T1, T2, Ks)
        Ns = N_ref[np.ix_(S, S)]                  # T1 A_SS - K C_S
        Ns_list.append(Ns)
        Phi, Gu, Gy = _zoh(N_ref, G_ref, L_ref, dt)
        for name, mine, theirs in (("N", N_ref, o.N[i]), ("G", G_ref, o.G[i]),
                                   ("L", L_ref, o.L[i]), ("Phi", Phi, o.Phi[i]),
                                   ("Gamma_u", Gu, o.Gamma_u[i]), ("Gamma_y", Gy, o.Gamma_y[i])):
            e = float(np.abs(mine - theirs).max() / max(1.0, np.abs(mine).max()))
            struct_err = max(struct_err, e)
            if e > 1e-7:
                ck.fail(f"vertex {i}: stored {name} differs from its definition by {e:.2e}")
        Phis.append(Phi[np.ix_(S, S)])
        # LMIs with Phi_i = P K_i, per decoupled block (each LMI relative to its own scale;
        # the structure checked above makes the whole LMI the direct sum of the blocks')
        Phi_s = Phis[-1]
        for blk, rows in blocks:
            Pb, Nb, Ab = P[np.ix_(blk, blk)], Ns[np.ix_(blk, blk)], As[np.ix_(blk, blk)]
            Cb, T1b, T2b = Cs[np.ix_(rows, blk)], T1[np.ix_(blk, blk)], T2[np.ix_(blk, rows)]
            Rb, Svb = Rs[blk], Sv[np.ix_(rows, rows)]
            PN = Pb @ Nb
            He = PN + PN.T
            PL = Pb @ (Ks[np.ix_(blk, rows)] @ (np.eye(len(rows)) - Cb @ T2b) + T1b @ Ab @ T2b)
            nd, pb = Rb.shape[1], len(rows)
            Z = np.zeros
            H = np.block([
                [He + Cb.T @ Cb, Pb @ T1b @ Rb, -PL @ Svb],
                [(Pb @ T1b @ Rb).T, -gam2 * np.eye(nd), Z((nd, pb))],
                [-(PL @ Svb).T, Z((pb, nd)), -gam2 * np.eye(pb)],
            ])
            where = f"vertex {i}, block {[o.lyapunov_states[j] for j in blk]}"
            for label, M in (("hinf", H), ("decay", He + 2 * o.alpha * Pb),
                             ("disk", np.block([[-o.radius * Pb, PN],
                                                [PN.T, -o.radius * Pb]]))):
                lm, rel = _lmax(M)
                worst, worst_rel = max(worst, lm), max(worst_rel, rel)
                if rel > -margin:
                    ck.fail(f"{where}: {label} LMI {_shortfall(lm, rel, margin)}")
            # discrete common Lyapunov function
            Phib = Phi_s[np.ix_(blk, blk)]
            lm, rel = _lmax(Phib.T @ Pb @ Phib - Pb)
            worst_disc = max(worst_disc, lm)
            if rel > -margin:
                ck.fail(f"{where}: discrete Lyapunov condition Phi^T P Phi - P "
                        f"{_shortfall(lm, rel, margin)}")
    ck.figures["max_discrete_lyapunov_eig"] = worst_disc
    ck.figures["structure_error"] = struct_err
    ck.figures["max_lmi_eig"] = worst
    ck.figures["max_lmi_eig_rel"] = worst_rel
    ck.figures["min_margin"] = -worst_rel
    ck.figures["required_margin"] = margin
    # poles over the heading circle
    psis = _headings(g.vertices_rad, samples, span_only=False)
    re_max, re_min, abs_max, rho_max = -np.inf, np.inf, 0.0, 0.0
    for psi in psis:
        mu = scheduling_weights(float(psi), g.vertices_rad, g.sigma_rad)
        ev = np.linalg.eigvals(np.tensordot(mu, np.stack(Ns_list), axes=1))
        re_max, re_min = max(re_max, ev.real.max()), min(re_min, ev.real.min())
        abs_max = max(abs_max, np.abs(ev).max())
        rho = np.abs(np.linalg.eigvals(np.tensordot(mu, np.stack(Phis), axes=1))).max()
        rho_max = max(rho_max, rho)
    ck.figures.update(max_pole_real=float(re_max), min_pole_real=float(re_min),
                      max_pole_abs=float(abs_max), discrete_spectral_radius=float(rho_max),
                      headings_checked=int(len(psis)), max_gain=float(np.abs(o.K).max()))
    if re_max > -o.alpha * (1 - pole_tol):
        ck.fail(f"a pole has real part {re_max:.4g} > -alpha = {-o.alpha}")
    if abs_max > o.radius * (1 + pole_tol):
        ck.fail(f"a pole has magnitude {abs_max:.4g} > radius {o.radius}")
    if rho_max >= 1.0:
        ck.fail(f"discrete update unstable: spectral radius {rho_max:.6f}")
    return ck


def _gains_airframe(g: Gains):
    """The airframe a gain set was designed for (its parameters are in the file)."""
    return airframe_from_dict({k: v for k, v in g.airframe.items() if k != "sha256"},
                              source="gains airframe")


def _augmented_at(af, psi: float, tracked: tuple[str, ...], R0: np.ndarray):
    """Hover (A, B) at yaw ``psi`` and the integral-comparator (A_c, B_c, R_c, C_t)."""
    nt = len(tracked)
    Ct = np.zeros((nt, N_STATE))
    for k, s in enumerate(tracked):
        Ct[k, STATE_INDEX[s]] = 1.0
    A, B = linearise(af, float(psi))
    Ac = np.block([[A, np.zeros((N_STATE, nt))], [-Ct, np.zeros((nt, nt))]])
    Bc = np.vstack([B, np.zeros((nt, B.shape[1]))])
    Rc = np.vstack([R0, np.zeros((nt, R0.shape[1]))])
    return A, B, Ac, Bc, Rc, Ct


def _tracker_models(g: Gains, t: TrackerGains, psis: np.ndarray):
    """Closed-loop continuous matrices at each heading, as the companion applies the gains."""
    af = _gains_airframe(g)
    out = []
    for psi in psis:
        A, B, Ac, Bc, _, Ct = _augmented_at(af, float(psi), t.tracked_states, g.R[0])
        if t.formulation == "heading-frame":
            K = t.K[0] @ heading_transform(float(psi))
        else:
            mu = scheduling_weights(float(psi), t.vertices_rad, t.sigma_rad)
            K = np.tensordot(mu, t.K, axes=1)
        out.append((A, B, Ac, Bc, Ct, K))
    return out


def certify_tracker(g: Gains, *, margin: float = DEFAULT_MARGIN,
                    pole_tol: float = DEFAULT_POLE_TOL, samples: int = DEFAULT_SAMPLES) -> Check:
    """Certify the tracker of a gain set (see the module docstring)."""
    t = g.tracker
    ck = Check("tracker")
    af = _gains_airframe(g)
    verts = np.asarray(t.vertices_rad)
    # LMIs are checked in the design coordinates x~ = Sm x_c (a congruence: same signs, but
    # the conditioning the solver saw rather than the SI one).
    Sm = t.scaling
    Smi = np.linalg.inv(Sm)
    X = Sm @ (0.5 * (t.X + t.X.T)) @ Sm.T
    if np.linalg.eigvalsh(X)[0] <= 0:
        ck.fail("X is not positive definite")
    rho_in, radius = t.input_weight, t.radius
    nt = len(t.tracked_states)
    worst, worst_rel = -np.inf, -np.inf
    raw = [_augmented_at(af, float(psi), t.tracked_states, g.R[0])[2:5] for psi in verts]
    Bs = [bc for _, bc, _ in raw]
    Acs = np.stack([Sm @ ac @ Smi for ac, _, _ in raw])
    Bcs = np.stack([Sm @ bc for _, bc, _ in raw])
    Rcs = np.stack([Sm @ rc for _, _, rc in raw])
    # The design is block-diagonal over the decoupled blocks of the augmented model; recompute
    # them here and check that X and K respect them before checking each block's LMIs.
    blocks = decoupled_blocks(np.stack([ac for ac, _, _ in raw]),
                              np.transpose(np.stack(Bs), (0, 2, 1)), raw[0][2].T)
    n = X.shape[0]
    mask = np.zeros((n, n), dtype=bool)
    for blk in blocks:
        mask[np.ix_(blk, blk)] = True
    off = float(np.abs(X[~mask]).max()) if np.any(~mask) else 0.0
    if off > 1e-9 * max(1.0, float(np.abs(X).max())):
        ck.fail(f"X couples decoupled blocks (largest off-block entry {off:.2e})")
    # issue 16: the noise-to-input bound of each block (design.synthesis.InputBound), if the
    # design had one; its blocks replace Corollary 4.1 by the decay LMI with the weighted
    # disturbance and add the input-bound and step LMIs
    names = list(STATE_INDEX) + [f"xi_{s}" for s in t.tracked_states]
    bounds = {tuple(b["states"]): b for b in (t.certificate.get("input_bound") or [])}
    w_d = float(t.certificate.get("disturbance_weight", 1.0))
    if bounds:
        ck.figures["input_bound_blocks"] = len(bounds)
    for blk in blocks:
        inputs = [k for k in range(Bcs.shape[2]) if np.any(Bcs[:, blk, k] != 0)]
        Xb = X[np.ix_(blk, blk)]
        Smi_b = Smi[np.ix_(blk, blk)]
        Sm_b = Sm[np.ix_(blk, blk)]
        ib = bounds.get(tuple(names[j] for j in blk))
        if bounds and ib is None:
            ck.fail(f"block {[names[j] for j in blk]} has no input bound in the file")
        quiet = ib is not None and ib.get("objective", "quiet") == "quiet"
        disturbed = bool(np.any(np.abs(Rcs[:, blk]) > 0)) and not quiet
        for i in range(len(verts)):
            Ab = Acs[i][np.ix_(blk, blk)]
            Bb = Bcs[i][np.ix_(blk, inputs)]
            Rb = Rcs[i][blk]
            Kt = (t.K[i] @ Smi)[np.ix_(inputs, blk)]
            Xi = Kt @ Xb
            AX = Ab @ Xb - Bb @ Xi
            Zi = AX + AX.T
            Zd = Zi + 2 * t.alpha * Xb
            if quiet:
                Zd = Zd + w_d ** 2 * Rb @ Rb.T
            checks = [("decay", Zd)]
            if ib is not None:
                Ss = Sm_b @ np.diag(np.asarray(ib["noise_std"], float) ** 2) @ Sm_b.T
                lam = float(np.linalg.eigvalsh(Ss)[-1])
                nu = float(ib["nu"])
                Xn = Xi / (nu * math.sqrt(lam))
                checks.append(("input bound", -np.block([[np.eye(len(inputs)), Xn],
                                                          [Xn.T, (2 * Xb - Ss) / lam]])))
                if i == 0:
                    for k, x0 in enumerate(ib.get("steps") or []):
                        x0s = ((Sm_b @ np.asarray(x0, float)).reshape(-1, 1)
                               * (math.sqrt(2.0) * nu / float(ib["u_bar"])) / math.sqrt(lam))
                        checks.append((f"step {k} ellipsoid",
                                       -np.block([[np.ones((1, 1)), x0s.T], [x0s, Xb / lam]])))
                    # what the LMI implies, computed directly: std of K e per input <= nu
                    Kb = t.K[i][np.ix_(inputs, blk)]
                    sd = float(np.sqrt(np.max(np.diag(
                        Kb @ np.diag(np.asarray(ib["noise_std"], float) ** 2) @ Kb.T))))
                    ck.figures.setdefault("input_noise_std", {})[
                        "/".join(ib["inputs"])] = sd
                    if sd > nu * (1 + 1e-9):
                        ck.fail(f"block {ib['states']}: input noise std {sd:.4g} > bound {nu:.4g}")
            if disturbed:
                Zo = np.vstack([Smi_b @ Xb, -rho_in * Xi]) if rho_in > 0 else Smi_b @ Xb
                nz = Zo.shape[0]
                checks.append(("corollary 4.1", np.block([
                    [Zi + Rb @ Rb.T + 2 * t.alpha * Xb, Zo.T], [Zo, -t.gamma ** 2 * np.eye(nz)]])))
            if radius > 0:
                checks.append(("disk", np.block([[-radius * Xb, AX], [AX.T, -radius * Xb]])))
            for label, Mx in checks:
                lm, rel = _lmax(Mx)
                worst, worst_rel = max(worst, lm), max(worst_rel, rel)
                if rel > -margin:
                    ck.fail(f"vertex {i}, block {blk}: {label} LMI "
                            f"{_shortfall(lm, rel, margin)}")
    b_err = max(float(np.abs(b - Bs[0]).max()) for b in Bs)
    ck.figures["input_matrix_spread"] = b_err
    if b_err > 1e-12:
        ck.fail(f"B_ci differ between vertices by {b_err:.2e}: vertex LMIs are not sufficient")
    ck.figures.update(max_lmi_eig=worst, max_lmi_eig_rel=worst_rel, min_margin=-worst_rel,
                      required_margin=margin)
    span_only = t.formulation != "heading-frame"
    psis = _headings(verts, samples, span_only=span_only)
    dt = g.sample_time_s
    re_max, re_min, abs_max, rho_max = -np.inf, np.inf, 0.0, 0.0
    for A, B, Ac, Bc, Ct, K in _tracker_models(g, t, psis):
        ev = np.linalg.eigvals(Ac - Bc @ K)
        re_max, re_min = max(re_max, ev.real.max()), min(re_min, ev.real.min())
        abs_max = max(abs_max, np.abs(ev).max())
        # discrete loop the companion runs: ZOH plant, forward-Euler integrator
        M = np.zeros((N_STATE + B.shape[1], N_STATE + B.shape[1]))
        M[:N_STATE, :N_STATE], M[:N_STATE, N_STATE:] = A, B
        E = sla.expm(M * dt)
        Ad, Bd = E[:N_STATE, :N_STATE], E[:N_STATE, N_STATE:]
        Acl = np.block([[Ad, np.zeros((N_STATE, nt))], [-dt * Ct, np.eye(nt)]])
        Acl = Acl - np.vstack([Bd, np.zeros((nt, B.shape[1]))]) @ K
        rho_max = max(rho_max, float(np.abs(np.linalg.eigvals(Acl)).max()))
    ck.figures.update(max_pole_real=float(re_max), min_pole_real=float(re_min),
                      max_pole_abs=float(abs_max), discrete_spectral_radius=rho_max,
                      headings_checked=int(len(psis)), max_gain=float(np.abs(t.K).max()),
                      heading_range_rad=[float(psis.min()), float(psis.max())])
    if re_max > -t.alpha * (1 - pole_tol):
        ck.fail(f"a closed-loop pole has real part {re_max:.4g} > -alpha = {-t.alpha}")
    if radius > 0 and abs_max > radius * (1 + pole_tol):
        ck.fail(f"a closed-loop pole has magnitude {abs_max:.4g} > radius {radius}")
    if rho_max >= 1.0:
        ck.fail(f"discrete closed loop unstable: spectral radius {rho_max:.6f}")
    return ck


def certify(g: Gains, **kw) -> dict[str, Check]:
    """Certify every observer and the tracker; keys are observer names and ``tracker``."""
    out = {o.name: certify_observer(g, o, **kw) for o in g.observers}
    out["tracker"] = certify_tracker(g, **{k: v for k, v in kw.items() if k != "noise_std"})
    return out
