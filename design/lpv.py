"""LPV model: hover linearisation at yaw vertices and the scheduling functions (paper eq. 4-5, 35).

The vertices are the Jacobians of :func:`design.vehicle.dynamics` at hover
(U1 = m g, theta = phi = 0, zero rates and velocities) for yaw angles ``psi_i``.  The models
are in deviations about the trim input u0 = (m g, 0, 0, 0).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from design.conventions import (IPHI, IPSI, IP, IQ, IR, ITHETA, IU, IV, IW, IX, IY, IZ,
                                N_INPUT, N_STATE, wrap_pi)
from design.vehicle import Airframe, dynamics

#: Default yaw vertices (rad): a full turn in four quarter steps, so that every heading lies
#: between two vertices (wrapped).  The paper uses h = 4 (Fig. 3).
#: Eight yaw vertices, every 45 deg (the paper uses four, every 90 deg: ``--vertices-deg 0 90
#: 180 270``).  The Gaussian blend of the vertex models rotates the horizontal dynamics by
#: ``sum mu_i Rot(psi_i)`` instead of ``Rot(psi)``: with four vertices that is off by up to
#: 0.32 (0.26 at the paper's 70 deg heading), and the tilts of a reference step then leave
#: model mismatch in the position residuals (fault-free alarms 0.8-1.1 s after the paper's
#: steps, 1.2 per hour); with eight, 0.086 (docs/fault-decision.md).
DEFAULT_VERTICES_RAD: tuple[float, ...] = tuple(math.radians(a) for a in
                                                (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0,
                                                 315.0))


def hover_state(psi: float = 0.0) -> np.ndarray:
    """Hover equilibrium state (12,) at yaw ``psi`` (rad), at the origin."""
    x = np.zeros(N_STATE)
    x[IPSI] = psi
    return x


def linearise(af: Airframe, psi: float) -> tuple[np.ndarray, np.ndarray]:
    """Analytic Jacobians (A (12x12), B (12x4)) of eq. 3 at hover with yaw ``psi`` (rad)."""
    g = af.gravity_m_s2
    m = af.mass_kg
    Ix, Iy, Iz = af.inertia_kg_m2
    kx, ky, kz = af.linear_drag_N_s_m
    kp, kq, kr = af.angular_drag_N_m_s_rad
    c, s = math.cos(psi), math.sin(psi)
    A = np.zeros((N_STATE, N_STATE))
    A[IX, IU] = A[IY, IV] = A[IZ, IW] = 1.0
    A[IPSI, IR] = A[ITHETA, IQ] = A[IPHI, IP] = 1.0
    # Hover coupling of tilt into horizontal acceleration: g Rot(psi) diag(1, -1).
    A[IU, ITHETA], A[IU, IPHI] = g * c, g * s
    A[IV, ITHETA], A[IV, IPHI] = g * s, -g * c
    A[IU, IU], A[IV, IV], A[IW, IW] = -kx / m, -ky / m, -kz / m
    A[IP, IP], A[IQ, IQ], A[IR, IR] = -kp / Ix, -kq / Iy, -kr / Iz
    B = np.zeros((N_STATE, N_INPUT))
    B[IW, 0] = 1.0 / m
    B[IP, 1] = af.arm_m / Ix
    B[IQ, 2] = af.arm_m / Iy
    B[IR, 3] = 1.0 / Iz
    return A, B


def finite_difference_jacobians(af: Airframe, x0: np.ndarray, u0: np.ndarray,
                                eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference Jacobians of :func:`design.vehicle.dynamics` at (x0, u0)."""
    A = np.zeros((N_STATE, N_STATE))
    B = np.zeros((N_STATE, N_INPUT))
    for j in range(N_STATE):
        dx = np.zeros(N_STATE)
        dx[j] = eps
        A[:, j] = (dynamics(x0 + dx, u0, af) - dynamics(x0 - dx, u0, af)) / (2 * eps)
    for j in range(N_INPUT):
        du = np.zeros(N_INPUT)
        du[j] = eps
        B[:, j] = (dynamics(x0, u0 + du, af) - dynamics(x0, u0 - du, af)) / (2 * eps)
    return A, B


def paper_disturbance_matrix() -> np.ndarray:
    """Paper's R = [1, 0, ..., 0]^T (12x1): d enters x' directly."""
    R = np.zeros((N_STATE, 1))
    R[IX, 0] = 1.0
    return R


