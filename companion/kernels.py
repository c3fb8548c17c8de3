"""Compiled per-step kernels of the observer bank and the tracker (numba, no fastmath).

The per-step math of :class:`companion.estimation.ObserverBank` (``correct``, ``propagate``),
:class:`companion.control.Tracker` (``step``, ``gain``) and the motor-lag input of
:func:`companion.core_kernels.core_propagate` (:func:`lagged_input_into`).  Those classes keep the public
API, the input checks, the logging and the fresh output arrays; the kernels only compute,
writing into arrays the caller passes in.  Why compiled: with 5 observers x 12 states and 14
channels every array is tiny, so the numpy version spent most of its ~150 us per step in call
overhead; the kernels cost a few us, most of it numba's argument unboxing.

Packed memory: each class keeps its constants *and* its persistent state in one float64 and
one int64 array (:func:`bank_memory`, :func:`tracker_memory`; layouts in their docstrings),
because every array argument costs about 0.3 us per call in a cache-cold control loop
(measured: a no-op kernel with 1 array argument 2.2 us, with 11 arguments 5.2 us).  The
classes hold named numpy views into them for their Python side.

Determinism: ``@njit(cache=True)`` without ``fastmath``, so floating-point operations are
not reordered by the compiler.  Every product is an explicit loop here (no BLAS call, whose
summation order depends on the library build and the CPU kernel), and the Python classes
call these kernels rather than keeping a numpy copy of the math, so a run gives the same
numbers in a Python process and in the compiled engine.  The results equal the dense numpy
formulation up to summation order (about 1e-15 relative, tested to 1e-12 in
``tests/test_companion_kernels.py``).  Skipping exact zeros (sparse T2, W) changes no sum.

Compilation: every kernel has an explicit signature, so it is compiled (or loaded from the
on-disk cache in ``companion/__pycache__``) when this module is imported, never lazily in a
control step -- a lockstep plant waits at most 5 s for its first command.  The signatures are
exact: float64 / bool / int64 arrays, C-contiguous except the per-step inputs (inputs typed
read-only, which also accepts writable arrays); the callers convert and check shapes, since
there is no bounds checking.

Frames and units are the callers' (ENU world, FLU body, SI, rad); see the docstrings.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from design.conventions import IPSI, N_INPUT, N_STATE

__all__ = ["bank_memory", "bank_initialise", "bank_correct", "bank_propagate", "tracker_memory",
           "tracker_step", "tracker_gain", "tracker_reset", "lagged_input_into",
           "matvec_into", "desaturate_into", "weights", "entry_point", "fresh_outputs",
           "NONFINITE", "HELD", "HEADING_FRAME", "PAPER_LPV", "detector_step", "DET_GOS",
           "DET_GATES", "DET_CUSUM", "DET_KF_BANK", "bank_gate", "bank_raw_residual", "G_INV_SIGMA",
           "G_LIMIT", "G_SINCE", "G_COUNT", "G_READMIT", "G_NU", "G_DY", "G_ROWS", "G_IN",
           "G_ENDED", "G_HOLD", "G_HSINCE", "G_ARMED", "G_HEND", "G_HMEAN", "G_HLAST"]

# The kernels use these literals, not the design.conventions names: numba freezes globals
# into the cached machine code and invalidates the cache only when *this* file changes, so a
# constant imported from elsewhere could go stale.  The assert ties them to the conventions.
_NS = 12          # N_STATE
_NU = 4           # N_INPUT
_IPSI = 3         # IPSI
assert (_NS, _NU, _IPSI) == (N_STATE, N_INPUT, IPSI), "kernels.py constants out of date"

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_EPS = 2.220446049250313e-16   # np.finfo(float).eps (a literal, for the cache reason above)
assert _EPS == np.finfo(np.float64).eps

#: bank_correct status bits.
NONFINITE = 1     # some y entry was non-finite (treated as invalid)
HELD = 2          # some channel was invalid (or non-finite) and held at its last valid value

#: Tracker formulations.
HEADING_FRAME = 0
PAPER_LPV = 1

_f8 = types.float64
_i8 = types.int64
_b1 = types.boolean
# Outputs / in-place state: writable C arrays.  Inputs: read-only C arrays, which also
# accept writable ones (so a caller may pass a read-only array, e.g. ObserverBank.valid).
_F1, _F2 = _f8[::1], _f8[:, ::1]
_I1 = _i8[::1]


def _ro(dtype: types.Type, ndim: int) -> types.Array:
    return types.Array(dtype, ndim, "C", readonly=True)


_R1 = _ro(_f8, 1)
_R2 = _ro(_f8, 2)
# Per-step inputs from callers (y, valid, du, xhat, reference): any layout, so a strided
# view needs no copy and the callers only check the type, dtype and shape (cheap).
_A1 = types.Array(_f8, 1, "A", readonly=True)
_AB1 = types.Array(_b1, 1, "A", readonly=True)


# =========================================================================== products
@njit(types.void(_R2, _A1, _F1), cache=True, _nrt=False)
def matvec_into(A: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """``out = A x`` for a C-contiguous (n, m) ``A``: each row summed in column order from 0.0.

    The companion's small matrix-vector products (mixer ``U = M F``, allocation
    ``F = M^-1 U``), for its Python classes and the compiled core alike.  ``out`` (n,) must
    not alias ``x``.  Allocation-free, no reference counting.
    """
    n, m = A.shape
    for i in range(n):
        acc = 0.0
        for j in range(m):
            acc += A[i, j] * x[j]
        out[i] = acc


# =========================================================================== weights
@njit(types.void(_f8, _R1, _f8, _F1), cache=True)
def weights(psi: float, vertices: np.ndarray, inv_sigma: float, out: np.ndarray) -> None:
    """Scheduling weights mu(psi) (h,) into ``out``: :func:`design.lpv.scheduling_weights`.

    psi (rad, any branch), vertices (h,) rad, inv_sigma = 1 / sigma (1/rad).  Gaussian of
    the wrapped difference psi - vertex, shifted by its maximum before ``exp`` (no
    underflow of the normalisation far from every vertex), normalised to sum 1.  The same
    operations in the same order as ``companion.estimation._weights_function``.
    """
    h = vertices.shape[0]
    m = -math.inf
    for i in range(h):
        d = ((psi - vertices[i] + _PI) % _TWO_PI - _PI) * inv_sigma
        e = -0.5 * (d * d)
        out[i] = e
        if e > m:
            m = e
    s = 0.0
    for i in range(h):
        w = math.exp(out[i] - m)
        out[i] = w
        s += w
    s = 1.0 / s
    for i in range(h):
        out[i] = out[i] * s


# =========================================================================== bank
# imem header slots of the bank (offsets are into fmem unless noted).
B_NOBS, B_NY, B_H = 0, 1, 2
B_SCHED = 3       # -1: every observer on its own psi; else the row whose psi schedules all
B_UNWRAP = 4      # row whose psi estimate the yaw channels are unwrapped near
B_XH = 5          # kernel's copy of xhat (n_obs, 12): unwrap reference and schedule
B_INVSIG = 6      # 1 / sigma (1/rad)
B_VERT = 7        # vertices (h,) rad
B_CVAL = 8        # nonzero values of T2_j then W_j per observer (row-major)
B_MT = 9          # propagation matrices (n_obs, nv, h * 12)
B_MASK = 10       # imem offset: used-valid per channel (n_y), then affected per observer
B_USES = 11       # imem offset: uses (n_obs, n_y) 0/1
B_STATE = 12      # imem offset: state index measured by each channel (n_y)
B_PTR = 13        # imem offset: T2_j entries [ptr[2j], ptr[2j+1]), W_j [ptr[2j+1], ptr[2j+2])
B_PAIR = 14       # imem offset: (row, channel) of each cval entry
B_MU = 15         # weights of each observer's current blend (n_obs, h)
B_SCR = 16        # scratch: propagate's z_j+ (12), then v_j (12 + 4 + n_y)
B_STEP = 17       # blend step (rad): re-blend when psi has moved farther from the blend's
B_PSIB = 18       # psi (rad) of each observer's current blend (n_obs; NaN: none yet)
B_MB = 19         # each observer's blended [Phi | Gamma_u | Gamma_y] (n_obs, nv, 12)
B_NBLEND = 20     # count of re-blends since the memory was made (imem value, not offset)
_B_HEADER = 21

DEFAULT_BLEND_STEP_RAD = 0.02
"""How far (rad) the scheduling psi may move from the psi of an observer's blended matrices
before they are blended again.

