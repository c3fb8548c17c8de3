"""Integral-comparator tracker (SPEC section 6, paper eq. 8-9) and the FTC estimate selector.

numpy + the compiled kernel :func:`companion.kernels.tracker_step` (the per-step math: a few
us instead of ~45 us of numpy call overhead on 4-vectors).  The tracker regulates deviations
about hover, fed by the observer estimate:

.. math::

    \\xi[k+1] = \\xi[k] + \\Delta t\\,(w[k] - C_t \\hat x[k]), \\qquad
    U[k] = u_0 - K(\\hat\\psi) [\\hat x[k]; \\xi[k]]

with ``C_t`` selecting (x, y, z, psi) (:data:`design.conventions.TRACKED_STATES`) and the
reference ``w = (x_m, y_m, z_m, psi_rad)`` (ENU, rad) entering only through the integrator,
as in the paper.  With ``xi' = w - C_t x`` and ``u = -K [x; xi]`` a stabilising K gives
``xi' -> 0``, hence ``C_t x -> w`` (zero steady-state error for piecewise-constant w).

* ``K(psi)``: ``heading-frame`` -> ``K[0] @ heading_transform(psi)``;
  ``paper-lpv`` -> ``sum_i mu_i(psi) K_i`` with the tracker's own vertices and sigma.
* yaw: the estimate's psi is continuous and unbounded (the bank unwraps the yaw channels);
  the integrator's psi error is wrapped to [-pi, pi), so a reference of +3.1 rad with an
  estimate of -3.1 rad is a small turn, not a full one.  K acts on the unbounded psi; the
  integrator absorbs the 2 pi multiple (for the heading-frame gain only cos/sin of psi enter).
* saturation: U -> motor thrusts with :func:`design.vehicle.allocation_matrix`, clipped to
  the airframe's per-motor limits unless ``airframe.ignore_saturation``; the returned ``U`` is
  the *applied* input (mixer of the clipped thrusts), which is what the bank must propagate
  with (``du = U - u0``).  Anti-windup by conditional integration: while saturated, each
  integrator component whose increment would push a saturated motor further past its limit
  is frozen for that step.
* start: :meth:`Tracker.reset` puts the integrator where the feedback is zero at the given
  estimate (``K_xi xi = -K_x xhat``), so the first command is the hover trim (no kick).

FTC: once a monitored sensor is isolated (or marked invalid), the tracker is fed the estimate
of the GOS observer that ignores it, with a bumpless offset decay over ``ramp_s`` and the
dead-reckoned states re-anchored; the selector is compiled, written once in
:func:`companion.core_kernels.select`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from companion import kernels
from design.conventions import (IU, IV, IX, IY, N_INPUT, N_STATE, STATE_INDEX)
from design.gains import Gains
from design.vehicle import Airframe, airframe_from_dict, allocation_matrix, mixer_matrix

log = logging.getLogger(__name__)

__all__ = ["Command", "Tracker", "airframe_of_gains"]

FORMULATIONS = ("heading-frame", "paper-lpv")


@dataclass(frozen=True)
class Command:
    """One control output.

    Attributes
    ----------
    U : (4,) applied generalised input (U1 N, U2 N, U3 N, U4 N m), after saturation.
    motor_normalised : (4,) motor thrust / ``thrust_max_per_motor_N``, MOTOR_NAMES order
        (in [thrust_min/thrust_max, 1] unless the airframe ignores saturation).
    saturated : True when at least one motor was clipped this step.
    U_demand : (4,) the tracker's demand before saturation.
    thrust_N : (4,) applied motor thrusts (N), MOTOR_NAMES order.
    """

    U: np.ndarray
    motor_normalised: np.ndarray
    saturated: bool
    U_demand: np.ndarray = field(default_factory=lambda: np.zeros(4))
    thrust_N: np.ndarray = field(default_factory=lambda: np.zeros(4))


def airframe_of_gains(gains: Gains) -> Airframe:
    """The :class:`~design.vehicle.Airframe` recorded in a gains file (``sha256`` dropped)."""
    raw: Mapping[str, Any] = gains.airframe
    d = {k: (list(v) if isinstance(v, tuple) else v) for k, v in raw.items() if k != "sha256"}
    return airframe_from_dict(d, source="gains.airframe")


_new_object = object.__new__
# The kernel without the dispatcher's type resolution: step checks the class, dtype and
# shape of xhat and the reference; the other arrays are the tracker's own.
_tracker_step = kernels.entry_point(kernels.tracker_step)
_ndarray = np.ndarray
_F8 = np.dtype(np.float64)


def _command(U: np.ndarray, motor_normalised: np.ndarray, saturated: bool,
             U_demand: np.ndarray, thrust_N: np.ndarray) -> Command:
    """``Command(...)`` without the frozen dataclass ``__init__``.

    A frozen dataclass initialises each field through ``object.__setattr__`` (about 1.8 us
    for five fields on the dev VM, as much as the whole tracker kernel); filling the
    instance ``__dict__`` directly gives the identical object in about 0.8 us.
    """
    c = _new_object(Command)
    d = c.__dict__
    d["U"] = U
    d["motor_normalised"] = motor_normalised
    d["saturated"] = saturated
    d["U_demand"] = U_demand
    d["thrust_N"] = thrust_N
    return c


class Tracker:
    """Integral-comparator tracker on the estimate, with saturation and anti-windup.

    Parameters
    ----------
    gains : gains file (``gains.tracker``, ``trim_input``, ``sample_time_s``).
    airframe : the airframe the motors belong to (thrust limits, mixer); default: the one
        recorded in the gains file.
    anti_windup : conditional integration while saturated (on by default).

    The gains, trim, sample time, mixer and thrust limits are copied into the kernel's packed
    memory at construction (attributes ``K``, ``u0``, ``dt``, ``alloc``, ``mixer``,
    ``f_min``, ``f_max`` are for reading; build a new Tracker to change them); ``clip``,
    ``anti_windup`` and ``xi`` may be assigned at any time.
    """

    def __init__(self, gains: Gains, airframe: Airframe | None = None,
                 anti_windup: bool = True) -> None:
        tr = gains.tracker
        if tr.formulation not in FORMULATIONS:
            raise ValueError(f"unknown tracker formulation {tr.formulation!r}; "
                             f"expected one of {FORMULATIONS}")
        self.formulation = tr.formulation
        self.af = airframe if airframe is not None else airframe_of_gains(gains)
        self.dt = float(gains.sample_time_s)
        self.u0 = np.asarray(gains.trim_input, dtype=float).copy()
        self.tracked = np.array([STATE_INDEX[s] for s in tr.tracked_states], dtype=np.intp)
        self.nt = len(self.tracked)
        names = list(tr.tracked_states)
        self._psi_pos = names.index("psi") if "psi" in names else None
        self.K = np.ascontiguousarray(tr.K, dtype=float)          # (h, 4, 12 + nt)
        # heading-frame: pairs of augmented-state indices rotated by Rz(psi)^T.
        pairs = [(IX, IY), (IU, IV)]
        if "x" in names and "y" in names:
            pairs.append((N_STATE + names.index("x"), N_STATE + names.index("y")))
        self._pairs = tuple(pairs)
        self.alloc = np.ascontiguousarray(allocation_matrix(self.af), dtype=np.float64)
        self.mixer = np.ascontiguousarray(mixer_matrix(self.af), dtype=np.float64)
        self.f_max = float(self.af.thrust_max_per_motor_N)
        self.f_min = float(self.af.thrust_min_per_motor_N)
        # Constants and the integrator in one packed memory (kernels.tracker_memory).
        self._fmem, self._imem = kernels.tracker_memory(
            kernels.PAPER_LPV if self.formulation == "paper-lpv" else kernels.HEADING_FRAME,
            not self.af.ignore_saturation, anti_windup, self._psi_pos, self.tracked, self._pairs, self.K,
            self.alloc, self.mixer, self.dt, self.f_min, self.f_max, float(tr.sigma_rad),
            self.u0, np.asarray(tr.vertices_rad, dtype=float))
        o = int(self._imem[kernels.T_XI])
        self._xi_mem = self._fmem[o:o + self.nt]    # the kernel's integrator
        self._nu = self.K.shape[1]
        self._n_aug = self.K.shape[2]
        self._x_shape = (N_STATE,)
        self._out_shapes = ((4,), (4,), (4,), (4,), (self.nt,))   # U, motors, U_dem, F, xi
        self._fresh: list[tuple[np.ndarray, ...]] = []
        self._r_shape = (self.nt,)
        self.xi = np.zeros(self.nt)
        self.last: Command | None = None

    @property
    def clip(self) -> bool:
        """Clip motor thrusts to [f_min, f_max] (default: unless the airframe ignores saturation)."""
        return bool(self._imem[kernels.T_CLIP])

    @clip.setter
    def clip(self, on: bool) -> None:
        self._imem[kernels.T_CLIP] = int(bool(on))

    @property
    def anti_windup(self) -> bool:
        """Conditional integration while saturated."""
        return bool(self._imem[kernels.T_AW])

    @anti_windup.setter
    def anti_windup(self, on: bool) -> None:
        self._imem[kernels.T_AW] = int(bool(on))

    @property
    def xi(self) -> np.ndarray:
        """(nt,) integrator of ``w - C_t xhat`` (m s, rad s); a fresh array after each step."""
        return self._xi

    @xi.setter
    def xi(self, value: np.ndarray) -> None:
        x = np.array(value, dtype=np.float64).reshape(self.nt)    # a copy, never the caller's
        self._xi_mem[:] = x
        self._xi = x

    # ------------------------------------------------------------------ gains
    def gain(self, psi: float) -> np.ndarray:
        """K(psi) (4 x (12 + nt)) acting on ``[x; xi]`` (see the module docstring)."""
        K = np.empty((self._nu, self._n_aug))
        kernels.tracker_gain(float(psi), self._fmem, self._imem, K)
        return K

    # ------------------------------------------------------------------ run
    def reset(self, xhat: np.ndarray | None = None) -> None:
        """Set the integrator so that the feedback vanishes at ``xhat`` (None: xi = 0)."""
        if xhat is None:
            self.xi = np.zeros(self.nt)
        else:
            # xi = lstsq(K_xi, -K_x x) at K(psi of x) (compiled: the core's own reset)
            x = np.asarray(xhat, dtype=np.float64)
            if x.shape != self._x_shape:       # the kernel reads 12 values
                raise ValueError(f"xhat must have shape {self._x_shape}, got {x.shape}")
            kernels.tracker_reset(x, self._fmem, self._imem)
            self._xi = self._xi_mem.copy()
        self.last = None

    def tracking_error(self, xhat: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """``w - C_t xhat`` (nt,) with the psi component wrapped to [-pi, pi)."""
        e = np.asarray(reference, dtype=float) - xhat[self.tracked]
        if self._psi_pos is not None:
            p = self._psi_pos
            e[p] = (float(e[p]) + math.pi) % (2.0 * math.pi) - math.pi
        return e

    def step(self, xhat: np.ndarray, reference: np.ndarray) -> Command:
        """One control step.

        Parameters
        ----------
        xhat : (12,) state estimate (STATE_NAMES order, SI, ENU/FLU; psi unwrapped).
        reference : (nt,) ``(x_m, y_m, z_m, psi_rad)`` ENU (psi any branch).

        Returns
        -------
        :class:`Command` (fresh arrays); the integrator advances by one step after the
        command is formed.  A non-finite estimate or reference returns the previous command
        (hover trim before the first) and leaves the integrator untouched.
        """
        # Type/dtype identity checks instead of np.asarray (~1 us less per call in a
        # cache-cold loop); shapes checked because the kernel does no bounds checking.
        if xhat.__class__ is not _ndarray or xhat.dtype is not _F8:
            xhat = np.asarray(xhat, dtype=np.float64)
        ref = reference
        if ref.__class__ is not _ndarray or ref.dtype is not _F8:
            ref = np.asarray(ref, dtype=np.float64)
        if xhat.shape != self._x_shape or ref.shape != self._r_shape:
            raise ValueError(f"xhat must have shape {self._x_shape} and reference "
                             f"{self._r_shape}, got {xhat.shape} and {ref.shape}")
        fresh = self._fresh          # fresh Command arrays, made in blocks (kernels.fresh_outputs)
        if not fresh:
            fresh.extend(kernels.fresh_outputs(self._out_shapes))
        out, U, motors, U_dem, F, xi = fresh.pop()
        status = _tracker_step(xhat, ref, self._fmem, self._imem, out)
        if status < 0:                    # NaN/inf in the estimate or reference
            log.warning("non-finite estimate or reference: holding the previous command")
            return self.last if self.last is not None else self._hover()
        self._xi = xi
        cmd = _command(U, motors, status == 1, U_dem, F)
        self.last = cmd
        return cmd

    def _hover(self) -> Command:
        F = np.empty(N_INPUT)
        kernels.matvec_into(self.alloc, self.u0, F)        # allocation F = M^-1 u0
        return Command(U=self.u0.copy(), motor_normalised=F / self.f_max, saturated=False,
                       U_demand=self.u0.copy(), thrust_N=F)
