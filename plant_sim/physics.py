"""Pure physics: fixed-step RK4 of design.vehicle.dynamics with motors, mixer and d(t).

No sockets, no clocks: :class:`Plant` advances by ``dt_s`` each :meth:`Plant.step`.

Motor model: a normalised command ``c`` (MOTOR_NAMES order) asks for ``c * thrust_max`` per
motor, clipped by :func:`design.vehicle.saturate_motors` (unless the airframe ignores
saturation), and each motor follows it with a first-order lag ``tau`` =
``motor_time_constant_s`` (0: instantaneous).  The lag is solved exactly inside the step,
``F(t) = F_cmd + (F_0 - F_cmd) exp(-t / tau)``, and the RK4 stages see the thrust at their
own times, so the motor lag costs no extra state.  Generalised inputs ``U = M F`` with the
"+" mixer :func:`design.vehicle.mixer_matrix`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from design.conventions import N_STATE
from design.vehicle import Airframe, dynamics_list_fn, mixer_matrix, saturate_motors
from plant_sim.errors import CommandError
from plant_sim.scenario import DisturbanceSpec


def rk4_step(f: Callable[[float, list[float]], Sequence[float]], t: float,
             x: Sequence[float], dt: float) -> list[float]:
    """One classical Runge-Kutta step of ``x' = f(t, x)`` from ``t`` to ``t + dt``.

    Works on plain sequences of floats (lists are much faster than 12-element numpy
    arrays in CPython; the plant takes 16 derivative evaluations per control tick).

    Parameters
    ----------
    f : right-hand side, ``f(t, x) -> x'`` (any sequence of the same length as x).
    t : time at the start of the step (s; whatever origin ``f`` expects).
    x : state at ``t``.
    dt : step (s).

    Returns
    -------
    The state at ``t + dt`` as a list.
    """
    h = 0.5 * dt
    k1 = f(t, x)
    k2 = f(t + h, [a + h * b for a, b in zip(x, k1)])
    k3 = f(t + h, [a + h * b for a, b in zip(x, k2)])
    k4 = f(t + dt, [a + dt * b for a, b in zip(x, k3)])
    c = dt / 6.0
    return [a + c * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)]


def validate_command(controls: Sequence[float], af: Airframe) -> tuple[float, float, float, float]:
    """Check a normalised motor command; return its first four entries as floats.

    Valid: at least 4 finite values, each in [0, 1] -- or any finite value when the airframe
    ignores saturation (the paper airframe: the paper's generalised inputs are unconstrained,
    so a motor "thrust" may even be negative there).  Raises :class:`CommandError`.
    """
    if len(controls) < 4:
        raise CommandError(f"need 4 motor commands, got {len(controls)}")
    c = (float(controls[0]), float(controls[1]), float(controls[2]), float(controls[3]))
    for i, v in enumerate(c):
        if not math.isfinite(v) or (not af.ignore_saturation and not 0.0 <= v <= 1.0):
            raise CommandError(f"motor {i + 1} command {v!r} outside "
                               f"{'(-inf, inf)' if af.ignore_saturation else '[0, 1]'}")
    return c


def hover_command(af: Airframe) -> tuple[float, float, float, float]:
    """Normalised command that gives equal motor thrusts summing to m g (zero torques)."""
    c = af.hover_thrust_N / 4.0 / af.thrust_max_per_motor_N
    return (c, c, c, c)


class Plant:
    """Nonlinear quadrotor with motors and disturbance, advanced by fixed RK4 steps.

    Parameters
    ----------
    af : airframe.
    x0 : initial state (12,), :data:`design.conventions.STATE_NAMES` order, SI, ENU/FLU.
    dt_s : physics step (s).
    motor_thrust0_N : initial motor thrusts (4,) (N); default: hover (the lag starts settled).

    Attributes
    ----------
    x : state (12,) at time :attr:`t_s` (a copy, numpy); psi is not wrapped (continuous).
    thrust_N : actual motor thrusts (4,) at :attr:`t_s`, N, MOTOR_NAMES order.
    thrust_cmd_N : commanded (clipped) motor thrusts (4,), N.
    """

    def __init__(self, af: Airframe, x0: Sequence[float], dt_s: float,
                 motor_thrust0_N: Sequence[float] | None = None) -> None:
        self.af = af
        self.dt_s = float(dt_s)
        self.t_s = 0.0
        x0a = np.array(x0, dtype=float)
        if x0a.shape != (N_STATE,):
            raise ValueError(f"x0 must have shape ({N_STATE},), got {x0a.shape}")
        self._x: list[float] = x0a.tolist()
        hover = np.full(4, af.hover_thrust_N / 4.0)
        # Motor thrusts are kept as lists of floats (the per-step lag update is 4 scalar
        # operations, not 3 numpy calls); thrust_N / thrust_cmd_N are array views of them.
        self._F: list[float] = (hover if motor_thrust0_N is None
                                else np.array(motor_thrust0_N, float)).tolist()
        self._Fc: list[float] = list(self._F)
        self._Fc_arr: np.ndarray = np.array(self._Fc)
        self.M = mixer_matrix(af)
        self._tau = af.motor_time_constant_s
        # exp(-t/tau) at the RK4 stage offsets 0, dt/2, dt (tau = 0: the motor jumps).
        if self._tau > 0.0:
            self._lag = {0.0: 1.0, 0.5 * dt_s: math.exp(-0.5 * dt_s / self._tau),
                         dt_s: math.exp(-dt_s / self._tau)}
        else:
            self._lag = {0.0: 0.0, 0.5 * dt_s: 0.0, dt_s: 0.0}
        self._a0, self._ah, self._a1 = (self._lag[0.0], self._lag[0.5 * dt_s],
                                        self._lag[dt_s])
        self._Uc: list[float] = (self.M @ self._Fc_arr).tolist()
        self._U0: list[float] = (self.M @ np.array(self._F)).tolist()
        self._dist: np.ndarray | None = None
        self._dist_src: np.ndarray | None = None    # the array self._dist_l was taken from
        self._dist_l: list[float] | None = None
        # Scalar dynamics with the airframe constants bound (bit-identical to dynamics()).
        self._f = dynamics_list_fn(af)

    @property
    def x(self) -> np.ndarray:
        """State (12,) at :attr:`t_s`, STATE_NAMES order, SI, ENU/FLU."""
        return np.array(self._x)

    @x.setter
    def x(self, value: Sequence[float]) -> None:
        self._x = [float(v) for v in value]

    @property
    def thrust_N(self) -> np.ndarray:
        """Actual motor thrusts (4,) at :attr:`t_s`, N, MOTOR_NAMES order (a copy)."""
        return np.array(self._F)

    @thrust_N.setter
    def thrust_N(self, value: Sequence[float]) -> None:
        self._F = [float(v) for v in value]

    @property
    def thrust_cmd_N(self) -> np.ndarray:
        """Commanded (clipped) motor thrusts (4,), N."""
        return self._Fc_arr.copy()

    @property
    def U(self) -> np.ndarray:
        """Generalised input U = M F (4,) from the actual motor thrusts at :attr:`t_s`."""
        return self.M @ np.array(self._F)

    def set_command(self, commands_normalised: Sequence[float]) -> np.ndarray:
        """Set the motor command (normalised, MOTOR_NAMES order); returns the clipped thrusts (N).

        Values are not validated here (see :func:`validate_command`).
        """
        cmd = np.asarray(commands_normalised, dtype=float)[:4] * self.af.thrust_max_per_motor_N
        Fc = saturate_motors(cmd, self.af)
        self._Fc_arr = Fc
        self._Fc = Fc.tolist()
        self._Uc = (self.M @ Fc).tolist()
        self._U0 = (self.M @ np.array(self._F)).tolist()
        return Fc

    def _rhs(self, tau: float, x: list[float]) -> list[float]:
        if self._U0 is self._Uc:   # settled (or no lag): U constant over the step
            return self._f(x, self._Uc, self._dist_list())
        a = self._lag[tau]
        U0, Uc = self._U0, self._Uc
        u = [Uc[0] + (U0[0] - Uc[0]) * a, Uc[1] + (U0[1] - Uc[1]) * a,
             Uc[2] + (U0[2] - Uc[2]) * a, Uc[3] + (U0[3] - Uc[3]) * a]
        return self._f(x, u, self._dist_list())

    def _dist_list(self) -> list[float] | None:
        d = self._dist
        if d is None:
            return None
        if d is not self._dist_src:   # R d is held for several steps: convert it once
            self._dist_src = d
            self._dist_l = [float(v) for v in d]
        return self._dist_l

    def step(self, commands_normalised: Sequence[float] | None = None,
             disturbance: np.ndarray | None = None) -> list[float]:
        """Advance one physics step.

        Parameters
        ----------
        commands_normalised : new motor command (4,), or None to keep the current one.
        disturbance : ``R d`` (12,) held over the step (state units / s), or None.

        Returns
        -------
        The new state (12,) as a list (also :attr:`x`).

        The RK4 of :func:`rk4_step` written out with the stage inputs computed once per
        step (same arithmetic, same order: bit-identical to ``rk4_step(self._rhs, ...)``).
        """
        if commands_normalised is not None:
            self.set_command(commands_normalised)
        self._dist = disturbance
        dist = self._dist_list()
        f = self._f
        U0, Uc = self._U0, self._Uc
        if U0 is Uc:
            u0 = uh = u1 = Uc
        else:
            c0, c1, c2, c3 = Uc
            e0, e1, e2, e3 = U0[0] - c0, U0[1] - c1, U0[2] - c2, U0[3] - c3
            a = self._a0
            u0 = [c0 + e0 * a, c1 + e1 * a, c2 + e2 * a, c3 + e3 * a]
            a = self._ah
            uh = [c0 + e0 * a, c1 + e1 * a, c2 + e2 * a, c3 + e3 * a]
            a = self._a1
            u1 = [c0 + e0 * a, c1 + e1 * a, c2 + e2 * a, c3 + e3 * a]
        x = self._x
        dt = self.dt_s
        h = 0.5 * dt
        k1 = f(x, u0, dist)
        k2 = f([a + h * b for a, b in zip(x, k1)], uh, dist)
        k3 = f([a + h * b for a, b in zip(x, k2)], uh, dist)
        k4 = f([a + dt * b for a, b in zip(x, k3)], u1, dist)
        c = dt / 6.0
        self._x = [a + c * (b1 + 2.0 * (b2 + b3) + b4)
                   for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)]
        if self._tau > 0.0:
            a = self._a1
            Fc, F = self._Fc, self._F
            self._F = [Fc[0] + (F[0] - Fc[0]) * a, Fc[1] + (F[1] - Fc[1]) * a,
                       Fc[2] + (F[2] - Fc[2]) * a, Fc[3] + (F[3] - Fc[3]) * a]
            # U is linear in F: advance it the same way instead of a matrix product per step.
            self._U0 = [Uc[0] + (U0[0] - Uc[0]) * a, Uc[1] + (U0[1] - Uc[1]) * a,
                        Uc[2] + (U0[2] - Uc[2]) * a, Uc[3] + (U0[3] - Uc[3]) * a]
        elif U0 is not Uc:
            self._F = list(self._Fc)
            self._U0 = Uc
        self.t_s += dt
        return self._x


class DisturbanceGenerator:
    """Sample-and-hold d(t) of a scenario; call :meth:`at_step` once per physics step.

    Parameters
    ----------
    spec : the scenario's disturbance.
    physics_hz : physics rate (Hz); a new sample every ``physics_hz / spec.rate_hz`` steps.
    rng : random generator (its own stream).
    """

    _BLOCK = 4096  # samples drawn at once: far cheaper than one draw per step

    def __init__(self, spec: DisturbanceSpec, physics_hz: int, rng: np.random.Generator) -> None:
        self.spec = spec
        self.R = spec.R
        self.every = physics_hz // spec.rate_hz
        self.enabled = spec.kind != "none" and spec.amplitude > 0.0
        self.rng = rng
        self.d = np.zeros(spec.n_d)
        self.Rd: np.ndarray | None = None
        self._block = np.empty((0, spec.n_d))
        self._block_Rd = np.empty((0, 12))
        self._i = 0
        ts = 1.0 / spec.rate_hz
        self._phi = (math.exp(-ts / spec.correlation_time_s)
                     if spec.kind == "gaussian" and spec.correlation_time_s > 0 else 0.0)
        self._first = True

    def _refill(self) -> None:
        a, nd = self.spec.amplitude, self.spec.n_d
        if self.spec.kind == "uniform":
            self._block = self.rng.uniform(-a, a, size=(self._BLOCK, nd))
        else:
            self._block = a * self.rng.standard_normal((self._BLOCK, nd))
        if not self._phi:
            # White samples: R d for the whole block at once (one product, not one per step).
            self._block_Rd = self._block @ self.R.T
        self._i = 0

    def at_step(self, step_index: int) -> np.ndarray | None:
        """``R d`` (12,) to hold over physics step ``step_index``, or None when disabled."""
        if not self.enabled:
            return None
        if step_index % self.every == 0:
            if self._i >= len(self._block):
                self._refill()
            i = self._i
            self._i += 1
            if not self._phi:
                self.d = self._block[i]
                self.Rd = self._block_Rd[i]
            else:
                w = self._block[i]
                # Gauss-Markov: stationary sigma = amplitude whatever the correlation time.
                self.d = w.copy() if self._first else (
                    self._phi * self.d + math.sqrt(1.0 - self._phi ** 2) * w)
                self._first = False
                self.Rd = self.R @ self.d
        return self.Rd
