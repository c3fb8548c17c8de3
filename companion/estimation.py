"""The companion's LPV observer bank: nominal observer plus one GOS observer per monitored sensor.

numpy + the compiled kernels of :mod:`companion.kernels` (no cvxpy, no design.synthesis).
Each observer ``j`` of the gains file runs the discrete update of :mod:`design.gains` at
``gains.sample_time_s``:

.. math::

    \\hat x_j[k] = z_j[k] + T_{2,j} y_j[k], \\qquad
    r_j[k] = W_j (y_j[k] - C_j \\hat x_j[k])

    z_j[k+1] = \\sum_i \\mu_i(\\hat\\psi[k]) (\\Phi_{j,i} z_j[k] + \\Gamma_{u,j,i} \\delta u[k]
               + \\Gamma_{y,j,i} y_j[k])

with ``du = u_applied - u0`` (N, N, N, N m) and ``y`` the 14 measured channels in
``gains.channel_names`` order, internal frames (ENU world, FLU body, SI units).

Layout (prepared once, in ``__init__``): every observer's matrices are scattered into the full
14-channel y vector (zero columns for the channels it ignores) and the whole bank lives in one
work vector ``[z_1 .. z_n; du; y_held]``.  The per-step math runs in two compiled kernels
(:func:`companion.kernels.bank_correct`, :func:`companion.kernels.bank_propagate`: a few us
instead of ~100 us of numpy call overhead on these tiny arrays); this class keeps the checks,
the logging and the attributes.

* correct: ``xhat_j = z_j + T2_j y``, then ``r_j = W_j (y - C xhat_j)`` and its norms;
* propagate: ``z_j <- M_j [z_j; du; y]`` with ``M_j = sum_i mu_ji [Phi_ji | Gamma_u_ji |
  Gamma_y_ji]``, ``mu_j = mu(psi_j)``; the blend ``M_j`` is kept until psi_j moves more than
  ``blend_step_rad`` from where it was made (:data:`companion.kernels.DEFAULT_BLEND_STEP_RAD`
  says why the observer stays certified).

The arrays :meth:`ObserverBank.correct` and :meth:`ObserverBank.propagate` publish
(``xhat``, ``residual``, ``residual_*``, ``mu``) are new every step, never reused buffers:
``companion.app`` keeps the last step's result (with ``residual_norm`` and a row of
``xhat``) across steps.  They are views into memory made ahead in blocks
(:func:`companion.kernels.fresh_outputs`, cheaper than ``np.empty`` per array) that is
never handed out twice, so a kept array keeps its values.  ``valid`` and ``affected`` are
new whenever a channel is held; in the usual all-valid step they are shared read-only
constants (all True / all False).

Measurement hygiene (what ``correct`` does before the observers see ``y``):

* non-finite entries are treated as invalid (never reach the state);
* invalid channels hold their last valid value (before the first valid sample: the value
  ``C x0`` of the initial estimate).  Holding keeps the observer linear and bounded for a short
  dropout; it is wrong for a long one, so :attr:`ObserverBank.affected` flags every observer
  that is currently fed a held channel, for the I/O layer to report "sensor-invalid" and for
  the FTC selector to move away from it;
* the yaw channels (``psi``, ``psi_mag``), which arrive wrapped to [-pi, pi), are unwrapped near
  the current yaw estimate of a reference observer (:func:`unwrap_near`), so the linear
  observer never sees a 2 pi jump; psi estimates are therefore continuous and unbounded.
  Every observer gets the same unwrapped y, so all of them stay on the same branch.  The
  reference is the GOS observer that ignores the monitored yaw sensor (``no_psi``), so that
  observer's input does not depend on the psi sensor even through the branch choice (it
  would only matter for yaw errors beyond pi); without one, the nominal observer.

Residual scalar per observer (``residual_kind``): ``peak`` (default), the infinity norm of the
weighted residual, or ``rms``, ``||r_j||_2 / sqrt(p_j)`` (the paper's norm, scaled); see
:data:`RESIDUAL_KINDS` for why the peak is the default.

Scheduling (``schedule_source``): ``"own"`` (default) -- every observer is scheduled on its own
psi estimate, ``mu_j = mu(psihat_j)``, so a GOS observer depends on nothing of the sensor it
ignores (the incidence matrix holds exactly, not only to first order); or the name of one
observer whose psi estimate schedules the whole bank (e.g. ``"nominal"``, or the observer the
FTC selector feeds the tracker from).  The weights are :func:`design.lpv.scheduling_weights`
of the gains' vertices and sigma (same formula, vectorised here).
"""

