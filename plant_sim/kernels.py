"""Compiled (numba) per-tick math of the plant: vehicle dynamics, RK4 tick, ideal sensors.

The plant's per-tick work is a few hundred floating-point operations spread over many small
Python calls; compiled, it costs a few microseconds.  Everything here is a *transcription*:

* :func:`dynamics_into` is :func:`design.vehicle.dynamics` (paper eq. 3), the one source of
  truth, written with the airframe constants folded exactly as
  :func:`design.vehicle.dynamics_list_fn` folds them and every expression in the same
  evaluation order (``tests/test_plant_kernels.py`` holds them together to 1e-12 relative
  on random states for every built-in airframe; any change to the model must be made in
  ``design/vehicle.py`` first, then here).
* :func:`plant_steps` is the plant's one RK4 (motor lag solved exactly at the stage times,
  ``R d`` held over each physics step) for one or more steps; :class:`plant_sim.physics.Plant`
  and the compiled engine (``tools/loop_kernel.py``) both call it.
* :func:`ideal_into` / :func:`sensor_values` / :func:`hold_and_send` are the ideal sensor
  channels, bias and noise, and the sample-and-hold of the sensor tick
  (:func:`plant_sim.sensor_kernels.sensor_step`, which adds the faults and the records).

No ``fastmath``: LLVM then neither reassociates nor contracts into FMAs, so the arithmetic
is IEEE double in source order, like CPython's.  ``math.sin``/``cos``/``pow`` go to the same
libm as CPython's ``math`` module.  The small matrix products (the mixer ``U = M F``,
:func:`mix_into`; the magnetometer rotation of a heading fault, :func:`mag_rotate`) are
written out here as explicit sums in index order: they are the plant's only implementation
of them (:class:`plant_sim.physics.Plant` and :mod:`plant_sim.sensor_kernels` call them),
so no result depends on the summation order of a BLAS build or CPU kernel.

The entry points called from Python (:func:`mix_into`, :func:`command_into`,
:func:`plant_steps`, :func:`plant_tick`, :func:`ideal_into`) are compiled eagerly (explicit
signatures) when this module is imported, or loaded from numba's cache in
``plant_sim/__pycache__`` (``cache=True``): nothing is compiled lazily later, e.g. inside a
lockstep loop whose peer times out after 5 s.  The helpers called only from compiled code
(:func:`dynamics_into`, :func:`set_command`, :func:`_rk4_step`, :func:`mag_rotate`,
:func:`sensor_values`, :func:`hold_and_send`) are typed by their callers and compiled into
them, so a warm start loads no cache entry of theirs (5 loads instead of 11: this module's
warm import 2.1-2.6 s -> 1.9-2.4 s on the busy dev VM, load 7-9; most of it is numba's own
import, about 1.3 s, and the set-up of its first cache load).
Arrays must be C-contiguous float64 (``float64[::1]``), masks C-contiguous bool.

Parameter vectors (built by :func:`plant_params` and :func:`sensor_params`; index names
below) keep the call signatures short: a numba call costs about 0.1 us per argument.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from design.conventions import _ISA_EXP as ISA_EXP
from design.conventions import ISA_LAPSE_K_M, ISA_P0_PA, ISA_T0_K, N_STATE
from design.vehicle import Airframe

log = logging.getLogger(__name__)

_t0 = time.perf_counter()
from numba import njit  # timed: numba's import is a visible part of start-up

# --------------------------------------------------------------------------- layouts
#: Dynamics constants (:func:`plant_params`), folded as in design.vehicle.dynamics_list_fn.
P_M, P_KXM, P_KYM, P_KZM, P_G = 0, 1, 2, 3, 4          # kg; N s/m / kg (= 1/s); m/s^2
P_AP, P_BP, P_CP = 5, 6, 7      # (Iy - Iz)/Ix (-), d/Ix (1/(kg m)), kp/Ix (1/s)
P_AQ, P_BQ, P_CQ = 8, 9, 10     # (Iz - Ix)/Iy, d/Iy, kq/Iy
P_AR, P_IZ, P_CR = 11, 12, 13   # (Ix - Iy)/Iz, Iz (kg m^2), kr/Iz
#: Integration and motor constants.
P_DT = 14                       # physics step (s)
P_A0, P_AH, P_A1 = 15, 16, 17   # exp(-t/tau) at the RK4 stage offsets 0, dt/2, dt (0 if tau = 0)
P_LAG = 18                      # 1.0 if tau > 0 (the motors lag), else 0.0
P_TMAX, P_TMIN = 19, 20         # thrust per motor, N
P_SAT = 21                      # 1.0 if the airframe saturates the motors, else 0.0
P_MIX = 22                      # mixer matrix M (4x4, row-major): U = M F
P_GROUND_ON = 38                # 1.0 if there is a ground plane (else never read)
P_GROUND = 39                   # ground height, ENU z (m)
N_PLANT_PARAMS = 40

#: Plant state vector (:class:`plant_sim.physics.Plant` keeps one and views into it).
S_X = 0                         # x (12), STATE_NAMES order, SI, ENU/FLU
S_F = 12                        # actual motor thrusts (4), N, MOTOR_NAMES order
S_FC = 16                       # commanded (clipped) motor thrusts (4), N
S_U0 = 20                       # U = M F at the start of the current step (4), N / N m
S_UC = 24                       # U = M F_cmd (4)
S_SETTLED = 28                  # 1.0: U0 == Uc exactly, the stage inputs are Uc (no lag left)
S_T = 29                        # plant time (s), accumulated dt by dt
S_UNOW = 30                     # U = M F of the current thrusts (4), after plant_tick
S_CONTACT = 34                  # 1.0 while the vehicle is on the ground (ground plane)
S_TOUCHDOWNS = 35               # ground contacts begun (count, as a float)
N_PLANT_STATE = 36
#: Height above the ground (m) at which a contact ends (hysteresis of the touchdown count).
GROUND_CLEAR_M = 0.01

#: plant_tick's integer controls (int64 vector).
C_HAS_DIST, C_EVERY, C_STEP0, C_NEXT_ROW, C_N_STEPS = 0, 1, 2, 3, 4
N_CTL = 5

#: Sensor constants (:func:`sensor_params`).
Q_M, Q_KX, Q_KY, Q_KZ = 0, 1, 2, 3       # kg; linear drag N s/m (world axes)
Q_BX, Q_BY, Q_BZ = 4, 5, 6               # earth field, ENU gauss
Q_HOME = 7                               # home altitude, m AMSL
N_SENSOR_PARAMS = 8
N_IDEAL = 23                             # raw channels (shared.channels.RAW_NAMES)

_NAN = math.nan


def plant_params(af: Airframe, dt_s: float, mixer: np.ndarray | None = None,
                 ground_z_m: float | None = None) -> np.ndarray:
    """Constants of :func:`plant_steps` for airframe ``af`` and physics step ``dt_s`` (s).

    ``ground_z_m``: height (ENU z, m) of a ground plane (:func:`ground_contact`), or None
    for none.

    The dynamics constants are folded with the same Python expressions as
    :func:`design.vehicle.dynamics_list_fn` (so ``kx / m`` is the same double there and here).
    """
    m = af.mass_kg
    Ix, Iy, Iz = af.inertia_kg_m2
    d = af.arm_m
    kx, ky, kz = af.linear_drag_N_s_m
    kp, kq, kr = af.angular_drag_N_m_s_rad
    tau = af.motor_time_constant_s
    p = np.zeros(N_PLANT_PARAMS)
    p[P_M], p[P_KXM], p[P_KYM], p[P_KZM], p[P_G] = m, kx / m, ky / m, kz / m, af.gravity_m_s2
    p[P_AP], p[P_BP], p[P_CP] = (Iy - Iz) / Ix, d / Ix, kp / Ix
    p[P_AQ], p[P_BQ], p[P_CQ] = (Iz - Ix) / Iy, d / Iy, kq / Iy
    p[P_AR], p[P_IZ], p[P_CR] = (Ix - Iy) / Iz, Iz, kr / Iz
    p[P_DT] = dt_s
    if tau > 0.0:
        # Lag factors exp(-s / tau) at the RK4 stage offsets s = 0, dt/2, dt.
        p[P_A0], p[P_AH], p[P_A1] = 1.0, math.exp(-0.5 * dt_s / tau), math.exp(-dt_s / tau)
        p[P_LAG] = 1.0
    p[P_TMAX], p[P_TMIN] = af.thrust_max_per_motor_N, af.thrust_min_per_motor_N
    p[P_SAT] = 0.0 if af.ignore_saturation else 1.0
    if mixer is not None:
        p[P_MIX:P_MIX + 16] = np.asarray(mixer, dtype=float).reshape(16)
    if ground_z_m is not None:
        p[P_GROUND_ON], p[P_GROUND] = 1.0, float(ground_z_m)
    return p


def sensor_params(af: Airframe, earth_field_enu_gauss: tuple[float, float, float] | np.ndarray,
                  home_alt_m: float) -> np.ndarray:
    """Constants of :func:`sensor_values`: mass, linear drag, earth field (ENU gauss), home (m)."""
    q = np.zeros(N_SENSOR_PARAMS)
    q[Q_M] = af.mass_kg
    q[Q_KX], q[Q_KY], q[Q_KZ] = af.linear_drag_N_s_m
    q[Q_BX], q[Q_BY], q[Q_BZ] = np.asarray(earth_field_enu_gauss, dtype=float)
    q[Q_HOME] = home_alt_m
    return q


# --------------------------------------------------------------------------- dynamics
@njit(cache=True)
def dynamics_into(x: np.ndarray, u: np.ndarray, prm: np.ndarray, dist: np.ndarray,
                  has_dist: bool, out: np.ndarray) -> None:  # pragma: no cover (compiled)
    """``out = x'`` of :func:`design.vehicle.dynamics` (paper eq. 3), compiled.

    Parameters
    ----------
    x : (12,) state, STATE_NAMES order, SI, ENU world / FLU body.
    u : (4,) generalised input U1 N, U2 N, U3 N, U4 N m (absolute).
    prm : :func:`plant_params` (only the dynamics constants are read).
    dist : (12,) ``R d`` in state units / s, added last when ``has_dist`` (not read otherwise:
        adding zeros would turn a -0.0 into +0.0 and break bit-identity).
    out : (12,) the derivative, written (may not alias ``x``).
    """
    psi, th, ph = x[3], x[4], x[5]
    uu, vv, ww = x[6], x[7], x[8]
    p, q, r = x[9], x[10], x[11]
    U1, U2, U3, U4 = u[0], u[1], u[2], u[3]
    cps, sps = math.cos(psi), math.sin(psi)
    cth, sth = math.cos(th), math.sin(th)
    cph, sph = math.cos(ph), math.sin(ph)
    a = q * sph + r * cph
    U1m = U1 / prm[P_M]
    out[0] = uu
    out[1] = vv
    out[2] = ww
    out[3] = a / cth
    out[4] = q * cph - r * sph
    out[5] = p + a * sth / cth
    out[6] = U1m * (cph * cps * sth + sph * sps) - prm[P_KXM] * uu
    out[7] = U1m * (cph * sth * sps - cps * sph) - prm[P_KYM] * vv
    out[8] = U1m * cth * cph - prm[P_G] - prm[P_KZM] * ww
    out[9] = prm[P_AP] * q * r + prm[P_BP] * U2 - prm[P_CP] * p
    out[10] = prm[P_AQ] * p * r + prm[P_BQ] * U3 - prm[P_CQ] * q
    out[11] = prm[P_AR] * p * q + U4 / prm[P_IZ] - prm[P_CR] * r
    if has_dist:
        for i in range(12):
            out[i] = out[i] + dist[i]


# --------------------------------------------------------------------------- motors + RK4
@njit("void(float64[::1], float64[::1], int64, float64[::1], int64)", cache=True)
def mix_into(prm: np.ndarray, F: np.ndarray, f0: int, out: np.ndarray,
             o0: int) -> None:  # pragma: no cover (compiled)
    """``out[o0:o0+4] = M F[f0:f0+4]`` (N, N m) with ``M`` from ``prm[P_MIX:]`` (row-major).

    ``U_i = ((M_i0 F_0 + M_i1 F_1) + M_i2 F_2) + M_i3 F_3``: the sum in column order, the
    plant's one implementation of the mixer product (``F`` motor thrusts N, MOTOR_NAMES
    order; ``U`` = U1 N, U2 N, U3 N, U4 N m).  ``out`` may be ``F``'s array if the ranges
    do not overlap.
    """
    for i in range(4):
        b = P_MIX + 4 * i
        acc = prm[b] * F[f0]
        for j in range(1, 4):
            acc += prm[b + j] * F[f0 + j]
        out[o0 + i] = acc


@njit(cache=True)
def mag_rotate(m0: float, m1: float, m2: float, theta: float, phi: float,
               delta: float) -> tuple[float, float, float]:  # pragma: no cover (compiled)
    """``L^T Rz(-delta) L m`` with ``L = Ry(theta) Rx(phi)``: a body field turned in heading.

    ``m`` (m0, m1, m2) is a body-FLU magnetometer vector (gauss), ``theta``, ``phi`` the
    pitch and roll that level it (rad, ENU/FLU), ``delta`` the heading change (rad).  The
    levelled vector is turned by ``-delta`` about the vertical (the field seen from a
    vehicle yawed by ``+delta``) and tilted back: only the heading changes, the tilt and
    the norm are kept (the ``psi_mag`` write-back of
    :func:`plant_sim.sensor_kernels.view_set`).  Matrices as
    :func:`design.conventions.rot_x` / ``rot_y`` / ``rot_z`` build them; each product is
    summed in index order.
    """
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(phi), math.sin(phi)
    # L = Ry(theta) Rx(phi), row-major
    l00, l01, l02 = ct, st * sp, st * cp
    l10, l11, l12 = 0.0, cp, -sp
    l20, l21, l22 = -st, ct * sp, ct * cp
    # a = L m (levelled)
    a0 = (l00 * m0 + l01 * m1) + l02 * m2
    a1 = (l10 * m0 + l11 * m1) + l12 * m2
    a2 = (l20 * m0 + l21 * m1) + l22 * m2
    # b = Rz(-delta) a
    cd, sd = math.cos(-delta), math.sin(-delta)
    b0 = cd * a0 - sd * a1
    b1 = sd * a0 + cd * a1
    b2 = a2
    # L^T b (tilted back)
    return ((l00 * b0 + l10 * b1) + l20 * b2,
            (l01 * b0 + l11 * b1) + l21 * b2,
            (l02 * b0 + l12 * b1) + l22 * b2)


@njit(cache=True)
def set_command(st: np.ndarray, prm: np.ndarray, c0: float, c1: float, c2: float,
                c3: float) -> None:  # pragma: no cover (compiled)
    """Commanded thrusts ``F_cmd = clip(c * thrust_max)`` (N) into ``st[S_FC:S_FC+4]``.

    ``c`` is the normalised command (MOTOR_NAMES order, already validated).  The clip is
    :func:`design.vehicle.saturate_motors` (``np.clip``: max with the floor, then min with
    the ceiling) unless the airframe ignores saturation.  :func:`command_into` is the whole
    new-command step.
    """
    tmax = prm[P_TMAX]
    c = (c0 * tmax, c1 * tmax, c2 * tmax, c3 * tmax)
    lo, hi = prm[P_TMIN], tmax
    for i in range(4):
        v = c[i]
        if prm[P_SAT] != 0.0:
            # np.maximum / np.minimum keep the first operand on ties (and -0.0 vs 0.0).
            if not v >= lo:
                v = lo
            if not v <= hi:
                v = hi
        st[S_FC + i] = v


@njit("void(float64[::1], float64[::1], float64, float64, float64, float64)", cache=True)
def command_into(st: np.ndarray, prm: np.ndarray, c0: float, c1: float, c2: float,
                 c3: float) -> None:  # pragma: no cover (compiled)
    """A new motor command: ``F_cmd`` (:func:`set_command`), ``U_cmd = M F_cmd``, ``U0 = M F``.

    The lag starts again from the actual thrusts ``F`` (``st[S_SETTLED]`` cleared: the
    stage inputs interpolate between ``U0`` and ``U_cmd``).
    """
    set_command(st, prm, c0, c1, c2, c3)
    mix_into(prm, st, S_FC, st, S_UC)
    mix_into(prm, st, S_F, st, S_U0)
    st[S_SETTLED] = 0.0


@njit(cache=True)
def ground_contact(st: np.ndarray, prm: np.ndarray) -> None:  # pragma: no cover (compiled)
    """The ground plane, after each physics step: touchdown and rest, no sinking.

    When the step ends at or below the ground (``z <= prm[P_GROUND]``, ENU z up): ``z`` is
    set to the ground, a downward ``w`` to 0, and the vehicle rests (legs and friction:
    ``u = v = 0``, ``p = q = r = 0``; the angles are kept).  Nothing bounces (no
    restitution).  A contact that begins counts one touchdown (``st[S_TOUCHDOWNS]``);
    ``st[S_CONTACT]`` is 1.0 while it lasts; it clears when a step ends more than
    :data:`GROUND_CLEAR_M` above the ground (lift-off: a hop of a millimetre in the
    tick of a touchdown is not a second touchdown).  Never called without a ground plane
    (``P_GROUND_ON``), and a step that ends above the ground changes nothing else: flights
    that never reach the ground are bit-identical with or without one.
    """
    zg = prm[P_GROUND]
    if st[S_X + 2] <= zg:
        if st[S_CONTACT] == 0.0:
            st[S_CONTACT] = 1.0
            st[S_TOUCHDOWNS] = st[S_TOUCHDOWNS] + 1.0
        st[S_X + 2] = zg
        if st[S_X + 8] < 0.0:
            st[S_X + 8] = 0.0
        st[S_X + 6] = 0.0
        st[S_X + 7] = 0.0
        st[S_X + 9] = 0.0
        st[S_X + 10] = 0.0
        st[S_X + 11] = 0.0
    elif st[S_CONTACT] != 0.0 and st[S_X + 2] > zg + GROUND_CLEAR_M:
        st[S_CONTACT] = 0.0


@njit(cache=True)
def _rk4_step(st: np.ndarray, prm: np.ndarray, d: np.ndarray, has_dist: bool,
              w: np.ndarray) -> None:  # pragma: no cover (compiled)
    """One classical RK4 step of ``st`` over ``dt = prm[P_DT]`` (s).

    ``x_{n+1} = x_n + dt/6 (k1 + 2 k2 + 2 k3 + k4)`` with ``k1 = f(x_n, u(0))``,
    ``k2 = f(x_n + dt/2 k1, u(dt/2))``, ``k3 = f(x_n + dt/2 k2, u(dt/2))``,
    ``k4 = f(x_n + dt k3, u(dt))``, ``f`` = :func:`dynamics_into` with ``R d`` held; the
    input at the stage offsets ``s`` is ``U(s) = U_cmd + (U_0 - U_cmd) exp(-s / tau)``
    (the exact first-order motor lag, linear through the mixer; ``U_cmd`` when there is no
    lag).  Then ``F`` and ``U_0`` advance by ``exp(-dt / tau)`` and ``t`` by ``dt``.

    ``w`` is scratch (8, 12): rows 0-3 k1..k4, row 4 the stage state, rows 5-7 the stage
    inputs at offsets 0, dt/2, dt.  With a ground plane (``prm[P_GROUND_ON]``),
    :func:`ground_contact` ends the step.
    """
    dt = prm[P_DT]
    h = 0.5 * dt
    x = st[S_X:S_X + 12]
    k1, k2, k3, k4, xs = w[0], w[1], w[2], w[3], w[4]
    u0, uh, u1 = w[5][0:4], w[6][0:4], w[7][0:4]
    settled = st[S_SETTLED] != 0.0
    if settled:
        # U constant over the step (no lag left): the stages see U_cmd itself.
        for i in range(4):
            c = st[S_UC + i]
            u0[i] = c
            uh[i] = c
            u1[i] = c
    else:
        # Thrust at the stage times: F(t) = F_cmd + (F_0 - F_cmd) exp(-t / tau), through U.
        a0, ah, a1 = prm[P_A0], prm[P_AH], prm[P_A1]
        for i in range(4):
            c = st[S_UC + i]
            e = st[S_U0 + i] - c
            u0[i] = c + e * a0
            uh[i] = c + e * ah
            u1[i] = c + e * a1
    dynamics_into(x, u0, prm, d, has_dist, k1)
    for i in range(12):
        xs[i] = x[i] + h * k1[i]
    dynamics_into(xs, uh, prm, d, has_dist, k2)
    for i in range(12):
        xs[i] = x[i] + h * k2[i]
    dynamics_into(xs, uh, prm, d, has_dist, k3)
    for i in range(12):
        xs[i] = x[i] + dt * k3[i]
    dynamics_into(xs, u1, prm, d, has_dist, k4)
    c6 = dt / 6.0
    for i in range(12):
        x[i] = x[i] + c6 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i])
    if prm[P_LAG] != 0.0:
        a = prm[P_A1]
        for i in range(4):
            fc = st[S_FC + i]
            st[S_F + i] = fc + (st[S_F + i] - fc) * a
            # U is linear in F: advance it the same way instead of a mixer product per step.
            c = st[S_UC + i]
            st[S_U0 + i] = c + (st[S_U0 + i] - c) * a
    elif not settled:
        for i in range(4):
            st[S_F + i] = st[S_FC + i]
            st[S_U0 + i] = st[S_UC + i]
        st[S_SETTLED] = 1.0
    if prm[P_GROUND_ON] != 0.0:
        ground_contact(st, prm)
    st[S_T] = st[S_T] + dt


@njit("int64(float64[::1], float64[::1], float64[:, ::1], boolean, int64, int64, int64, int64)",
      cache=True)
def plant_steps(st: np.ndarray, prm: np.ndarray, rd_rows: np.ndarray, has_dist: bool,
                every: int, step0: int, next_row: int,
                n_steps: int) -> int:  # pragma: no cover (compiled)
    """Advance the plant state ``st`` by ``n_steps`` physics steps; return the next row.

    Disturbance (sample-and-hold, as :meth:`plant_sim.physics.DisturbanceGenerator.at_step`):
    physics step ``s = step0 + j`` takes a new row of ``rd_rows`` (``R d``, (rows, 12),
    state units / s) when ``s % every == 0``, starting at row ``next_row``, and otherwise
    holds row ``next_row - 1``.  Passing a buffer of one row per step with ``every = 1``,
    ``step0 = next_row = 0`` gives step ``j`` row ``j``.  ``has_dist`` False: no
    disturbance (``rd_rows`` is not read but must have at least one row).

    Returns the index of the next unused row (the caller checks beforehand that the rows
    are there: no bounds checks in compiled code).
    """
    w = np.empty((8, 12))
    row = next_row - 1
    for j in range(n_steps):
        if has_dist and (step0 + j) % every == 0:
            row = next_row
            next_row += 1
        _rk4_step(st, prm, rd_rows[max(row, 0)], has_dist, w)
    return next_row


@njit("int64(float64[::1], float64[::1], float64[:, ::1], int64[::1], float64, float64, "
      "float64, float64)", cache=True)
def plant_tick(st: np.ndarray, prm: np.ndarray, rd_rows: np.ndarray, ctl: np.ndarray,
               c0: float, c1: float, c2: float, c3: float) -> int:  # pragma: no cover
    """A whole control tick in one call: new command, then ``ctl[C_N_STEPS]`` steps.

    ``c`` is the normalised command (validated): :func:`command_into`, then
    :func:`plant_steps` with the disturbance controls of ``ctl`` (``C_HAS_DIST`` 0/1,
    ``C_EVERY``, ``C_STEP0``, ``C_NEXT_ROW``); finally ``U = M F`` of the new thrusts into
    ``st[S_UNOW:]`` (what the sensors of the next tick see).  Returns the next disturbance
    row.
    """
    command_into(st, prm, c0, c1, c2, c3)
    nxt = plant_steps(st, prm, rd_rows, ctl[C_HAS_DIST] != 0, ctl[C_EVERY], ctl[C_STEP0],
                      ctl[C_NEXT_ROW], ctl[C_N_STEPS])
    mix_into(prm, st, S_F, st, S_UNOW)
    return nxt


# --------------------------------------------------------------------------- sensors
@njit("void(float64[::1], float64[::1], float64[::1], float64[::1])", cache=True)
def ideal_into(x: np.ndarray, U: np.ndarray, q: np.ndarray,
               out: np.ndarray) -> None:  # pragma: no cover (compiled)
    """Noise-free raw channels (RAW_NAMES order, 23) of true state ``x`` with input ``U``.

    ``R = Rz(psi) Ry(theta) Rx(phi)`` (:func:`design.conventions.rotation_world_body`),
    specific force FLU ``(0, 0, U1/m) + R^T drag_world``
    (:func:`design.vehicle.specific_force_body`), magnetometer ``R^T B`` (each sum in
    index order), then FLU -> FRD flips; ISA pressure (Pa) and temperature (degC) at
    ``home_alt + z``.  Frames: position/velocity/Euler ENU/FLU, rates/accel/gyro/mag FRD.
    """
    psi, th, ph = x[3], x[4], x[5]
    cps, sps = math.cos(psi), math.sin(psi)
    cth, sth = math.cos(th), math.sin(th)
    cph, sph = math.cos(ph), math.sin(ph)
    r00, r01, r02 = cps * cth, cps * sth * sph - sps * cph, cps * sth * cph + sps * sph
    r10, r11, r12 = sps * cth, sps * sth * sph + cps * cph, sps * sth * cph - cps * sph
    r20, r21, r22 = -sth, cth * sph, cth * cph
    m = q[Q_M]
    # drag_world = -[kx u, ky v, kz w] / m (negated, then divided, as the numpy expression)
    dw0 = -(q[Q_KX] * x[6]) / m
    dw1 = -(q[Q_KY] * x[7]) / m
    dw2 = -(q[Q_KZ] * x[8]) / m
    f0 = 0.0 + ((r00 * dw0 + r10 * dw1) + r20 * dw2)
    f1 = 0.0 + ((r01 * dw0 + r11 * dw1) + r21 * dw2)
    f2 = U[0] / m + ((r02 * dw0 + r12 * dw1) + r22 * dw2)
    bx, by, bz = q[Q_BX], q[Q_BY], q[Q_BZ]
    m0 = (bx * r00 + by * r10) + bz * r20
    m1 = (bx * r01 + by * r11) + bz * r21
    m2 = (bx * r02 + by * r12) + bz * r22
    alt = q[Q_HOME] + x[2]
    out[0], out[1], out[2] = x[0], x[1], x[2]
    out[3], out[4], out[5] = x[6], x[7], x[8]
    out[6], out[7], out[8] = x[3], x[4], x[5]
    out[9], out[10], out[11] = x[9], -x[10], -x[11]
    out[12], out[13], out[14] = f0, -f1, -f2
    out[15], out[16], out[17] = x[9], -x[10], -x[11]
    out[18], out[19], out[20] = m0, -m1, -m2
    out[21] = ISA_P0_PA * (1.0 - ISA_LAPSE_K_M * alt / ISA_T0_K) ** ISA_EXP
    out[22] = ISA_T0_K - ISA_LAPSE_K_M * alt - 273.15


@njit(cache=True)
def sensor_values(x: np.ndarray, U: np.ndarray, q: np.ndarray, bias: np.ndarray,
                  sigma: np.ndarray, noise: np.ndarray, noisy: bool, ideal: np.ndarray,
                  vals: np.ndarray) -> None:  # pragma: no cover (compiled)
    """``ideal`` = :func:`ideal_into`; ``vals = (ideal + bias) + sigma * noise`` (raw units).

    ``noise`` is a row of standard normals (read only when ``noisy``: adding 0 * n would turn
    -0.0 into +0.0).
    """
    ideal_into(x, U, q, ideal)
    for i in range(N_IDEAL):
        vals[i] = ideal[i] + bias[i]
    if noisy:
        for i in range(N_IDEAL):
            vals[i] = vals[i] + sigma[i] * noise[i]


@njit(cache=True)
def hold_and_send(vals: np.ndarray, fresh: np.ndarray, due: np.ndarray, held: np.ndarray,
                  sent: np.ndarray) -> None:  # pragma: no cover (compiled)
    """``held[fresh] = vals[fresh]``; ``sent = held`` where the message is due, else NaN."""
    for i in range(N_IDEAL):
        if fresh[i]:
            held[i] = vals[i]
        sent[i] = held[i] if due[i] else _NAN


_load_s = time.perf_counter() - _t0
log.debug("plant_sim.kernels ready in %.3f s (numba import + compile or cache load)", _load_s)


def load_time_s() -> float:
    """Wall time (s) this module took to import numba and compile or load its kernels."""
    return _load_s


assert N_STATE == 12  # the kernels spell the state out (design.conventions.STATE_NAMES)