Between re-blends the time update costs one (12, nv) product instead of h.  The observer LMIs
(design.synthesis) hold with one Lyapunov matrix P at every vertex, so they hold for every mu
in the simplex: a blend kept while psi moves is still a certified observer, whose model is off
by about ``step * ||d Rot / d psi|| = step`` (0.02 rad = 1.1 deg here) against 0.086, the
eight-vertex blend's own worst departure from Rot(psi) (design.lpv).  The step sits above the
scheduling psi's own noise: the estimates carry the yaw channels' noise through T2, about
0.01 rad from one step to the next (with a 0.01 rad step 15 % of observer steps re-blend on
``paper``, with 0.02 rad 2 %, ``realistic`` 6 %).  Against a blend at every step the paper
and realistic scenarios keep their detection and isolation times (paper's y alarm clears one
4 ms set later, 25.176 s) and the 10 h fault-free campaigns their alarm counts."""


def bank_memory(T2_full: np.ndarray, W_full: np.ndarray, uses: np.ndarray,
                state_of_channel: np.ndarray, Phi: list[np.ndarray], Gamma_u: list[np.ndarray],
                Gamma_y_full: list[np.ndarray], vertices_rad: np.ndarray,
                sigma_rad: float,
                blend_step_rad: float = DEFAULT_BLEND_STEP_RAD) -> tuple[np.ndarray, np.ndarray]:
    """The bank's packed memory ``(fmem, imem)`` for :func:`bank_correct` / :func:`bank_propagate`.

    Parameters (n_obs observers, n_y channels, h vertices)
    ----------
    T2_full : (n_obs, 12, n_y) ``xhat_j = z_j + T2_j y`` (zero columns: unused channels).
    W_full : (n_obs, n_y, n_y) residual weights ``r_j = W_j (y - C xhat_j)``, scattered.
    uses : (n_obs, n_y) bool, observer j uses channel c.
    state_of_channel : (n_y,) index of the state channel c measures (rows of C).
    Phi, Gamma_u, Gamma_y_full : per observer (h, 12, 12), (h, 12, 4), (h, 12, n_y)
        (Gamma_y scattered into the 14 channels, zero columns where unused).
    vertices_rad, sigma_rad : scheduling vertices and width (rad).
    blend_step_rad : :data:`DEFAULT_BLEND_STEP_RAD`; 0 blends at every change of psi.

    Layout
    ------
    fmem (float64): ``[0, nv)`` the work vector ``v = [z_1 .. z_n; du; y_held]``
    (nv = 12 n_obs + 4 + n_y), then at the ``imem[B_*]`` offsets: the xhat copy, 1/sigma,
    the vertices, the sparse ``correct`` values (T2 and W are >90 % zeros: a selection
    pseudo-inverse and a noise normalisation), ``Mt[j, k, i*12 + s] =
    [Phi_ji | Gamma_u_ji | Gamma_y_ji][s, k]`` acting on ``v_j = [z_j; du; y]`` -- dense
    although about half zero: a sparse row format measured slower than this layout, whose
    blend loop reads 12 contiguous values per vertex (vectorised) --
    the weights mu (n_obs, h) of each observer's current blend, bank_propagate's scratch, the
    blend step (rad), the psi of each current blend (NaN: none) and the blended matrices
    ``Mb[j, k, s] = sum_i mu_ji Mt[j, k, i*12 + s]``.
    imem (int64): the header (``B_*`` slots, sizes, schedule rows, offsets), then mask, uses,
    state_of_channel, pointers, pairs.  The schedule rows are written by the bank.
    """
    n_obs, _, ny = T2_full.shape
    h = Phi[0].shape[0]
    nz = n_obs * _NS
    nv = nz + _NU + ny
    vals: list[float] = []
    pairs: list[int] = []
    ptr = [0]
    for j in range(n_obs):
        for Mj in (T2_full[j], W_full[j]):
            rows, cols = np.nonzero(Mj)           # row-major order
            vals.extend(Mj[rows, cols].tolist())
            pairs.extend(np.column_stack([rows, cols]).ravel().tolist())
            ptr.append(len(vals))
    Mt = np.zeros((n_obs, nv - nz + _NS, h * _NS))
    for j in range(n_obs):
        blk = np.concatenate([Phi[j], Gamma_u[j], Gamma_y_full[j]], axis=2)  # (h, 12, 16+ny)
        Mt[j] = blk.transpose(2, 0, 1).reshape(blk.shape[2], h * _NS)
    f_parts = [np.zeros(nv), np.zeros(nz), [1.0 / float(sigma_rad)],
               np.asarray(vertices_rad, dtype=float).ravel(), np.asarray(vals, dtype=float),
               Mt.ravel(), np.zeros(n_obs * h), np.zeros(_NS + nv - nz + _NS),
               [float(blend_step_rad)], np.full(n_obs, np.nan),
               np.zeros(n_obs * (nv - nz + _NS) * _NS)]
    if not 0.0 <= blend_step_rad < math.pi:          # (NaN fails too)
        raise ValueError(f"blend_step_rad must be in [0, pi) rad, got {blend_step_rad!r}")
    f_off = np.cumsum([0] + [len(p) for p in f_parts])
    i_parts = [np.zeros(_B_HEADER, dtype=np.int64), np.zeros(ny + n_obs, dtype=np.int64),
               np.asarray(uses, dtype=np.int64).ravel(),
               np.asarray(state_of_channel, dtype=np.int64).ravel(),
               np.asarray(ptr, dtype=np.int64), np.asarray(pairs, dtype=np.int64)]
    i_off = np.cumsum([0] + [len(p) for p in i_parts])
    fmem = np.ascontiguousarray(np.concatenate(f_parts), dtype=np.float64)
    imem = np.ascontiguousarray(np.concatenate(i_parts), dtype=np.int64)
    imem[B_NOBS], imem[B_NY], imem[B_H] = n_obs, ny, h
    imem[B_SCHED], imem[B_UNWRAP] = -1, 0
    imem[B_XH], imem[B_INVSIG], imem[B_VERT], imem[B_CVAL], imem[B_MT], imem[B_MU] = f_off[1:7]
    imem[B_SCR], imem[B_STEP], imem[B_PSIB], imem[B_MB] = f_off[7:11]
    imem[B_NBLEND] = 0
    imem[B_MASK], imem[B_USES], imem[B_STATE], imem[B_PTR], imem[B_PAIR] = i_off[1:6]
    return fmem, imem


@njit(types.void(_A1, _AB1, _F1, _b1, _F1, _I1), cache=True, _nrt=False)
def bank_initialise(y: np.ndarray, valid: np.ndarray, x0: np.ndarray, has_x0: bool,
                    fmem: np.ndarray, imem: np.ndarray) -> None:
    """First measurement set: ``z_j = x0 - T2_j y0`` for every observer, so ``xhat_j = x0``.

    Parameters
    ----------
    y : (n_y,) measurements, SI, ENU/FLU (yaw channels any branch; non-finite allowed).
    valid : (n_y,) channel received; a non-finite y counts as invalid.
    x0 : (12,) the initial estimate when ``has_x0``; otherwise written: the mean of the
        valid channels of each state (0 where none), the yaw channels first unwrapped near
        the first valid one (so the mean cannot straddle +-pi).
    fmem, imem : :func:`bank_memory`, written: the held y of the work vector is ``y0`` --
        ``y`` where valid, ``C x0`` (the state the channel measures) elsewhere, the yaw
        channels unwrapped near ``x0``'s psi -- then z and the xhat copy.

    ``T2_j y0`` is formed from the sparse T2 entries as :func:`bank_correct` forms it.
    Called by ``ObserverBank.correct`` and the compiled core alike.  Scratch: the counts
    per state live in bank_propagate's scratch (no allocation, no reference counting).
    """
    n_obs, ny = imem[B_NOBS], imem[B_NY]
    nz = n_obs * _NS
    iy = nz + _NU
    o_xh, o_val, o_state = imem[B_XH], imem[B_CVAL], imem[B_STATE]
    o_ptr, o_pair = imem[B_PTR], imem[B_PAIR]
    y0 = fmem[iy:iy + ny]
    if not has_x0:
        cnt = fmem[imem[B_SCR]:imem[B_SCR] + _NS]
        first = -1
        for c in range(ny):
            ok = math.isfinite(y[c]) and valid[c]
            y0[c] = y[c] if ok else 0.0
            if ok and first < 0 and imem[o_state + c] == _IPSI:
                first = c
        if first >= 0:
            ref = y0[first]
            for c in range(ny):
                if imem[o_state + c] == _IPSI and math.isfinite(y[c]) and valid[c]:
                    y0[c] = ref + ((y0[c] - ref + _PI) % _TWO_PI - _PI)
        for s in range(_NS):
            x0[s] = 0.0
            cnt[s] = 0.0
        for c in range(ny):
            if math.isfinite(y[c]) and valid[c]:
                s = imem[o_state + c]
                x0[s] += y0[c]
                cnt[s] += 1.0
        for s in range(_NS):
            x0[s] = x0[s] / cnt[s] if cnt[s] > 0.0 else 0.0
    for c in range(ny):
        s = imem[o_state + c]
        y0[c] = y[c] if (math.isfinite(y[c]) and valid[c]) else x0[s]
        if s == _IPSI:
            y0[c] = x0[_IPSI] + ((y0[c] - x0[_IPSI] + _PI) % _TWO_PI - _PI)
    for j in range(n_obs):
        z0 = j * _NS
        for s in range(_NS):
            fmem[z0 + s] = 0.0
        for t in range(imem[o_ptr + 2 * j], imem[o_ptr + 2 * j + 1]):   # T2_j y0
            s, c = imem[o_pair + 2 * t], imem[o_pair + 2 * t + 1]
            fmem[z0 + s] += fmem[o_val + t] * y0[c]
        for s in range(_NS):
            fmem[z0 + s] = x0[s] - fmem[z0 + s]
            fmem[o_xh + z0 + s] = x0[s]


@njit(cache=True, _nrt=False)
def _rms_peak(residual: np.ndarray, j: int, p: int, rms: np.ndarray,
              peak: np.ndarray) -> None:
    """Observer j's ``rms[j] = ||r_j||_2 / sqrt(p)`` (p channels used) and
    ``peak[j] = ||r_j||_inf`` from ``residual`` (n_obs, n_y)."""
    ss = 0.0
    mx = 0.0
    for r in range(residual.shape[1]):
        a = residual[j, r]
        ss += a * a
        if abs(a) > mx:
            mx = abs(a)
    rms[j] = math.sqrt(ss * (1.0 / p)) if p > 0 else 0.0
    peak[j] = mx


@njit(_i8(_A1, _AB1, _F1, _I1, _F1), cache=True, _nrt=False)
def bank_correct(y: np.ndarray, valid: np.ndarray, fmem: np.ndarray, imem: np.ndarray,
                 out: np.ndarray) -> int:
    """Measurement update of every observer (``ObserverBank.correct`` after its checks).

    Parameters
    ----------
    y : (n_y,) measurements, SI, ENU/FLU (yaw channels any branch; non-finite allowed).
    valid : (n_y,) channel received this step.
    fmem, imem : :func:`bank_memory`.  The held y in the work vector is updated: valid
        finite channels take y, the others keep their held value (a NaN is never read),
        then the yaw channels (state psi) are unwrapped near the psi estimate of row
        ``imem[B_UNWRAP]`` of the xhat copy (rad).  The mask and the xhat copy are written.
    out : (n_obs * (12 + n_y + 2),) written, in this order: xhat (n_obs, 12)
        ``z_j + T2_j y``; residual (n_obs, n_y) ``W_j (y - C xhat_j)`` (dimensionless, zero
        where unused); rms (n_obs,) ``||r_j||_2 / sqrt(p_j)``; peak (n_obs,) ``||r_j||_inf``.

    Returns
    -------
    status bits: :data:`NONFINITE`, :data:`HELD`.

    Without reference counting (``_nrt=False``): nothing here allocates or keeps a reference.
    """
    n_obs, ny = imem[B_NOBS], imem[B_NY]
    iy = n_obs * _NS + _NU
    o_xh, o_val = imem[B_XH], imem[B_CVAL]
    o_mask, o_uses, o_state = imem[B_MASK], imem[B_USES], imem[B_STATE]
    o_ptr, o_pair = imem[B_PTR], imem[B_PAIR]
    psi_ref = fmem[o_xh + imem[B_UNWRAP] * _NS + _IPSI]
    nz = n_obs * _NS
    xhat = out[:nz].reshape((n_obs, _NS))
    residual = out[nz:nz + n_obs * ny].reshape((n_obs, ny))
    rms = out[nz + n_obs * ny:nz + n_obs * ny + n_obs]
    peak = out[nz + n_obs * ny + n_obs:nz + n_obs * ny + 2 * n_obs]
    status = 0
    for c in range(ny):
        v = y[c]
        finite = math.isfinite(v)
        if not finite:
            status |= NONFINITE
        ok = finite and valid[c]
        imem[o_mask + c] = 1 if ok else 0
        if ok:
            fmem[iy + c] = v
        else:
            status |= HELD
        if imem[o_state + c] == _IPSI:
            a = fmem[iy + c]
            fmem[iy + c] = psi_ref + ((a - psi_ref + _PI) % _TWO_PI - _PI)
    for j in range(n_obs):
        fed_held = 0
        p = 0
        for c in range(ny):
            if imem[o_uses + j * ny + c] != 0:
                p += 1
                if imem[o_mask + c] == 0:
                    fed_held = 1
        imem[o_mask + ny + j] = fed_held
        z0 = j * _NS
        for s in range(_NS):
            xhat[j, s] = fmem[z0 + s]
        for t in range(imem[o_ptr + 2 * j], imem[o_ptr + 2 * j + 1]):
            s, c = imem[o_pair + 2 * t], imem[o_pair + 2 * t + 1]
            xhat[j, s] += fmem[o_val + t] * fmem[iy + c]
        for r in range(ny):
            residual[j, r] = 0.0
        for t in range(imem[o_ptr + 2 * j + 1], imem[o_ptr + 2 * j + 2]):
            r, c = imem[o_pair + 2 * t], imem[o_pair + 2 * t + 1]
            # W's nonzero columns are channels j uses: the innovation y_c - xhat_j[state(c)]
            residual[j, r] += fmem[o_val + t] * (fmem[iy + c] - xhat[j, imem[o_state + c]])
        _rms_peak(residual, j, p, rms, peak)
        for s in range(_NS):
            fmem[o_xh + z0 + s] = xhat[j, s]
    return status


# Rows of the gate table (G_ROWS, n_y) of :func:`bank_gate` (float64).
G_INV_SIGMA = 0   # 1 / channel noise sigma (state units^-1)
G_LIMIT = 1       # gate in sigmas (0: channel never gated)
G_SINCE = 2       # time the channel's current gated run began (s; NaN: not gated)
G_COUNT = 3       # gated samples so far (outliers)
G_READMIT = 4     # 1: re-admitted after hold_s, until its innovation is back inside
G_NU = 5          # last normalised innovation |y - yhat| / sigma (0 when not tested)
G_DY = 6          # y - y_sub of this set (0 where not gated): what the residuals add back
G_IN = 7          # consecutive samples back inside while gated (held: the time they came back)
G_ENDED = 8       # length (s) of a gated run that ended inside the gate in this set, else 0
G_HOLD = 9        # isolation hold limit in sigmas (0: never held; see bank_gate)
G_HSINCE = 10     # time the channel's current isolation hold began (s; NaN: not held)
G_ARMED = 11      # 1: the held channel's mean has been beyond G_HOLD / 2 in this hold
G_HEND = 12       # time the channel's last armed hold ended inside (s; NaN: never)
G_HMEAN = 13      # the held channel's moving mean of nu / sigma since its hold began
G_HLAST = 14      # time of its last fresh sample in the hold (s)
G_ROWS = 15


@njit(cache=True, _nrt=False)
def _gate_dominated(c: int, g: float, lim: float, gate: np.ndarray, imem: np.ndarray,
                    o_state: int, ny: int) -> bool:
    """True if another gated channel of channel c's state (``imem[o_state + c]``) is
    further outside its gate (``g2 / lim2 > g / lim``).  Of the channels of one state only
    the one furthest out may start a run: the prediction follows a faulty redundant source
    (a stuck magnetometer while the heading turns), which pushes the healthy channel out
    too."""
    s = imem[o_state + c]
    for c2 in range(ny):
        if c2 != c and imem[o_state + c2] == s and gate[G_LIMIT, c2] > 0.0 \
                and gate[G_NU, c2] * lim > g * gate[G_LIMIT, c2]:
            return True
    return False


@njit(cache=True, _nrt=False)
def _hold_step(t_s: float, c: int, e: float, exit_ratio: float, exit_s: float,
               backoff_s: float, gate: np.ndarray) -> bool:
    """One fresh sample of held channel c (:func:`bank_gate`'s isolation hold), ``e =
    nu / sigma``: True while the hold lasts (the sample is replaced), False when it ends
    with this sample (``G_IN``: the time the samples came back inside, NaN while outside;
    ``G_HMEAN``: the moving mean of e over ``exit_s``, from the hold's start)."""
    recent = t_s - gate[G_HEND, c] < backoff_s      # (False while G_HEND is NaN)
    if math.isnan(gate[G_HSINCE, c]):
        gate[G_HSINCE, c] = gate[G_HLAST, c] = t_s
        gate[G_ARMED, c] = gate[G_HMEAN, c] = 0.0
        gate[G_IN, c] = np.nan
    a = 1.0 - math.exp(-(t_s - gate[G_HLAST, c]) / exit_s) if exit_s > 0.0 else 1.0
    gate[G_HMEAN, c] += a * (e - gate[G_HMEAN, c])
    gate[G_HLAST, c] = t_s
    g = abs(e)
    lim = gate[G_HOLD, c]
    if abs(gate[G_HMEAN, c]) > exit_ratio * lim:
        gate[G_ARMED, c] = 1.0
    if gate[G_ARMED, c] == 0.0:
        return False
    if g <= exit_ratio * lim:
        if math.isnan(gate[G_IN, c]):
            gate[G_IN, c] = t_s
        if t_s - gate[G_IN, c] >= exit_s and not recent:
            gate[G_ENDED, c] = t_s - gate[G_HSINCE, c]
            gate[G_HSINCE, c] = np.nan
            gate[G_HEND, c] = t_s
            return False
    else:
        gate[G_IN, c] = np.nan
    return True


@njit(_i8(_f8, _A1, _AB1, _i8, _b1, _f8, _f8, _i8, _i8, _i8, _f8, _f8, _F2, _F1, _I1,
          _F1), cache=True, _nrt=False)
def bank_gate(t_s: float, y: np.ndarray, valid: np.ndarray, row: int, active: bool,
              hold_s: float, exit_ratio: float, exit_samples: int, keep: int, hold: int,
              hold_exit_s: float, hold_backoff_s: float, gate: np.ndarray,
              fmem: np.ndarray, imem: np.ndarray, y_sub: np.ndarray) -> int:
    """Innovation gate of one set, before :func:`bank_correct`: ``y_sub`` is y with the
    outliers replaced by observer ``row``'s prediction.

    Prediction (before this set's correction): ``yhat_c = [z_row + T2_row y_held]_s``,
    s the state channel c measures, y_held the bank's held measurement of the last set
    (the estimate the bank would give with every channel held).  Normalised innovation
    ``g_c = |y_c - yhat_c| / sigma_c`` (yaw: wrapped to [-pi, pi)), into ``gate[G_NU]``.

    Per channel with ``G_LIMIT = L > 0`` (a received finite sample; a missing one changes
    nothing): a run of outliers starts when ``g_c > L`` and no other channel of the same
    state is further outside its gate (``g / L`` larger) (``active`` only: after the
    decision's convergence window) and lasts until ``g_c <= exit_ratio L`` for
    ``exit_samples`` samples in a row (``G_ENDED`` = its length, s: the glitch
    is over and the estimates never took it).  While it lasts the sample is counted
    (``G_COUNT``) and replaced, ``y_sub_c = y_c - nu_c`` (= yhat_c on y's branch),
    ``gate[G_DY, c] = nu_c`` (:func:`bank_raw_residual` restores the raw residual).
    Re-admission: a run that reaches ``hold_s`` s is let through (``G_READMIT``) until
    ``g_c <= exit_ratio L`` again (a real step, or the sensor really moved: the estimators
    follow it), unless bit c of ``keep`` is set (the decision has isolated the channel's
    unit: FTC has taken over, the run lasts while the isolation does).

    Isolation hold, per channel with bit c of ``hold`` set (``active`` only; the caller
    sets it for the channels of an isolated unit that observer ``row`` does not use, so
    its prediction is free of the fault) and ``G_HOLD = H > 0``: once the moving mean of
    the signed ``nu_c / sigma_c`` over ``hold_exit_s`` (from the isolation on) is beyond
    ``exit_ratio H`` (the hold is *armed*: a persistent offset, which added noise or spikes
    are not) every sample is replaced as above, whatever its size, so no observer
    absorbs the fault while FTC flies on ``row`` (the residuals still see it,
    :func:`bank_raw_residual`), until its samples have stayed within ``g_c <= exit_ratio
    H`` for ``hold_exit_s`` s (``G_ENDED`` = the hold's length, s: the fault is over, and
    the estimates never took it) or the bit is cleared (the isolation is over).  Within
    ``hold_backoff_s`` of the channel's last such end a hold does not end that way (a
    sensor stuck near the truth agrees with it while the vehicle holds still: its episodes
    would otherwise flap on and off); it lasts while the isolation does.  A fault
    smaller than H is not held (sample by sample it cannot be told from the noise: held,
    the observers would take the source's prediction error as well, and the residuals
    could hold the isolation up themselves); until armed the channel's own gate applies as
    without a hold, an armed hold replaces its gated run.  Returns the number of channels
    replaced.
    """
    ny = imem[B_NY]
    iy = imem[B_NOBS] * _NS + _NU
    o_val, o_state, o_ptr, o_pair = imem[B_CVAL], imem[B_STATE], imem[B_PTR], imem[B_PAIR]
    n = 0
    for c in range(ny):                       # pass 1: the innovations
        v = y[c]
        y_sub[c] = v
        gate[G_DY, c] = 0.0
        gate[G_NU, c] = 0.0
        gate[G_ENDED, c] = 0.0
        if not (math.isfinite(v) and valid[c]) or gate[G_INV_SIGMA, c] <= 0.0:
            continue
        s = imem[o_state + c]
        pred = fmem[row * _NS + s]
        for t in range(imem[o_ptr + 2 * row], imem[o_ptr + 2 * row + 1]):
            if imem[o_pair + 2 * t] == s:
                pred += fmem[o_val + t] * fmem[iy + imem[o_pair + 2 * t + 1]]
        nu = v - pred
        if s == _IPSI:
            nu = (nu + _PI) % _TWO_PI - _PI
        gate[G_DY, c] = nu                    # (pass 2 keeps it only where it gates)
        gate[G_NU, c] = abs(nu) * gate[G_INV_SIGMA, c]
    for c in range(ny):                       # pass 2: the gate
        g, lim, nu = gate[G_NU, c], gate[G_LIMIT, c], gate[G_DY, c]
        gate[G_DY, c] = 0.0
        v = y[c]
        held = active and ((hold >> c) & 1) != 0 and gate[G_HOLD, c] > 0.0
        if not held:
            gate[G_HSINCE, c] = np.nan        # (a hold ends with the isolation)
        if not (math.isfinite(v) and valid[c]) or gate[G_INV_SIGMA, c] <= 0.0:
            continue
        if held:
            if _hold_step(t_s, c, nu * gate[G_INV_SIGMA, c], exit_ratio, hold_exit_s,
                          hold_backoff_s, gate):
                gate[G_SINCE, c] = np.nan      # armed: the hold replaces any gated run
                gate[G_READMIT, c] = 0.0
                y_sub[c] = v - nu
                gate[G_DY, c] = nu
                n += 1
                continue
            if gate[G_ARMED, c] != 0.0:
                continue                       # the hold ended with this sample: admitted
            # not armed (yet): the channel's own gate, if any, as without a hold
        if lim <= 0.0:
            continue
        if not active:
            gate[G_SINCE, c] = np.nan
            gate[G_READMIT, c] = 0.0
            continue
        if gate[G_READMIT, c] != 0.0:
            if g <= exit_ratio * lim:
                gate[G_READMIT, c] = 0.0
            continue
        if math.isnan(gate[G_SINCE, c]):
            if g <= lim or _gate_dominated(c, g, lim, gate, imem, o_state, ny):
                continue
            gate[G_SINCE, c] = t_s
            gate[G_IN, c] = 0.0
        else:
            if g <= exit_ratio * lim:
                gate[G_IN, c] += 1.0
                if gate[G_IN, c] >= exit_samples:
                    gate[G_ENDED, c] = t_s - gate[G_SINCE, c]
                    gate[G_SINCE, c] = np.nan
                    continue
            else:
                gate[G_IN, c] = 0.0
            if t_s - gate[G_SINCE, c] >= hold_s and ((keep >> c) & 1) == 0:
                gate[G_READMIT, c] = 1.0
                gate[G_SINCE, c] = np.nan
                continue
        y_sub[c] = v - nu
        gate[G_DY, c] = nu
        gate[G_COUNT, c] += 1.0
        n += 1
    return n


@njit(types.void(_R1, _F1, _I1, _F1), cache=True, _nrt=False)
def bank_raw_residual(dy: np.ndarray, fmem: np.ndarray, imem: np.ndarray,
                      out: np.ndarray) -> None:
    """After :func:`bank_correct` on a gated set: the residuals of the raw measurement.

    ``r_j += W_j dy`` (dy = y - y_sub, :func:`bank_gate`'s ``G_DY`` row), i.e.
    ``r_j = W_j (y - C xhat_j)`` with xhat_j the estimate corrected with y_sub: the
    decision sees the outlier, the estimate does not move with it.  rms and peak of
    ``out`` (bank_correct's layout) are recomputed for the observers that use a gated
    channel.
    """
    n_obs, ny = imem[B_NOBS], imem[B_NY]
    o_val, o_uses, o_ptr, o_pair = imem[B_CVAL], imem[B_USES], imem[B_PTR], imem[B_PAIR]
    nz = n_obs * _NS
    residual = out[nz:nz + n_obs * ny].reshape((n_obs, ny))
    rms = out[nz + n_obs * ny:nz + n_obs * ny + n_obs]
    peak = out[nz + n_obs * ny + n_obs:nz + n_obs * ny + 2 * n_obs]
    for j in range(n_obs):
        touched = False
        for t in range(imem[o_ptr + 2 * j + 1], imem[o_ptr + 2 * j + 2]):
            r, c = imem[o_pair + 2 * t], imem[o_pair + 2 * t + 1]
            if dy[c] != 0.0:
                residual[j, r] += fmem[o_val + t] * dy[c]
                touched = True
        if not touched:
            continue
        p = 0
        for c in range(ny):
            if imem[o_uses + j * ny + c] != 0:
                p += 1
        _rms_peak(residual, j, p, rms, peak)


@njit(cache=True, _nrt=False)
def _blend(j: int, mu: np.ndarray, Mt: np.ndarray, Mb: np.ndarray) -> None:
    """Observer j's blended time-update matrix ``Mb[j, k, s] = sum_i mu[j, i] Mt[j, k, i*12+s]``
    (the transpose of ``sum_i mu_ji [Phi_ji | Gamma_u_ji | Gamma_y_ji]``, vertices summed in
    order from 0.0)."""
    h = mu.shape[1]
    for k in range(Mt.shape[1]):
        for s in range(_NS):
            Mb[j, k, s] = 0.0
        for i in range(h):       # 12 contiguous values of Mt and Mb per vertex
            m = mu[j, i]
            o = i * _NS
            for s in range(_NS):
                Mb[j, k, s] += m * Mt[j, k, o + s]


@njit(_i8(_A1, _F1, _I1), cache=True, _nrt=False)
def bank_propagate(du: np.ndarray, fmem: np.ndarray, imem: np.ndarray) -> int:
    """Time update ``z_j <- M_j(mu_j) [z_j; du; y]``, ``M_j(mu) = sum_i mu_i [Phi_ji | Gamma_u_ji |
    Gamma_y_ji]``.

    Parameters
    ----------
    du : (4,) ``u_applied - u0`` (N, N, N, N m); non-finite entries enter as 0.
    fmem, imem : :func:`bank_memory`; z and du of the work vector are updated.  The
        scheduling psi (rad) is read from the xhat copy: each observer's own
        (``imem[B_SCHED]`` = -1) or that of row ``imem[B_SCHED]`` for all.

    Returns
    -------
    1 if a du entry was non-finite (replaced by 0), else 0.

    The blend ``M_j(mu_j)`` is kept between steps and made again, with the weights
    ``mu_j = mu(psi_j)`` (stored for readers), only when psi_j has moved more than the blend
    step from the psi of the kept blend (wrapped difference; a NaN psi or no blend yet always
    re-blends): :data:`DEFAULT_BLEND_STEP_RAD` says why that keeps the observer certified.
    A kept blend costs one (12, nv) product per observer, a re-blend h more.

    Runs every control step: allocation-free (scratch in fmem) and without reference
    counting (``_nrt=False``: the caller owns the arrays; views made here do not escape).
    """
    n_obs, ny, h = imem[B_NOBS], imem[B_NY], imem[B_H]
    nz = n_obs * _NS
    nv = _NS + _NU + ny
    hs = h * _NS
    o_xh = imem[B_XH]
    inv_sigma = fmem[imem[B_INVSIG]]
    step = fmem[imem[B_STEP]]
    vertices = fmem[imem[B_VERT]:imem[B_VERT] + h]
    Mt = fmem[imem[B_MT]:imem[B_MT] + n_obs * nv * hs].reshape((n_obs, nv, hs))
    Mb = fmem[imem[B_MB]:imem[B_MB] + n_obs * nv * _NS].reshape((n_obs, nv, _NS))
    mu = fmem[imem[B_MU]:imem[B_MU] + n_obs * h].reshape((n_obs, h))
    o_psib = imem[B_PSIB]
    sched = imem[B_SCHED]
    status = 0
    for k in range(_NU):
        d = du[k]
        if not math.isfinite(d):
            d = 0.0
            status = 1
        fmem[nz + k] = d
    o_scr = imem[B_SCR]          # scratch in fmem: no allocation per step
    zn = fmem[o_scr:o_scr + _NS]
    v = fmem[o_scr + _NS:o_scr + _NS + nv]
    for j in range(n_obs):
        row = j if sched < 0 else sched
        psi = fmem[o_xh + row * _NS + _IPSI]
        moved = psi - fmem[o_psib + j]
        if not abs(moved) <= step:           # (a step < pi: no wrap needed to keep it)
            moved = ((moved + _PI) % _TWO_PI) - _PI
        if not abs(moved) <= step:           # NaN (no blend yet, or psi) re-blends too
            weights(psi, vertices, inv_sigma, mu[j])
            _blend(j, mu, Mt, Mb)
            fmem[o_psib + j] = psi
            imem[B_NBLEND] += 1
        z0 = j * _NS
        for k in range(nv):      # v_j = [z_j; du; y]: z_j from this observer's slot
            v[k] = fmem[z0 + k] if k < _NS else fmem[nz + k - _NS]
        for s in range(_NS):
            zn[s] = 0.0
        for k in range(nv):      # zn += Mb[j, k] v[k]: 12 contiguous values per column
            vk = v[k]
            for s in range(_NS):
                zn[s] += Mb[j, k, s] * vk
        for s in range(_NS):      # observer j's update reads only z_j: safe to write back now
            fmem[z0 + s] = zn[s]
    return status


# =========================================================================== tracker
# imem slots of the tracker (offsets into fmem unless noted).
T_FORM, T_CLIP, T_AW, T_PSI, T_NT, T_NPAIR, T_H, T_NA = 0, 1, 2, 3, 4, 5, 6, 7
T_K, T_ALLOC, T_MIXER, T_DT, T_FMIN, T_FMAX, T_INVSIG, T_U0, T_VERT, T_XI = range(8, 18)
T_TRACKED = 18    # imem offset: tracked state indices (nt)
T_PAIRS = 19      # imem offset: (a, b) augmented-state index pairs rotated by Rz(psi)^T
T_KP = 20         # tracker_step's scratch: K(psi) (4, 12 + nt)
_T_HEADER = 21


def tracker_memory(formulation: int, clip: bool, anti_windup: bool, psi_pos: int | None,
                   tracked: np.ndarray, pairs: tuple[tuple[int, int], ...], K: np.ndarray,
                   alloc: np.ndarray, mixer: np.ndarray, dt: float, f_min: float,
                   f_max: float, sigma_rad: float, u0: np.ndarray,
                   vertices_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tracker's packed memory ``(fmem, imem)`` for :func:`tracker_step` / :func:`tracker_gain`.

    fmem (float64): K (h, 4, 12 + nt), allocation ``M^-1`` (U -> motor thrusts N) and mixer
    ``M`` (4, 4) each, dt (s), f_min, f_max (N), 1/sigma (1/rad), u0 (N, N, N, N m), the
    gain vertices (rad), the integrator xi (nt; m s, rad s), then tracker_step's scratch
    for K(psi) (4 (12 + nt)), at the offsets of imem's
    header (``T_*`` slots: formulation, clip, anti_windup, position of psi among the tracked
    states or -1, nt, n_pairs, h, 12 + nt, offsets), followed by the tracked state indices
    and the rotated index pairs.
    """
    K = np.asarray(K, dtype=float)
    h, nu, na = K.shape
    tracked = np.asarray(tracked, dtype=np.int64).ravel()
    nt = tracked.size
    f_parts = [K.ravel(), np.asarray(alloc, dtype=float).ravel(),
               np.asarray(mixer, dtype=float).ravel(), [dt], [f_min], [f_max],
               [1.0 / float(sigma_rad)], np.asarray(u0, dtype=float).reshape(_NU),
               np.asarray(vertices_rad, dtype=float).ravel(), np.zeros(nt), np.zeros(nu * na)]
    f_off = np.cumsum([0] + [len(p) for p in f_parts])
    i_parts = [np.zeros(_T_HEADER, dtype=np.int64), tracked,
               np.asarray(pairs, dtype=np.int64).reshape(-1)]
    i_off = np.cumsum([0] + [len(p) for p in i_parts])
    fmem = np.ascontiguousarray(np.concatenate(f_parts), dtype=np.float64)
    imem = np.ascontiguousarray(np.concatenate(i_parts), dtype=np.int64)
    imem[:T_K] = [formulation, int(clip), int(anti_windup), -1 if psi_pos is None else psi_pos,
                  nt, len(pairs), h, na]
    imem[T_K:T_TRACKED] = f_off[:10]
    imem[T_TRACKED], imem[T_PAIRS] = i_off[1], i_off[2]
    imem[T_KP] = f_off[10]
    return fmem, imem


@njit(cache=True)
def _matvec4(fmem: np.ndarray, off: int, v: np.ndarray, out: np.ndarray) -> None:
    """out = M v for the row-major 4x4 matrix M at fmem[off:off + 16] (sums in column
    order from 0.0: the allocation F = alloc U and the mixer U = M F of the tracker)."""
    for i in range(_NU):
        acc = 0.0
        for j in range(_NU):
            acc += fmem[off + i * _NU + j] * v[j]
        out[i] = acc


@njit(types.void(_f8, _R1, _i8[::1], _F2), cache=True)
def _gain(psi: float, fmem: np.ndarray, imem: np.ndarray, out: np.ndarray) -> None:
    h, na = imem[T_H], imem[T_NA]
    K = fmem[imem[T_K]:imem[T_K] + h * _NU * na].reshape((h, _NU, na))
    if imem[T_FORM] == PAPER_LPV:
        w = np.empty(h)
        weights(psi, fmem[imem[T_VERT]:imem[T_VERT] + h], fmem[imem[T_INVSIG]], w)
        for r in range(_NU):
            for k in range(na):
                out[r, k] = 0.0
        for i in range(h):
            wi = w[i]
            for r in range(_NU):
                for k in range(na):
                    out[r, k] += wi * K[i, r, k]
        return
    c, s = math.cos(psi), math.sin(psi)
    for r in range(_NU):
        for k in range(na):
            out[r, k] = K[0, r, k]
    o_pairs = imem[T_PAIRS]
    for q in range(imem[T_NPAIR]):
        a, b = imem[o_pairs + 2 * q], imem[o_pairs + 2 * q + 1]
        for r in range(_NU):
            ka, kb = K[0, r, a], K[0, r, b]
            out[r, a] = c * ka - s * kb
            out[r, b] = s * ka + c * kb


@njit(types.void(_f8, _R1, _i8[::1], _F2), cache=True)
def tracker_gain(psi: float, fmem: np.ndarray, imem: np.ndarray, out: np.ndarray) -> None:
    """K(psi) (4, 12 + nt) acting on ``[x; xi]`` into ``out`` (psi in rad, any branch).

    heading-frame: ``K[0] @ heading_transform(psi)``, i.e. the (a, b) column pairs of K[0]
    rotated: ``K[:, a] = c K0[:, a] - s K0[:, b]``, ``K[:, b] = s K0[:, a] + c K0[:, b]``;
    paper-lpv: ``sum_i mu_i(psi) K_i`` with the tracker's own vertices and sigma.
    """
    _gain(psi, fmem, imem, out)


@njit(_i8(_A1, _A1, _F1, _I1, _F1), cache=True, _nrt=False)
def tracker_step(xhat: np.ndarray, ref: np.ndarray, fmem: np.ndarray, imem: np.ndarray,
                 out: np.ndarray) -> int:
    """One tracker step (``Tracker.step`` after its checks); see companion/control.py.

    ``U_demand = u0 - K(psi) [xhat; xi]``; motor thrusts ``F = alloc U_demand`` clipped to
    [f_min, f_max] when clipping is on (then ``U = mixer F_clipped``); integrator
    ``xi += dt (ref - C_t xhat)`` (psi error wrapped to [-pi, pi)), an increment frozen
    when, saturated with anti-windup on, its motor-thrust effect ``alloc (-K_xi) dxi``
    would push a clipped motor further past its limit.

    Parameters
    ----------
    xhat : (12,) estimate (SI, ENU/FLU, psi unwrapped).  ref : (nt,) reference (m, rad).
    fmem, imem : :func:`tracker_memory`; the integrator in fmem is advanced.
    out : (16 + nt,) written, in this order (4 each): applied U (N, N, N, N m), motor
        thrust / f_max, demanded U, applied motor thrusts (N, MOTOR_NAMES order); then the
        integrator after this step (nt,; a copy of fmem's).

    Returns
    -------
    -1 if xhat or ref is non-finite (nothing written, nothing advanced: the caller holds
    its previous command), 1 if a motor was clipped, else 0.

    Runs every control step: allocation-free (K(psi) in fmem's scratch) and without
    reference counting (``_nrt=False``; views made here do not escape).
    """
    total = 0.0
    for k in range(xhat.shape[0]):
        total += xhat[k]
    for k in range(ref.shape[0]):
        total += ref[k]
    if not math.isfinite(total):       # NaN/inf propagate through the sum (the old guard)
        return -1
    nt, na = imem[T_NT], imem[T_NA]
    U, motors = out[0:_NU], out[_NU:2 * _NU]
    U_demand, thrust = out[2 * _NU:3 * _NU], out[3 * _NU:4 * _NU]
    xi_next = out[4 * _NU:4 * _NU + nt]
    o_alloc, o_mixer, o_u0, o_xi = imem[T_ALLOC], imem[T_MIXER], imem[T_U0], imem[T_XI]
    o_tr = imem[T_TRACKED]
    Kp = fmem[imem[T_KP]:imem[T_KP] + _NU * na].reshape((_NU, na))   # scratch, no allocation
    _gain(xhat[_IPSI], fmem, imem, Kp)
    for r in range(_NU):
        U_demand[r] = 0.0
    for k in range(na):
        xk = xhat[k] if k < _NS else fmem[o_xi + k - _NS]
        for r in range(_NU):
            U_demand[r] += Kp[r, k] * xk
    for r in range(_NU):
        U_demand[r] = fmem[o_u0 + r] - U_demand[r]
    _matvec4(fmem, o_alloc, U_demand, thrust)
    f_min, f_max = fmem[imem[T_FMIN]], fmem[imem[T_FMAX]]
    saturated = False
    if imem[T_CLIP] != 0:
        for m in range(_NU):
            if thrust[m] > f_max or thrust[m] < f_min:
                saturated = True
    hi = 0                                    # bit m: motor m clipped at f_max / f_min
    lo = 0
    if saturated:
        for m in range(_NU):
            if thrust[m] > f_max:
                hi |= 1 << m
            if thrust[m] < f_min:
                lo |= 1 << m
            thrust[m] = min(max(thrust[m], f_min), f_max)
        _matvec4(fmem, o_mixer, thrust, U)
    else:
        for r in range(_NU):
            U[r] = U_demand[r]
    for m in range(_NU):
        motors[m] = thrust[m] / f_max
    dt = fmem[imem[T_DT]]
    psi_pos = imem[T_PSI]
    for q in range(nt):
        e = ref[q] - xhat[imem[o_tr + q]]
        if q == psi_pos:
            e = (e + _PI) % _TWO_PI - _PI
        xi_next[q] = dt * e                   # the increment, for now
    if saturated and imem[T_AW] != 0:
        for q in range(nt):
            d = xi_next[q]
            deepen = False
            for m in range(_NU):
                g = 0.0
                for r in range(_NU):
                    g += fmem[o_alloc + m * _NU + r] * (-Kp[r, _NS + q])
                contrib = g * d
                if (contrib > 0.0 and (hi >> m) & 1) or (contrib < 0.0 and (lo >> m) & 1):
                    deepen = True
            if deepen:
                xi_next[q] = 0.0
    for q in range(nt):
        x = fmem[o_xi + q] + xi_next[q]
        xi_next[q] = x
        fmem[o_xi + q] = x
    return 1 if saturated else 0


@njit(types.void(_A1, _F1, _I1), cache=True)
def tracker_reset(x: np.ndarray, fmem: np.ndarray, imem: np.ndarray) -> None:
    """Integrator where the feedback vanishes at ``x``: ``K_xi xi = -K_x x`` at K(psi of x).

    ``x`` (12,) estimate (SI, ENU/FLU); ``K = [K_x | K_xi]`` is :func:`tracker_gain` at
    ``x``'s psi; ``xi`` (nt,) the least-squares solution (``np.linalg.lstsq`` with numpy's
    default ``rcond = eps max(4, nt)``), written into fmem's integrator.  The first command
    after it is the hover trim.  ``Tracker.reset`` and the compiled core both call this.
    """
    nt, na = imem[T_NT], imem[T_NA]
    Kp = fmem[imem[T_KP]:imem[T_KP] + _NU * na].reshape((_NU, na))   # scratch
    _gain(x[_IPSI], fmem, imem, Kp)
    Kxi = np.empty((_NU, nt))
    b = np.empty(_NU)
    for r in range(_NU):
        acc = 0.0
        for k in range(_NS):
            acc += Kp[r, k] * x[k]
        b[r] = -acc
        for q in range(nt):
            Kxi[r, q] = Kp[r, _NS + q]
    xi = np.linalg.lstsq(Kxi, b, _EPS * max(_NU, nt))[0]
    o = imem[T_XI]
    for q in range(nt):
        fmem[o + q] = xi[q]


# =========================================================================== motor lag
@njit(types.void(_A1, _F1, _F2, _F2, _F1, _f8, _f8, _F1), cache=True)
def lagged_input_into(du: np.ndarray, u0: np.ndarray, alloc: np.ndarray, mixer: np.ndarray,
                      F_lag: np.ndarray, lag_a: float, lag_avg: float,
                      out: np.ndarray) -> None:
    """The input deviation the bank propagates with over one tick of a first-order motor
    lag, into ``out`` (u0.shape,) (N, N, N, N m).

    ``Fc = alloc (du + u0)``; ``out = mixer (Fc + (F_lag - Fc) lag_avg) - u0`` (the
    tick-average thrusts) and ``F_lag = Fc + (F_lag - Fc) lag_a`` (at the tick's end), with
    ``lag_a = exp(-dt / tau)`` and ``lag_avg = tau / dt (1 - lag_a)``.  Written into ``out``
    for compiled callers without reference counting (companion.core_kernels.core_propagate).
    """
    # element-wise steps as loops (numba's array expressions take seconds to compile), the
    # products through matvec_into (sums in column order)
    n, m = u0.shape[0], alloc.shape[0]
    u = np.empty(n)
    for i in range(n):
        u[i] = du[i] + u0[i]
    Fc = np.empty(m)
    matvec_into(alloc, u, Fc)
    Favg = np.empty(m)
    for i in range(m):
        d = F_lag[i] - Fc[i]
        Favg[i] = Fc[i] + d * lag_avg
        F_lag[i] = Fc[i] + d * lag_a
    matvec_into(mixer, Favg, out)
    for i in range(n):
        out[i] = out[i] - u0[i]


# =========================================================================== wire clamp
@njit(_f8(_F1, _F1, _f8), cache=True, _nrt=False)
def _max_step(F0: np.ndarray, g: np.ndarray, f_max: float) -> float:
    """Largest s in [0, 1] with 0 <= F0 + s g <= f_max (F0 feasible)."""
    s = 1.0
    for i in range(F0.shape[0]):
        f, d = F0[i], g[i]
        if d > 0.0 and f + d > f_max:
            v = (f_max - f) / d
            if v < s:
                s = v
        elif d < 0.0 and f + d < 0.0:
            v = -f / d
            if v < s:
                s = v
    return 0.0 if 0.0 > s else s


@njit(_f8(_f8, _f8, _f8), cache=True, _nrt=False)
def _clip(v: float, lo: float, hi: float) -> float:
    """np.clip of one value (max with lo, then min with hi; NaN stays NaN)."""
    if v < lo:
        v = lo
    if v > hi:
        v = hi
    return v


@njit(types.void(_A1, _R2, _f8, _F1), cache=True)
def desaturate_into(U_demand: np.ndarray, alloc: np.ndarray, f_max: float,
                    F: np.ndarray) -> None:
    """Motor thrusts ``F`` (N) in [0, f_max] closest in priority to the demand ``U_demand``.

    The wire-side safety net (:func:`companion.app.desaturate`, the compiled core alike):
    ``U_demand`` (4,) N, N, N, N m (non-finite entries taken as 0), ``alloc`` (4, 4) maps U
    to motor thrusts.  ``F = alloc U`` if that is inside [0, f_max]; otherwise keep the
    total thrust U1 (clipped to [0, 4 f_max]), scale the roll/pitch torques U2, U3 down by
    the largest feasible step, and only if all of those fit, add as much of the yaw torque
    U4 as fits; finally clip each motor to [0, f_max].
    """
    n = U_demand.shape[0]
    U = np.empty(n)
    for i in range(n):
        U[i] = U_demand[i] if math.isfinite(U_demand[i]) else 0.0
    matvec_into(alloc, U, F)
    m = F.shape[0]
    inside = True                             # F.min() >= 0 and F.max() <= f_max
    for i in range(m):
        if not (F[i] >= 0.0 and F[i] <= f_max):   # (a NaN fails both)
            inside = False
    if inside:
        return
    u1 = _clip(U[0], 0.0, 4.0 * f_max if math.isfinite(f_max) else U[0])
    tilt = np.empty(m)
    for i in range(m):
        F[i] = alloc[i, 0] * u1               # base
        tilt[i] = alloc[i, 1] * U[1] + alloc[i, 2] * U[2]
    s_tilt = _max_step(F, tilt, f_max)
    for i in range(m):
        F[i] = F[i] + s_tilt * tilt[i]        # F0
    if s_tilt < 1.0:
        for i in range(m):
            F[i] = _clip(F[i], 0.0, f_max)
        return
    yaw = tilt
    for i in range(m):
        yaw[i] = alloc[i, 3] * U[3]
    s_yaw = _max_step(F, yaw, f_max)
    for i in range(m):
        F[i] = _clip(F[i] + s_yaw * yaw[i], 0.0, f_max)


# =========================================================================== detectors
#: detector_step kinds (companion.detectors.DETECTOR_CODES).
DET_GOS, DET_GATES, DET_CUSUM, DET_KF_BANK = 0, 1, 2, 3
_DET_GATES, _DET_CUSUM = 1, 2     # literals for the cache reason above
_RI2 = types.Array(_i8, 2, "C", readonly=True)


@njit(_i8(_A1, _AB1, _A1, _R2, _RI2, _F2, types.int64[:, ::1], _i8, _i8, _b1, _F1),
      cache=True, _nrt=False)
def detector_step(y: np.ndarray, valid: np.ndarray, z: np.ndarray, params: np.ndarray,
                  chan: np.ndarray, state: np.ndarray, ring: np.ndarray, kind: int,
                  n_of: int, gating: bool, y_out: np.ndarray) -> int:
    """One set of the single-filter detectors (ekf-gates, cusum) on the nominal Kalman
    predictor's prior ``z`` (12,): the bit mask of the alarmed unit slots.

    Per channel c of a tested unit (``chan[0, c] >= 0``), valid and finite: the
    normalised innovation ``nu_c = (y_c - z[chan[1, c]]) params[0, c]`` (yaw channels,
    ``chan[2, c] = 1``: the difference wrapped into [-pi, pi)), into ``state[0, c]``
    (0 otherwise); then

    * ``kind == DET_GATES``: test ratio ``nu_c^2 / gate_c^2`` (gate ``params[1, c]``) into
      ``state[1, c]``; above 1 the unit's test fails this set and (``gating``) the
      measurement is rejected: ``y_out[c]`` = the prediction (zero innovation in the
      filter's update).  Per unit slot u a ring of the last M = ``ring.shape[1] - 2``
      outcomes (``ring[u, M]`` position, ``ring[u, M + 1]`` count of failures): alarmed
      while the count is >= ``n_of``.
    * ``kind == DET_CUSUM``: ``g_c = max(0, g_c + |nu_c| - k_c)`` (``state[1, c]``, deadband
      ``params[2, c]``), saturated at 2 h; unit u alarmed while ``max_c g_c > h``
      (``params[1, c]``); when its alarm clears, its g are reset to 0 (``ring[u, 0]``:
      alarmed on the last set).

    Without ``gating`` (the decision's convergence window) nothing is rejected, the
    statistics stay at zero and no unit is alarmed.  While a unit is alarmed every one of
    its channels is kept out of the update (``y_out[c]`` = the prediction), as EKF2 stops
    fusing a failed sensor.  ``y_out`` (n_y,) is the measurement to correct the filter
    with (``y`` elsewhere).  Allocation-free.
    """
    ny = y.shape[0]
    n_units = ring.shape[0]
    m = ring.shape[1] - 2
    fail = 0
    alarm = 0
    for c in range(ny):
        yc = y[c]
        y_out[c] = yc
        u = chan[0, c]
        if u < 0 or not valid[c] or not math.isfinite(yc):
            state[0, c] = 0.0
            continue
        d = yc - z[chan[1, c]]
        if chan[2, c] != 0:
            d = (d + _PI) % _TWO_PI - _PI
        nu = d * params[0, c]
        state[0, c] = nu
        if kind == _DET_GATES:
            gate = params[1, c]
            ratio = (nu * nu) / (gate * gate)
            state[1, c] = ratio
            if gating and ratio > 1.0:
                fail |= 1 << u
                y_out[c] = yc - d
        elif kind == _DET_CUSUM:
            g = state[1, c] + abs(nu) - params[2, c] if gating else 0.0
            g = g if g > 0.0 else 0.0
            cap = 2.0 * params[1, c]          # saturating: a fault's end clears in ~h / k sets
            state[1, c] = g if g < cap else cap
            if g > params[1, c]:
                alarm |= 1 << u
    if kind == _DET_CUSUM:
        # reset on clear: a unit alarmed on the last set and not now starts from zero
        for u in range(n_units):
            was = ring[u, 0]
            now = (alarm >> u) & 1
            ring[u, 0] = now
            if was != 0 and now == 0:
                for c in range(ny):
                    if chan[0, c] == u:
                        state[1, c] = 0.0
    if kind == _DET_GATES:
        for u in range(n_units):
            pos, count = ring[u, m], ring[u, m + 1]
            new = (fail >> u) & 1 if gating else 0
            count += new - ring[u, pos]
            ring[u, pos] = new
            ring[u, m] = (pos + 1) % m
            ring[u, m + 1] = count
            if count >= n_of:
                alarm |= 1 << u
    if alarm != 0:
        for c in range(ny):
            u = chan[0, c]
            if u >= 0 and (alarm >> u) & 1 and valid[c] and math.isfinite(y[c]):
                d = y[c] - z[chan[1, c]]
                if chan[2, c] != 0:
                    d = (d + _PI) % _TWO_PI - _PI
                y_out[c] = y[c] - d
    return alarm


# =========================================================================== calling
def entry_point(kernel):
    """The compiled CPython entry point of a single-signature kernel, without type checks.

    Calling the numba dispatcher resolves the argument types first (about 0.7 us per call
    here, a quarter of a whole ``bank_correct``); the per-step callers in estimation.py and
    control.py check the class, dtype and shape of every argument themselves (the rest are
    their own arrays), so they call the entry point.  It must only ever receive exactly the
    signature's types: a wrong dtype or rank is not detected and reads wrong memory.  Falls
    back to the (checking) dispatcher if numba's internals do not offer it.
    """
    try:
        (sig,) = kernel.signatures
        ep = kernel.overloads[sig].entry_point
    except (AttributeError, KeyError, ValueError):
        return kernel
    return ep if callable(ep) else kernel


def fresh_outputs(shapes: tuple[tuple[int, ...], ...],
                  n: int = 1024) -> list[tuple[np.ndarray, ...]]:
    """``n`` tuples ``(row, part_1, .., part_m)`` of new float64 memory, made in one block.

    ``row`` (sum of the parts' sizes,) is what a kernel writes; ``part_k`` is a C-contiguous
    view of shape ``shapes[k]`` into it, at consecutive offsets -- the arrays a per-step
    method publishes.  Why: the methods publish fresh arrays (callers keep earlier steps'
    results), ``np.empty`` costs about 0.7 us per array in a cache-cold control loop and
    every array argument of a kernel about 0.3 us; views made here in bulk cost about
    0.1 us each and the kernel gets one argument.  Every row is distinct memory that is
    never handed out again, so a kept array is never overwritten (a kept view keeps its
    block alive: about 1 MB for the bank's outputs).  A block serves n steps (4 s at
    250 Hz); making one costs about 0.1 us per array, paid once per block (the bank tops
    up in ``propagate``, after the command went out), so the p99 does not see it.
    """
    sizes = [int(np.prod(sh, dtype=np.int64)) for sh in shapes]
    total = sum(sizes)
    block = np.empty((n, total))
    parts = []
    off = 0
    for sh, m in zip(shapes, sizes):
        sh = tuple(int(d) for d in sh)
        inner = [8] * len(sh)                     # C strides of one part, bytes
        for d in range(len(sh) - 2, -1, -1):
            inner[d] = inner[d + 1] * sh[d + 1]
        # explicit strides: guaranteed views into block (a reshape might copy)
        parts.append(np.ndarray((n,) + sh, dtype=np.float64, buffer=block, offset=8 * off,
                                strides=(8 * total,) + tuple(inner)))
        off += m
    return list(zip(block, *parts))