from __future__ import annotations

import logging
import math

import numpy as np

from companion import kernels
from design.conventions import IPSI, N_INPUT, N_STATE, STATE_INDEX, wrap_pi
from design.gains import Gains, observer_name

log = logging.getLogger(__name__)

#: Scalars per observer the decision can evaluate.  ``peak`` (the infinity norm of the
#: weighted residual) is the default: a sensor fault shows in essentially one residual
#: component (the faulty channel's), so the RMS over the 11-14 components dilutes it by
#: about sqrt(p) while the noise floor of the peak grows only like sqrt(2 ln p); on the paper
#: airframe this doubles the fault-to-threshold ratio of the paper's faults.
RESIDUAL_KINDS: tuple[str, ...] = ("peak", "rms")
DEFAULT_RESIDUAL_KIND: str = "peak"

# The kernels without the dispatcher's type resolution: correct/propagate check the class,
# dtype and shape of the caller's arrays, the others are the bank's own.
_bank_correct = kernels.entry_point(kernels.bank_correct)
_bank_propagate = kernels.entry_point(kernels.bank_propagate)
_ndarray = np.ndarray
_F8 = np.dtype(np.float64)
_BOOL = np.dtype(np.bool_)
_DU_SHAPE = (N_INPUT,)
_NONFINITE, _HELD = kernels.NONFINITE, kernels.HELD

__all__ = ["ObserverBank", "unwrap_near", "output_matrix_from_gains", "RESIDUAL_KINDS",
           "DEFAULT_RESIDUAL_KIND"]


def unwrap_near(angle_rad: float | np.ndarray, reference_rad: float) -> float | np.ndarray:
    """The representative of ``angle_rad`` (mod 2 pi) closest to ``reference_rad``.

    ``reference + wrap(angle - reference)``, so the result lies in
    [reference - pi, reference + pi).  Idempotent: an already unwrapped angle is unchanged.
    """
    return reference_rad + wrap_pi(angle_rad - reference_rad)


def output_matrix_from_gains(gains: Gains) -> np.ndarray:
    """C (n_y x 12): row k selects the state measured by channel ``gains.channels[k]``."""
    C = np.zeros((len(gains.channels), N_STATE))
    for k, ch in enumerate(gains.channels):
        C[k, STATE_INDEX[ch["state"]]] = 1.0
    return C


def _weights_function(vertices_rad: np.ndarray, sigma_rad: float):
    """A fast closure equal to :func:`design.lpv.scheduling_weights` for fixed vertices.

    Same formula (wrapped yaw differences, Gaussian, max-shift, normalised); scalar math
    because h is small and numpy call overhead dominates (tested equal to 1e-15).
    """
    verts = tuple(float(v) for v in vertices_rad)
    inv = 1.0 / float(sigma_rad)
    two_pi, pi, exp = 2.0 * math.pi, math.pi, math.exp

    def weights(psi: float) -> np.ndarray:
        e = [-0.5 * ((((psi - v + pi) % two_pi) - pi) * inv) ** 2 for v in verts]
        m = max(e)
        w = [exp(a - m) for a in e]
        s = 1.0 / sum(w)
        return np.array([a * s for a in w])

    return weights


