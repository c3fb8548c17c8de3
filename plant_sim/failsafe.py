"""The plant's own command-loss failsafe: a closed-loop hold, a controlled descent, a landing.

What an autopilot does when its offboard computer goes silent (PX4: after ``COM_OF_LOSS_T``
the action of ``COM_OBL_ACT`` / ``COM_OBL_RC_ACT``, e.g. Land mode, which descends at
``MPC_LAND_SPEED``, default 0.7 m/s, and disarms after landing): here the plant is the
autopilot, and it flies from its *own true state* (no estimator between them).  Used by
:func:`plant_sim.link.run_realtime` once no valid command has come for
``command_loss_timeout_s``; the companion's next valid command ends it (the plant applies it
as it comes: the failsafe leaves the vehicle level and slow, so nothing is to be blended).

Phases (time ``t`` since the failsafe started, s):

* ``PHASE_HOLD`` (``t < hold_s``): attitude hold (phi, theta -> 0, psi held at its value at
  entry), horizontal velocity damped, altitude held at its value at entry;
* ``PHASE_DESCEND``: the same, with a descent at ``descend_rate_m_s`` above
  ``slow_height_m`` over the ground, slowing linearly to ``land_rate_m_s`` at the ground;
* ``PHASE_LANDED``: from the first ground contact (the plant's contact flag
  ``st[S_CONTACT]``, :mod:`plant_sim.kernels`) or after ``descend_s`` of descent (a last
  resort: no ground under the vehicle), the motors go to their minimum and stay there.

Control law (state ``x`` in :data:`design.conventions.STATE_NAMES` order, SI, ENU world /
FLU body; ``x, y, z, psi, theta, phi, u, v, w, p, q, r``):

* vertical: ``w_ref = k_z (z_hold - z)`` (hold, clipped to +-descend_rate) or
  ``-rate(h)`` (descent, ``h = z - z_ground``); ``a_z = k_w (w_ref - w)`` clipped to
  +-``A_Z_MAX``; ``U1 = m (g + a_z + (k_drag_z / m) w) / max(cos(theta) cos(phi), 0.5)`` (N).
  With ``k_z = 1 /s``, ``k_w = 2 /s``: ``z'' + k_w z' + k_w k_z z = 0``, poles
  ``-1 +- 1j`` (omega_n 1.41 rad/s, damping 0.71), the same for every airframe (the loop is
  in accelerations; the airframe enters through ``m`` only).
* horizontal: ``a_des = -k_v (u, v)`` (world, ``k_v = 0.5 /s``), turned into a tilt
  ``theta_ref = (a_x cos psi + a_y sin psi) / g``, ``phi_ref = (a_x sin psi - a_y cos psi) / g``
  (eq. 3 linearised at hover), each clipped to +-``TILT_REF_MAX``.  The velocity pole
  (0.5 /s) is 4x slower than the attitude loop's (2 rad/s or more): a cascade.
* attitude: a PD on each axis with the body rate as the derivative (phi' = p, theta' = q,
  psi' = r at level flight): ``tau = I (omega^2 (ref - angle) - 2 zeta omega rate)``,
  ``U2 = tau_phi / d``, ``U3 = tau_theta / d``, ``U4 = tau_psi`` (N, N, N m), so that the
  linearised closed loop is ``e'' + 2 zeta omega e' + omega^2 e = 0``, critically damped
  (``zeta = 1``).  ``omega`` follows the airframe's torque authority (:func:`attitude_omega`):
  the angular acceleration available with two opposite motors at 0 and 2x hover,
  ``alpha = 2 d F_hover / I``, is what a 0.2 rad error asks for (``omega^2 0.2 = alpha``),
  capped at 8 rad/s.  ``paper``: F_hover = 1.717 N, d = 0.3 m, I = 1.241 kg m^2,
  alpha = 0.83 rad/s^2 -> omega = 2.04 rad/s (settles in about 2.5 s).  ``small_quad``:
  alpha = 131 rad/s^2 -> 8 rad/s (the cap: its motor lag, 20 ms, costs 9 degrees of phase
  at 8 rad/s; the 4 ms tick another 2).  Yaw: ``omega_yaw = min(omega / 2,
  sqrt(alpha_yaw / 0.2))`` with ``alpha_yaw = k_tau m g / (2 Iz)`` (0.47 rad/s for
  ``paper``, whose yaw authority is tiny; 4 rad/s for ``small_quad``).
* allocation: motor thrusts ``F = A U`` (``A = M^-1``, :func:`design.vehicle.allocation_matrix`);
  normalised commands ``F / thrust_max_per_motor`` (MOTOR_NAMES order).  An airframe that
  saturates its motors (``small_quad``): the collective is clipped to the motors' range,
  then the roll/pitch part is scaled by the largest ``s`` in [0, 1] that keeps every motor
  in ``[thrust_min, thrust_max]``, then the yaw part likewise with what is left (roll and
  pitch first, as PX4's mixer prioritises them): a saturated command keeps its direction, so
  the PD stays a PD with a smaller gain.  An airframe that ignores saturation (``paper``:
  "the paper's generalised inputs are unconstrained"; its plant applies any command, and
  the companion's tracker swings the commands by +-1 around hover) gets ``A U`` unclipped:
  the linear loop above.  Measured why (tests/test_reliability_restart.py, killed mid
  reference step, pitch rate -0.8 rad/s at entry): within the paper's 4 N motors
  (0.83 rad/s^2 at hover thrust) stopping that rate costs 0.4 rad more tilt (0.48 rad),
  which at hover thrust accelerated the vehicle to 6 m/s sideways before it levelled;
  unclipped, the critically damped loop peaks ``rate / (omega e)`` = 0.14 rad past entry.

Everything per tick is :func:`failsafe_step` (compiled, numba, eager signature: it loads
from numba's cache at import, never compiles inside the real-time loop); the small pieces
(:func:`descent_rate`, :func:`vertical_accel`, :func:`attitude_torques`,
:func:`allocate`) are plain compiled functions it calls, testable alone.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from design.vehicle import Airframe, allocation_matrix
from plant_sim.kernels import S_CONTACT, S_X

#: Phases returned by :func:`failsafe_step`.
PHASE_HOLD, PHASE_DESCEND, PHASE_LANDED = 0, 1, 2
PHASE_NAMES = ("hold", "descend", "landed")

#: Gains and limits (units in the names; the module docstring says why they are stable).
K_Z_PER_S = 1.0          # altitude error -> vertical velocity reference, 1/s
K_W_PER_S = 2.0          # vertical velocity error -> vertical acceleration, 1/s
K_V_PER_S = 0.5          # horizontal velocity -> acceleration demand (damping), 1/s
A_Z_MAX_M_S2 = 3.0       # |vertical acceleration| commanded, m/s^2 (stops a 1.3 m/s climb in 0.3 m)
TILT_REF_MAX_RAD = 0.15  # |phi_ref|, |theta_ref| from the velocity damping, rad
ZETA = 1.0               # damping of the attitude PD (critical)
OMEGA_MAX_RAD_S = 8.0    # cap of the attitude bandwidth, rad/s
DESIGN_ERROR_RAD = 0.2   # the attitude error that uses the whole torque authority (omega rule)

# Parameter vector of failsafe_step (failsafe_params).
F_M, F_G, F_KZM = 0, 1, 2                   # kg, m/s^2, vertical drag / m (1/s)
F_IX, F_IY, F_IZ, F_D = 3, 4, 5, 6           # kg m^2, arm m
F_TMIN, F_TMAX = 7, 8                        # N per motor
F_W_ATT, F_W_YAW = 9, 10                     # rad/s
F_HOLD_S, F_DESC_S = 11, 12                  # s
F_RATE, F_LAND_RATE, F_SLOW_H = 13, 14, 15   # m/s, m/s, m
F_GROUND = 16                                # ground height (ENU z, m); -inf: none
F_ALLOC = 17                                 # A = M^-1 (4x4 row-major): F = A U
F_SAT = 33                                   # 1.0: allocate within the motor limits
N_FAILSAFE_PARAMS = 34

# Memory of one failsafe episode (failsafe_memory): what it holds from its entry.
M_ACTIVE, M_Z_HOLD, M_PSI_HOLD, M_LANDED = 0, 1, 2, 3
N_FAILSAFE_MEMORY = 4


def attitude_omega(af: Airframe) -> tuple[float, float]:
    """(omega_att, omega_yaw) in rad/s for airframe ``af`` (rule in the module docstring)."""
    f_hover = af.hover_thrust_N / 4.0
    ix, iy, iz = af.inertia_kg_m2
    alpha = 2.0 * af.arm_m * f_hover / max(ix, iy)
    w = min(math.sqrt(alpha / DESIGN_ERROR_RAD), OMEGA_MAX_RAD_S)
    alpha_yaw = af.yaw_torque_per_thrust_m * af.hover_thrust_N / (2.0 * iz)
    return w, min(0.5 * w, math.sqrt(alpha_yaw / DESIGN_ERROR_RAD))


def failsafe_params(af: Airframe, hold_s: float, descend_s: float, descend_rate_m_s: float,
                    land_rate_m_s: float, slow_height_m: float,
                    ground_z_m: float | None) -> np.ndarray:
    """Constants of :func:`failsafe_step` (layout ``F_*``); ``ground_z_m`` None: no ground."""
    p = np.zeros(N_FAILSAFE_PARAMS)
    p[F_M], p[F_G] = af.mass_kg, af.gravity_m_s2
    p[F_KZM] = af.linear_drag_N_s_m[2] / af.mass_kg
    p[F_IX], p[F_IY], p[F_IZ] = af.inertia_kg_m2
    p[F_D] = af.arm_m
    p[F_TMIN], p[F_TMAX] = af.thrust_min_per_motor_N, af.thrust_max_per_motor_N
    p[F_W_ATT], p[F_W_YAW] = attitude_omega(af)
    p[F_HOLD_S], p[F_DESC_S] = hold_s, descend_s
    p[F_RATE], p[F_LAND_RATE], p[F_SLOW_H] = descend_rate_m_s, land_rate_m_s, slow_height_m
    p[F_GROUND] = -math.inf if ground_z_m is None else float(ground_z_m)
    p[F_ALLOC:F_ALLOC + 16] = allocation_matrix(af).reshape(16)
    p[F_SAT] = 0.0 if af.ignore_saturation else 1.0
    return p


def failsafe_memory() -> np.ndarray:
    """A fresh (inactive) episode memory for :func:`failsafe_step` (layout ``M_*``)."""
    return np.zeros(N_FAILSAFE_MEMORY)


@njit(cache=True)
def descent_rate(h_m: float, rate: float, land_rate: float,
                 slow_h: float) -> float:  # pragma: no cover (compiled)
    """Descent speed (m/s, > 0) at height ``h_m`` over the ground: ``rate`` above
    ``slow_h``, linear down to ``land_rate`` at the ground (``land_rate`` below it)."""
    if not h_m < slow_h:
        return rate
    if h_m <= 0.0:
        return land_rate
    return land_rate + (rate - land_rate) * (h_m / slow_h)


@njit(cache=True)
def vertical_accel(z: float, w: float, z_hold: float, descending: bool, z_ground: float,
                   rate: float, land_rate: float,
                   slow_h: float) -> float:  # pragma: no cover (compiled)
    """Commanded vertical acceleration (ENU, m/s^2): altitude hold or descent (docstring)."""
    if descending:
        w_ref = -descent_rate(z - z_ground, rate, land_rate, slow_h)
    else:
        w_ref = K_Z_PER_S * (z_hold - z)
        w_ref = min(max(w_ref, -rate), rate)
    a = K_W_PER_S * (w_ref - w)
    return min(max(a, -A_Z_MAX_M_S2), A_Z_MAX_M_S2)


@njit(cache=True)
def attitude_torques(x: np.ndarray, psi_hold: float, g: float, ix: float, iy: float, iz: float,
                     w_att: float, w_yaw: float
                     ) -> tuple[float, float, float]:  # pragma: no cover (compiled)
    """Body torques (N m, FLU: roll, pitch, yaw) of the attitude PD with velocity damping.

    ``phi_ref``, ``theta_ref`` from ``-K_V (u, v)`` (module docstring); ``psi`` error wrapped
    to (-pi, pi].
    """
    psi, th, ph = x[3], x[4], x[5]
    ax, ay = -K_V_PER_S * x[6], -K_V_PER_S * x[7]
    c, s = math.cos(psi), math.sin(psi)
    th_ref = min(max((ax * c + ay * s) / g, -TILT_REF_MAX_RAD), TILT_REF_MAX_RAD)
    ph_ref = min(max((ax * s - ay * c) / g, -TILT_REF_MAX_RAD), TILT_REF_MAX_RAD)
    e_psi = math.atan2(math.sin(psi_hold - psi), math.cos(psi_hold - psi))
    tau_phi = ix * (w_att * w_att * (ph_ref - ph) - 2.0 * ZETA * w_att * x[9])
    tau_th = iy * (w_att * w_att * (th_ref - th) - 2.0 * ZETA * w_att * x[10])
    tau_psi = iz * (w_yaw * w_yaw * e_psi - 2.0 * ZETA * w_yaw * x[11])
    return tau_phi, tau_th, tau_psi


@njit(cache=True)
def _fit(f: np.ndarray, df: np.ndarray, lo: float, hi: float) -> float:  # pragma: no cover
    """Largest s in [0, 1] with lo <= f + s df <= hi for every motor (f already within)."""
    s = 1.0
    for i in range(4):
        if df[i] > 0.0 and f[i] + df[i] > hi:
            s = min(s, max(hi - f[i], 0.0) / df[i])
        elif df[i] < 0.0 and f[i] + df[i] < lo:
            s = min(s, max(f[i] - lo, 0.0) / -df[i])
    return s


@njit(cache=True)
def allocate(U1: float, U2: float, U3: float, U4: float, prm: np.ndarray,
             out: np.ndarray) -> None:  # pragma: no cover (compiled)
    """Normalised motor commands (MOTOR_NAMES order) of ``U`` into ``out`` (4), with the
    collective first, then roll/pitch, then yaw scaled into the motor range (docstring)."""
    lo, hi = prm[F_TMIN], prm[F_TMAX]
    if prm[F_SAT] == 0.0:
        # The airframe ignores saturation (paper): its inputs are unconstrained, as the
        # plant applies them and as the companion's tracker uses them.
        for i in range(4):
            b = F_ALLOC + 4 * i
            out[i] = (((prm[b] * U1 + prm[b + 1] * U2) + prm[b + 2] * U3)
                      + prm[b + 3] * U4) / hi
        return
    U1 = min(max(U1, 4.0 * lo), 4.0 * hi)
    fc = np.empty(4)
    frp = np.empty(4)
    fy = np.empty(4)
    for i in range(4):
        b = F_ALLOC + 4 * i
        fc[i] = prm[b] * U1
        frp[i] = prm[b + 1] * U2 + prm[b + 2] * U3
        fy[i] = prm[b + 3] * U4
    s = _fit(fc, frp, lo, hi)
    for i in range(4):
        fc[i] = fc[i] + s * frp[i]
    s = _fit(fc, fy, lo, hi)
    for i in range(4):
        v = fc[i] + s * fy[i]
        out[i] = min(max(v, lo), hi) / hi


@njit("int64(float64[::1], float64, float64, float64[::1], float64[::1], float64[::1])",
      cache=True)
def failsafe_step(x: np.ndarray, contact: float, t_s: float, prm: np.ndarray, mem: np.ndarray,
                  out: np.ndarray) -> int:  # pragma: no cover (compiled)
    """One failsafe tick: normalised motor commands into ``out`` (4); returns the phase.

    ``x`` the plant's true state (12, ENU/FLU) at the tick, ``contact`` the plant's ground
    contact flag (``st[S_CONTACT]``, 1.0 on the ground), ``t_s`` the time since the failsafe
    started (s), ``prm`` :func:`failsafe_params`, ``mem`` the episode memory
    (:func:`failsafe_memory`; the first call of an episode stores ``z`` and ``psi``, a
    landing latches; zero it to end the episode).
    """
    if mem[M_ACTIVE] == 0.0:
        mem[M_ACTIVE] = 1.0
        mem[M_Z_HOLD] = x[2]
        mem[M_PSI_HOLD] = x[3]
        mem[M_LANDED] = 0.0
    if contact != 0.0 or t_s >= prm[F_HOLD_S] + prm[F_DESC_S]:
        mem[M_LANDED] = 1.0
    if mem[M_LANDED] != 0.0:
        for i in range(4):
            out[i] = prm[F_TMIN] / prm[F_TMAX]
        return PHASE_LANDED
    descending = t_s >= prm[F_HOLD_S]
    a_z = vertical_accel(x[2], x[8], mem[M_Z_HOLD], descending, prm[F_GROUND], prm[F_RATE],
                         prm[F_LAND_RATE], prm[F_SLOW_H])
    tilt = max(math.cos(x[4]) * math.cos(x[5]), 0.5)
    U1 = prm[F_M] * (prm[F_G] + a_z + prm[F_KZM] * x[8]) / tilt
    tp, tt, ty = attitude_torques(x, mem[M_PSI_HOLD], prm[F_G], prm[F_IX], prm[F_IY],
                                  prm[F_IZ], prm[F_W_ATT], prm[F_W_YAW])
    allocate(U1, tp / prm[F_D], tt / prm[F_D], ty, prm, out)
    return PHASE_DESCEND if descending else PHASE_HOLD


class Failsafe:
    """One failsafe controller of a plant run: parameters and the episode memory.

    ``step(x, contact, t_s) -> (command tuple, phase)``; ``end()`` when commands return.
    """

    def __init__(self, prm: np.ndarray) -> None:
        self.prm = prm
        self.mem = failsafe_memory()
        self._out = np.zeros(4)
        self.episodes = 0

    @property
    def active(self) -> bool:
        return self.mem[M_ACTIVE] != 0.0

    def step(self, x: np.ndarray, contact: float, t_s: float) -> tuple[tuple[float, ...], int]:
        if not self.active:
            self.episodes += 1
        phase = failsafe_step(x, float(contact), float(t_s), self.prm, self.mem, self._out)
        o = self._out
        return (float(o[0]), float(o[1]), float(o[2]), float(o[3])), int(phase)

    def step_plant(self, plant: Any, t_s: float) -> tuple[tuple[float, ...], int]:
        """:meth:`step` on the true state and contact flag of a
        :class:`plant_sim.physics.Plant` (its kernel memory, read in place)."""
        st = plant.kernel_memory()[0]
        return self.step(st[S_X:S_X + 12], st[S_CONTACT], t_s)

    def end(self) -> None:
        self.mem[:] = 0.0

    def info(self) -> dict[str, Any]:
        p = self.prm
        return {"omega_att_rad_s": float(p[F_W_ATT]), "omega_yaw_rad_s": float(p[F_W_YAW]),
                "descend_rate_m_s": float(p[F_RATE]), "land_rate_m_s": float(p[F_LAND_RATE]),
                "ground_z_m": float(p[F_GROUND])}