#: The paper scenario's disturbance process (d uniform in [-0.5, 0.5] m/s, a new sample every
#: 1 ms, through R = e1): the default the design states in the gains file, as R = e1 is the
#: default matrix.  Keys of the scenario format's ``[disturbance]`` (shared.scenario).
PAPER_DISTURBANCE: dict[str, float | str] = {"kind": "uniform", "amplitude": 0.5,
                                              "rate_hz": 1000, "correlation_time_s": 0.0}
DISTURBANCE_KINDS: tuple[str, ...] = ("none", "uniform", "gaussian")


def check_disturbance(d: dict) -> dict:
    """A disturbance process record (``PAPER_DISTURBANCE``'s keys), checked; ValueError
    naming the key otherwise.  Returns a normalised copy (floats, int rate)."""
    if not isinstance(d, dict):
        raise ValueError(f"disturbance: expected an object, got {d!r}")
    unknown = set(d) - set(PAPER_DISTURBANCE)
    if unknown:
        raise ValueError(f"disturbance: unknown keys {sorted(unknown)} (expected "
                         f"{sorted(PAPER_DISTURBANCE)})")
    out = {**PAPER_DISTURBANCE, **d}
    if out["kind"] not in DISTURBANCE_KINDS:
        raise ValueError(f"disturbance.kind: {out['kind']!r} is not one of {DISTURBANCE_KINDS}")
    for k in ("amplitude", "correlation_time_s"):
        v = out[k]
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"disturbance.{k}: must be a finite number >= 0, got {v!r}")
        out[k] = float(v)
    r = out["rate_hz"]
    if not (isinstance(r, (int, float)) and float(r).is_integer() and r > 0):
        raise ValueError(f"disturbance.rate_hz: must be a positive integer, got {r!r}")
    out["rate_hz"] = int(r)
    return out


def default_sigma(vertices_rad: tuple[float, ...] | np.ndarray) -> float:
    """Width (rad) of the Gaussian scheduling functions: half the smallest vertex spacing."""
    v = np.sort(np.asarray(vertices_rad, dtype=float))
    if v.size == 1:
        return math.pi
    gaps = np.diff(np.concatenate([v, [v[0] + 2 * math.pi]]))
    return float(0.5 * np.min(gaps[gaps > 1e-9]))


def scheduling_weights(psi: float, vertices_rad: np.ndarray, sigma_rad: float) -> np.ndarray:
    """Normalised Gaussian weights mu_i(psi) (eq. 35 and eq. 5), yaw differences wrapped.

    ``mu_i = exp(-((wrap(psi - psi_i)) / sigma)^2 / 2) / sum_j (...)``; non-negative, sum 1.
    """
    d = wrap_pi(psi - np.asarray(vertices_rad, dtype=float))
    z = -0.5 * (d / sigma_rad) ** 2
    w = np.exp(z - z.max())  # shift before exp: never all zero, whatever psi is
    return w / w.sum()


@dataclass(frozen=True)
class LPVModel:
    """Vertices of the hover LPV model (eq. 4), in deviations about ``u0``."""

    vertices_rad: np.ndarray      # (h,)
    sigma_rad: float
    A: np.ndarray                 # (h, 12, 12)
    B: np.ndarray                 # (h, 12, 4)
    R: np.ndarray                 # (h, 12, nd)
    u0: np.ndarray                # (4,)

    @property
    def h(self) -> int:
        return len(self.vertices_rad)

    def weights(self, psi: float) -> np.ndarray:
        return scheduling_weights(psi, self.vertices_rad, self.sigma_rad)

    def digest(self) -> str:
        """SHA-256 over the vertex matrices (identifies the model a gains file came from)."""
        h = hashlib.sha256()
        for arr in (self.vertices_rad, np.array([self.sigma_rad]), self.A, self.B, self.R, self.u0):
            h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
        return h.hexdigest()


def build_lpv(af: Airframe, vertices_rad: tuple[float, ...] | np.ndarray = DEFAULT_VERTICES_RAD,
              sigma_rad: float | None = None, R: np.ndarray | None = None) -> LPVModel:
    """Linearise at each yaw vertex and stack the result."""
    v = np.asarray(vertices_rad, dtype=float)
    AB = [linearise(af, float(p)) for p in v]
    R = paper_disturbance_matrix() if R is None else np.asarray(R, dtype=float)
    return LPVModel(
        vertices_rad=v,
        sigma_rad=default_sigma(v) if sigma_rad is None else float(sigma_rad),
        A=np.stack([a for a, _ in AB]),
        B=np.stack([b for _, b in AB]),
        R=np.stack([R for _ in v]),
        u0=af.trim_input(),
    )
