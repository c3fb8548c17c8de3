"""Pure physics: fixed-step RK4 of design.vehicle.dynamics with motors, mixer and d(t).

No sockets, no clocks: :class:`Plant` advances by ``dt_s`` each :meth:`Plant.step`.

Motor model: a normalised command ``c`` (MOTOR_NAMES order) asks for ``c * thrust_max`` per
motor, clipped by :func:`design.vehicle.saturate_motors` (unless the airframe ignores
saturation), and each motor follows it with a first-order lag ``tau`` =
``motor_time_constant_s`` (0: instantaneous).  The lag is solved exactly inside the step,
``F(t) = F_cmd + (F_0 - F_cmd) exp(-t / tau)``, and the RK4 stages see the thrust at their
own times, so the motor lag costs no extra state.  Generalised inputs ``U = M F`` with the
"+" mixer :func:`design.vehicle.mixer_matrix`.

The per-step arithmetic is compiled (:mod:`plant_sim.kernels`, numba): the dynamics there are
a transcription of :func:`design.vehicle.dynamics`, the single source of the model, and the
mixer product ``U = M F`` is :func:`plant_sim.kernels.mix_into` wherever the plant forms it.
A control tick is one compiled call (:meth:`Plant.apply_tick`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from design.conventions import N_STATE
from design.vehicle import Airframe, mixer_matrix
from plant_sim.errors import CommandError
from shared.disturbance import DisturbanceGenerator  # noqa: F401 -- re-exported (the plant's d(t))

# plant_sim.kernels (numba and the compiled functions: about 1 s to load, 5-6 s to compile on
# a cold cache) is imported at the first Plant / SensorSuite construction, not with this
# module: the plant process then opens its socket first (a peer that starts sending at once
# is buffered, not lost; a test waits only 1.5 s for that), and --help / --check stay fast.
# The compilation itself is eager (explicit signatures): nothing compiles inside the loop.
kernels: Any = None


def _load_kernels() -> None:
    global kernels
    if kernels is None:
        from plant_sim import kernels as k
        kernels = k


def validate_command(controls: Sequence[float], af: Airframe) -> tuple[float, float, float, float]:
    """Check a normalised motor command; return its first four entries as floats.

    Valid: at least 4 finite values, each in [0, 1] -- or any finite value when the airframe
    ignores saturation (the paper airframe: the paper's generalised inputs are unconstrained,
    so a motor "thrust" may even be negative there).  Raises :class:`CommandError`.
    """
    if len(controls) < 4:
        raise CommandError(f"need 4 motor commands, got {len(controls)}")
    c = (float(controls[0]), float(controls[1]), float(controls[2]), float(controls[3]))
    c0, c1, c2, c3 = c
    # One combined test for the usual valid command (NaN fails every comparison, inf the
    # range or isfinite); the loop below only names the culprit.
    if af.ignore_saturation:
        if (math.isfinite(c0) and math.isfinite(c1) and math.isfinite(c2)
                and math.isfinite(c3)):
            return c
    elif 0.0 <= c0 <= 1.0 and 0.0 <= c1 <= 1.0 and 0.0 <= c2 <= 1.0 and 0.0 <= c3 <= 1.0:
        return c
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
    ground_z_m : height (ENU z, m) of a flat ground plane, or None for none.  On reaching it
        the vehicle touches down and rests there (:func:`plant_sim.kernels.ground_contact`);
        a flight that never reaches it is bit-identical to one without a ground.

    Attributes
    ----------
    x : state (12,) at time :attr:`t_s` (a copy, numpy); psi is not wrapped (continuous).
    thrust_N : actual motor thrusts (4,) at :attr:`t_s`, N, MOTOR_NAMES order.
    thrust_cmd_N : commanded (clipped) motor thrusts (4,), N.
    on_ground : True while the vehicle rests on the ground plane.
    touchdowns : ground contacts begun so far.

    The arithmetic runs in :mod:`plant_sim.kernels` (compiled) on one float64 vector
    holding state, motors and inputs (layout ``kernels.S_*``), mixer products included
    (:func:`plant_sim.kernels.mix_into`): this class owns that memory and reads it out.
    """

    def __init__(self, af: Airframe, x0: Sequence[float], dt_s: float,
                 motor_thrust0_N: Sequence[float] | None = None,
                 ground_z_m: float | None = None) -> None:
        _load_kernels()
        self.af = af
        self.dt_s = float(dt_s)
        x0a = np.array(x0, dtype=float)
        if x0a.shape != (N_STATE,):
            raise ValueError(f"x0 must have shape ({N_STATE},), got {x0a.shape}")
        st = np.zeros(kernels.N_PLANT_STATE)
        self._st = st
        # Views into the one state vector the kernels update in place.
        self._xv = st[kernels.S_X:kernels.S_X + N_STATE]
        self._Fv = st[kernels.S_F:kernels.S_F + 4]
        self._Fcv = st[kernels.S_FC:kernels.S_FC + 4]
        self._xv[:] = x0a
        self._Fv[:] = (np.full(4, af.hover_thrust_N / 4.0) if motor_thrust0_N is None
                       else np.array(motor_thrust0_N, float))
        self._Fcv[:] = self._Fv
        self._Unowv = st[kernels.S_UNOW:kernels.S_UNOW + 4]
        self.M = mixer_matrix(af)
        self._tau = af.motor_time_constant_s
        if ground_z_m is not None and not x0a[2] >= ground_z_m:
            raise ValueError(f"initial z {x0a[2]} m is below the ground at {ground_z_m} m")
        self.ground_z_m = ground_z_m
        self._prm = kernels.plant_params(af, self.dt_s, self.M, ground_z_m)
        self._ctl = np.zeros(kernels.N_CTL, dtype=np.int64)
        self._mix(kernels.S_FC, kernels.S_UC)
        self._mix(kernels.S_F, kernels.S_U0)
        # st[S_UNOW] holds M F of the current thrusts while this is True (U reads it, the
        # next set_command reuses it as U0 instead of another product).
        self._unow_ok = False
        # A one-row disturbance buffer for step(); a dummy row when there is none.
        self._rd1 = np.zeros((1, N_STATE))

    def _mix(self, f0: int, o0: int) -> None:
        """``st[o0:o0+4] = M st[f0:f0+4]``: the mixer product of :func:`kernels.mix_into`."""
        kernels.mix_into(self._prm, self._st, f0, self._st, o0)

    def kernel_memory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(st, prm, ctl)`` of :func:`plant_sim.kernels.plant_tick`, for a compiled loop.

        The arrays themselves (a loop that advances them advances this plant).
        ``st[S_UNOW:]`` holds ``U = M F`` once :attr:`U` has been read.
        """
        return self._st, self._prm, self._ctl

    @property
    def t_s(self) -> float:
        """Plant time (s): the sum of the steps taken (dt added step by step)."""
        return float(self._st[kernels.S_T])

    @t_s.setter
    def t_s(self, value: float) -> None:
        self._st[kernels.S_T] = value

    @property
    def x(self) -> np.ndarray:
        """State (12,) at :attr:`t_s`, STATE_NAMES order, SI, ENU/FLU (a copy)."""
        return self._xv.copy()

    @x.setter
    def x(self, value: Sequence[float]) -> None:
        self._xv[:] = [float(v) for v in value]

    def set_ground(self, ground_z_m: float | None) -> None:
        """Set (or remove, None) the ground plane, as the ``ground_z_m`` parameter does."""
        if ground_z_m is not None and not self._xv[2] >= ground_z_m:
            raise ValueError(f"z {self._xv[2]} m is below the ground at {ground_z_m} m")
        self.ground_z_m = ground_z_m
        on = ground_z_m is not None
        self._prm[kernels.P_GROUND_ON] = 1.0 if on else 0.0
        self._prm[kernels.P_GROUND] = float(ground_z_m) if on else 0.0

    @property
    def on_ground(self) -> bool:
        """True while the vehicle rests on the ground plane (contact flag of the kernels)."""
        return self._st[kernels.S_CONTACT] != 0.0

    @property
    def touchdowns(self) -> int:
        """Ground contacts begun since the start (0 without a ground plane)."""
        return int(self._st[kernels.S_TOUCHDOWNS])

    @property
    def thrust_N(self) -> np.ndarray:
        """Actual motor thrusts (4,) at :attr:`t_s`, N, MOTOR_NAMES order (a copy)."""
        return self._Fv.copy()

    @thrust_N.setter
    def thrust_N(self, value: Sequence[float]) -> None:
        # As before: the lag restarts from these thrusts at the next set_command().
        self._Fv[:] = [float(v) for v in value]
        self._unow_ok = False

    @property
    def thrust_cmd_N(self) -> np.ndarray:
        """Commanded (clipped) motor thrusts (4,), N."""
        return self._Fcv.copy()

    @property
    def U(self) -> np.ndarray:
        """Generalised input U = M F (4,) from the actual motor thrusts at :attr:`t_s`."""
        if not self._unow_ok:
            self._mix(kernels.S_F, kernels.S_UNOW)
            self._unow_ok = True
        return self._Unowv.copy()

    def set_command(self, commands_normalised: Sequence[float]) -> np.ndarray:
        """Set the motor command (normalised, MOTOR_NAMES order); returns the clipped thrusts (N).

        Values are not validated here (see :func:`validate_command`).  One compiled call
        (:func:`plant_sim.kernels.command_into`: clip, ``U_cmd = M F_cmd``, ``U0 = M F``; the
        lag restarts from the actual thrusts).
        """
        c = commands_normalised
        kernels.command_into(self._st, self._prm, float(c[0]), float(c[1]), float(c[2]),
                             float(c[3]))
        return self._Fcv.copy()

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

        Classical RK4 with the motor thrust of each stage taken from the exact lag solution
        at the stage's time (compiled: :func:`plant_sim.kernels.plant_steps`, whose
        docstring has the stages).
        """
        if commands_normalised is not None:
            self.set_command(commands_normalised)
        self._unow_ok = False
        if disturbance is None:
            kernels.plant_steps(self._st, self._prm, self._rd1, False, 1, 0, 0, 1)
        else:
            self._rd1[0] = disturbance
            kernels.plant_steps(self._st, self._prm, self._rd1, True, 1, 0, 0, 1)
        return self._xv.tolist()

    def advance(self, n_steps: int, disturbance: DisturbanceGenerator | None,
                first_step: int) -> np.ndarray | None:
        """Advance ``n_steps`` physics steps in one compiled call (a control tick).

        Parameters
        ----------
        n_steps : physics steps.
        disturbance : the generator of ``R d`` (its :meth:`DisturbanceGenerator.at_step` is
            honoured step by step, indices ``first_step ...``), or None for none.
        first_step : index of the first physics step (counts from 0 at the start of the run).

        Returns
        -------
        The disturbance ``d`` (n_d,) in effect over the first step, or None (no
        disturbance, or disabled).  Same result as ``n_steps`` calls of
        ``step(None, disturbance.at_step(k))``.
        """
        st, prm = self._st, self._prm
        self._unow_ok = False
        if disturbance is None or not disturbance.enabled:
            kernels.plant_steps(st, prm, self._rd1, False, 1, 0, 0, n_steps)
            return None
        plan = disturbance.plan(first_step, n_steps)
        if plan is None:
            # Rare paths (generator used from a step that holds nothing yet): step by step.
            d_first = None
            for j in range(n_steps):
                rd = disturbance.at_step(first_step + j)
                if j == 0:
                    d_first = disturbance.d if rd is not None else None
                self.step(None, rd)
            return d_first
        rows, every, step0, next_row, d_first = plan
        disturbance.commit(kernels.plant_steps(st, prm, rows, True, every, step0, next_row,
                                               n_steps))
        return d_first

    def apply_tick(self, command: tuple[float, float, float, float], n_steps: int,
                   disturbance: DisturbanceGenerator | None,
                   first_step: int) -> np.ndarray | None:
        """``set_command(command)`` then ``advance(n_steps, disturbance, first_step)``.

        One compiled call (:func:`plant_sim.kernels.plant_tick`; the two calls only when the
        disturbance generator cannot plan the tick's rows).  ``command``: 4 validated
        normalised motor commands (MOTOR_NAMES order).  Returns the ``d`` of the first
        step, as :meth:`advance`.
        """
        ctl = self._ctl
        d_first = None
        has_dist = disturbance is not None and disturbance.enabled
        if not has_dist:
            rows = self._rd1
            ctl[kernels.C_HAS_DIST] = 0
        else:
            plan = disturbance.plan(first_step, n_steps)
            if plan is None:
                self.set_command(command)
                return self.advance(n_steps, disturbance, first_step)
            rows, ctl[kernels.C_EVERY], ctl[kernels.C_STEP0], ctl[kernels.C_NEXT_ROW], \
                d_first = plan
            ctl[kernels.C_HAS_DIST] = 1
        ctl[kernels.C_N_STEPS] = n_steps
        nxt = kernels.plant_tick(self._st, self._prm, rows, ctl, command[0], command[1],
                                 command[2], command[3])
        self._unow_ok = True
        if has_dist:
            disturbance.commit(nxt)
        return d_first