class ObserverBank:
    """Discrete LPV observer bank (nominal + GOS), all observers advanced together.

    Parameters
    ----------
    gains : the loaded gains file (:func:`design.gains.load`).
    x0 : (12,) initial state estimate (STATE_NAMES order, SI, ENU/FLU), e.g. the scenario's
        ``initial.estimate``; every observer starts at it: at the first :meth:`correct`,
        ``z = x0 - T2 y0`` so that ``xhat = x0``.  ``None``: start from the first measurement
        (the mean of the valid channels of each state,
        :func:`companion.kernels.bank_initialise`).
    schedule_source : ``"own"`` (each observer on its own psi estimate) or the name of the
        observer whose psi estimate schedules the whole bank.
    residual_kind : ``"peak"`` (default) or ``"rms"``, see :data:`RESIDUAL_KINDS`.
    blend_step_rad : how far the scheduling psi may move before an observer's time-update
        matrices are blended again (:data:`companion.kernels.DEFAULT_BLEND_STEP_RAD`, rad);
        0 blends at every change of psi.

    Attributes (read-only for callers; refreshed by :meth:`correct`)
    ----------
    names : observer names, gains order (``nominal`` first, then ``no_<sensor>``).
    xhat : (n_obs, 12) state estimates.
    residual : (n_obs, n_y) weighted residuals ``W_j (y_j - C_j xhat_j)`` scattered into the
        14-channel order (zero where observer j does not use the channel); dimensionless.
    residual_rms : (n_obs,) RMS of each observer's weighted residual vector,
        ``||r_j||_2 / sqrt(p_j)`` (the paper's ``||r^p||``, normalised by the channel count).
    residual_peak : (n_obs,) largest weighted residual component, ``||r_j||_inf``.
    residual_norm : (n_obs,) the one of the two chosen by ``residual_kind`` (what the
        decision evaluates and the Zenoh stream publishes).  With W normalising by the
        channel noise both are O(1) in fault-free steady state.
    affected : (n_obs,) True where the observer was fed at least one held (invalid) channel.
    mu : (n_obs, h) scheduling weights of the blends the last :meth:`propagate` used,
        ``mu(blend_psi)``.
    blend_psi : (n_obs,) psi (rad) those blends were made at (NaN before the first).
    """

    def __init__(self, gains: Gains, x0: np.ndarray | None = None,
                 schedule_source: str = "own",
                 residual_kind: str = DEFAULT_RESIDUAL_KIND,
                 blend_step_rad: float = kernels.DEFAULT_BLEND_STEP_RAD) -> None:
        if residual_kind not in RESIDUAL_KINDS:
            raise ValueError(f"residual_kind must be one of {RESIDUAL_KINDS}, got {residual_kind!r}")
        self.residual_kind = residual_kind
        self.dt: float = float(gains.sample_time_s)
        self.names: tuple[str, ...] = tuple(o.name for o in gains.observers)
        self.channel_names: tuple[str, ...] = gains.channel_names
        self.monitored_sensors: tuple[str, ...] = tuple(gains.monitored_sensors)
        n_obs, ny, h = len(gains.observers), len(gains.channels), len(gains.vertices_rad)
        self.n_obs, self.n_y = n_obs, ny
        col = {n: k for k, n in enumerate(self.channel_names)}

        self.C = output_matrix_from_gains(gains)
        # Per-observer matrices scattered into the 14-channel y (zero columns where unused).
        T2 = np.zeros((n_obs, N_STATE, ny))
        W = np.zeros((n_obs, ny, ny))
        uses = np.zeros((n_obs, ny), dtype=bool)
        self.channel_index: list[np.ndarray] = []
        for j, o in enumerate(gains.observers):
            idx = np.array([col[c] for c in o.channels], dtype=np.intp)
            self.channel_index.append(idx)
            uses[j, idx] = True
            T2[j][:, idx] = o.T2
            W[j][np.ix_(idx, idx)] = o.W
        self.uses_channel: np.ndarray = uses
        self.T2_full: np.ndarray = T2    # (n_obs, 12, n_y), read-only
        self.W_full: np.ndarray = W      # (n_obs, n_y, n_y), read-only

        # The whole bank lives in one work vector v = [z_1 .. z_nobs; du; y] (length nz+4+ny);
        # the kernels update it in place, the y part is the held (and unwrapped) measurement.
        nz = n_obs * N_STATE
        self._nz, self._iu, self._iy = nz, nz, nz + N_INPUT
        nv = nz + N_INPUT + ny
        state_of_channel = np.array([STATE_INDEX[ch["state"]] for ch in gains.channels],
                                    dtype=np.int64)
        Gamma_y = []
        for j, o in enumerate(gains.observers):
            Gy = np.zeros((h, N_STATE, ny))
            Gy[:, :, self.channel_index[j]] = o.Gamma_y
            Gamma_y.append(Gy)
        self._fmem, self._imem = kernels.bank_memory(
            T2, W, uses, state_of_channel, [np.asarray(o.Phi, dtype=float) for o in gains.observers],
            [np.asarray(o.Gamma_u, dtype=float) for o in gains.observers], Gamma_y,
            gains.vertices_rad, float(gains.sigma_rad), float(blend_step_rad))
        self._h = h
        im = self._imem
        # Named views into the packed memory (kernels.bank_memory documents the layout).
        self._v = self._fmem[:nv]              # [z; du; y_held]
        self._y = self._v[self._iy:]           # the held measurement
        self._xh = self._fmem[im[kernels.B_XH]:im[kernels.B_XH] + nz].reshape(n_obs, N_STATE)
        self._mask = self._imem[im[kernels.B_MASK]:im[kernels.B_MASK] + ny + n_obs]
        self._y_shape = (ny,)
        self._out_shapes = ((n_obs, N_STATE), (n_obs, ny), (n_obs,), (n_obs,))  # xhat r rms peak
        self._fresh: list[tuple[np.ndarray, ...]] = []
        o = int(im[kernels.B_MU])
        self._mu_mem = self._fmem[o:o + n_obs * h].reshape(n_obs, h)   # written by propagate
        self._mu: np.ndarray | None = None
        o = int(im[kernels.B_PSIB])
        self._blend_psi = self._fmem[o:o + n_obs]      # NaN: blend at the next propagate
        # Shared read-only values of valid/affected for the usual all-valid step (no copy).
        self._all_valid = np.ones(ny, dtype=bool)
        self._all_valid.flags.writeable = False
        self._none_affected = np.zeros(n_obs, dtype=bool)
        self._none_affected.flags.writeable = False
        self._vertices = np.ascontiguousarray(gains.vertices_rad, dtype=np.float64)
        self._sigma = float(gains.sigma_rad)
        self._weights = _weights_function(self._vertices, self._sigma)
        self._gos_index = np.array([self.names.index(observer_name(s))
                                    for s in self.monitored_sensors], dtype=np.intp)
        yaw_sensors = [ch["sensor"] for ch in gains.channels if ch["state"] == "psi"]
        ref = next((observer_name(s) for s in yaw_sensors
                    if s in self.monitored_sensors and observer_name(s) in self.names), "nominal")
        self._unwrap_default = self.index(ref if ref in self.names else self.names[0])
        self.schedule_source = schedule_source
        self._peak = residual_kind == "peak"
        self.reset(x0)

    # ------------------------------------------------------------------ bookkeeping
    def index(self, name: str) -> int:
        """Row of observer ``name`` in :attr:`xhat` (KeyError naming the choices)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no observer '{name}' in the bank; have {self.names}") from None

    @property
    def gos_index(self) -> np.ndarray:
        """Rows of the GOS observers, in ``monitored_sensors`` order (residual k <-> sensor k)."""
        return self._gos_index

    @property
    def gos_residual_norm(self) -> np.ndarray:
        """(n_gos,) residual norms of the GOS observers, ``monitored_sensors`` order."""
        return self.residual_norm[self._gos_index]

    @property
    def gos_residual(self) -> np.ndarray:
        """(n_gos, n_y) weighted residual vectors of the GOS observers (monitored_sensors
        order, 14-channel layout, zero where the observer does not use a channel)."""
        return self.residual[self._gos_index]

    @property
    def schedule_source(self) -> str:
        """``"own"`` or the name of the observer whose psi estimate schedules the bank."""
        return "own" if self._sched is None else self.names[self._sched]

    @schedule_source.setter
    def schedule_source(self, name: str) -> None:
        self._sched = None if name == "own" else self.index(name)
        self._unwrap_ref = self._unwrap_default if self._sched is None else self._sched
        self._imem[kernels.B_SCHED] = -1 if self._sched is None else self._sched  # -1 = own
        self._imem[kernels.B_UNWRAP] = self._unwrap_ref

    @property
    def initialised(self) -> bool:
        """True once the first measurement set has set z."""
        return self._initialised

    def estimate(self, name: str = "nominal") -> np.ndarray:
        """(12,) copy of observer ``name``'s current estimate."""
        return self.xhat[self.index(name)].copy()

    def reset(self, x0: np.ndarray | None = None) -> None:
        """Forget all state; the next :meth:`correct` re-initialises from ``x0`` (or from y)."""
        self._x0 = None if x0 is None else np.array(x0, dtype=np.float64, order="C")
        if self._x0 is not None and self._x0.shape != (N_STATE,):   # a kernel reads 12 values
            raise ValueError(f"x0 must have shape ({N_STATE},), got {self._x0.shape}")
        self._v[:] = 0.0
        self.xhat = np.zeros((self.n_obs, N_STATE)) if x0 is None else np.tile(self._x0, (self.n_obs, 1))
        self._xh[:] = self.xhat                # the kernels' copy (unwrap reference, schedule)
        self.residual = np.zeros((self.n_obs, self.n_y))
        self.residual_rms = np.zeros(self.n_obs)
        self.residual_peak = np.zeros(self.n_obs)
        self.residual_norm = self.residual_peak if self._peak else self.residual_rms
        self.affected = np.zeros(self.n_obs, dtype=bool)
        self.valid = np.zeros(self.n_y, dtype=bool)
        self._shared_masks = False             # valid/affected are not the shared constants
        if x0 is not None:
            self._y[:] = self.C @ self._x0
        self._initialised = False
        self._mu_mem[:] = self._weights(0.0 if x0 is None else float(self._x0[IPSI]))
        self._blend_psi[:] = np.nan
        self._mu = None
        self.nonfinite_samples = 0

    @property
    def blend_psi(self) -> np.ndarray:
        """(n_obs,) psi (rad) of each observer's current blend (a copy; NaN: none yet)."""
        return self._blend_psi.copy()

    @property
    def mu(self) -> np.ndarray:
        """(n_obs, h) scheduling weights of the blends used by the last :meth:`propagate`,
        ``mu(blend_psi)`` (a new array per propagate, made on first read)."""
        if self._mu is None:
            self._mu = self._mu_mem.copy()
        return self._mu

    @property
    def z(self) -> np.ndarray:
        """(n_obs, 12) observer states (a copy)."""
        return self._v[:self._nz].reshape(self.n_obs, N_STATE).copy()

    @property
    def y_used(self) -> np.ndarray:
        """(n_y,) the measurement vector of the last correct (held, unwrapped); a copy."""
        return self._y.copy()

    def shift_estimate(self, name: str, delta: np.ndarray) -> None:
        """Add ``delta`` (12,) to observer ``name``'s state (z and xhat alike).

        Meant for the dead-reckoned states (``dead_reckoned_states`` of the observer's
        gains), which no channel of that observer measures and nothing else depends on, so
        the shift changes neither its residual nor its other estimates (the compiled FTC
        selector, companion.core_kernels.select, re-anchors them in its own memory).
        """
        j = self.index(name)
        d = np.asarray(delta, dtype=float)
        self._v[j * N_STATE:(j + 1) * N_STATE] += d
        self.xhat[j] = self.xhat[j] + d
        self._xh[j] = self.xhat[j]

    # ------------------------------------------------------------------ the update
    def correct(self, y: np.ndarray, valid: np.ndarray | None = None) -> None:
        """Measurement update: refresh :attr:`xhat`, :attr:`residual`, :attr:`residual_norm`.

        Parameters
        ----------
        y : (n_y,) measurements, ``gains.channel_names`` order, SI, ENU/FLU; yaw channels
            wrapped or not (they are unwrapped here).
        valid : (n_y,) bool, False for channels not received this step (default all True).
            Non-finite entries are invalid whatever ``valid`` says.
        """
        # Type/dtype identity checks instead of np.asarray: ~1 us less per call in a
        # cache-cold loop; anything else is converted.  Shapes are checked because the
        # kernel does no bounds checking.
        if y.__class__ is not _ndarray or y.dtype is not _F8:
            y = np.asarray(y, dtype=np.float64)
        if y.shape != self._y_shape:
            raise ValueError(f"y must have shape {self._y_shape}, got {y.shape}")
        if valid is None:
            valid = self._all_valid
        else:
            if valid.__class__ is not _ndarray or valid.dtype is not _BOOL:
                valid = np.asarray(valid, dtype=np.bool_)
            if valid.shape != self._y_shape:
                raise ValueError(f"valid must have shape {self._y_shape}, got {valid.shape}")
        if not self._initialised:
            self._initialise(y, valid)
        # Fresh outputs every step (callers keep last step's arrays, see the module docstring),
        # from blocks made ahead (kernels.fresh_outputs; topped up in propagate).
        fresh = self._fresh
        if not fresh:
            fresh.extend(kernels.fresh_outputs(self._out_shapes))
        out, xhat, r, rms, peak = fresh.pop()
        status = _bank_correct(y, valid, self._fmem, self._imem, out)
        if status:                             # a held or non-finite channel (rare)
            self._held(status, y)
        elif not self._shared_masks:           # back to all valid (else: already shared)
            self.valid, self.affected = self._all_valid, self._none_affected
            self._shared_masks = True
        self.xhat = xhat
        self.residual = r
        self.residual_rms = rms
        self.residual_peak = peak
        self.residual_norm = peak if self._peak else rms

    def _held(self, status: int, y: np.ndarray) -> None:
        """After a correct that held channels: the masks, and the non-finite warning."""
        if status & _NONFINITE:
            self.nonfinite_samples += 1
            if self.nonfinite_samples == 1 or self.nonfinite_samples % 1000 == 0:
                log.warning("non-finite measurement(s) on %s treated as invalid (%d sets so far)",
                            [self.channel_names[k] for k in np.flatnonzero(~np.isfinite(y))],
                            self.nonfinite_samples)
        if status & _HELD:
            self.valid = self._mask[:self.n_y] != 0
            self.affected = self._mask[self.n_y:] != 0
            self._shared_masks = False
        elif not self._shared_masks:
            self.valid, self.affected = self._all_valid, self._none_affected
            self._shared_masks = True

    def _initialise(self, y: np.ndarray, valid: np.ndarray) -> None:
        """First measurement set: z = x0 - T2 y0 for every observer (so xhat = x0).

        :func:`companion.kernels.bank_initialise`: without an initial estimate, x0 is the
        mean of the valid channels of each state (the paper's remark: initial conditions
        "correspond to the initial measured value of the states"); channels not valid at
        start are held at what x0 predicts.
        """
        has_x0 = self._x0 is not None
        x0 = self._x0.copy() if has_x0 else np.zeros(N_STATE)
        kernels.bank_initialise(y, valid, x0, has_x0, self._fmem, self._imem)
        self._x0 = x0
        self.xhat = self._xh.copy()
        self._initialised = True
        log.debug("observer bank initialised at xhat = %s", np.array2string(x0, precision=3))

    def propagate(self, du: np.ndarray) -> None:
        """Time update z[k] -> z[k+1] with the input deviation applied over the step.

        Parameters
        ----------
        du : (4,) ``u_applied - u0`` (N, N, N, N m): the generalised input that the plant
            actually received for [t_k, t_k+1) (after saturation).  Non-finite entries are
            replaced by 0 (hover trim) so that nothing non-finite reaches z.
        """
        if not self._initialised:
            log.debug("propagate before the first correct: ignored")
            return
        if du.__class__ is not _ndarray or du.dtype is not _F8:     # as in correct
            du = np.asarray(du, dtype=np.float64)
        if du.shape != _DU_SHAPE:
            raise ValueError(f"du must have shape {_DU_SHAPE}, got {du.shape}")
        if _bank_propagate(du, self._fmem, self._imem):
            log.warning("non-finite input deviation %s replaced by 0", du)
        self._mu = None                        # mu is copied out when read (only tests do)
        if len(self._fresh) < 2:               # top up after the command went out, not in correct
            self._fresh.extend(kernels.fresh_outputs(self._out_shapes))

    def step(self, y: np.ndarray, valid: np.ndarray | None, du_previous: np.ndarray) -> None:
        """Convenience for simulations: ``propagate(du_previous)`` then ``correct(y, valid)``."""
        self.propagate(du_previous)
        self.correct(y, valid)

