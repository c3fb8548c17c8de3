"""The disturbance d(t) of a scenario, drawn as the plant draws it (``x' = f(x, u) + R d``).

Below the plant and the companion because both need the same process: the plant integrates
it (:class:`DisturbanceGenerator`, sample-and-hold at ``rate_hz``, physics-step by
physics-step), and the companion's threshold calibration drives its linear fault-free run
with the design's disturbance (:func:`step_means`, the same generator averaged over each
control step).  Units: d in the scenario's units (state units / s per unit of d through R).
"""

from __future__ import annotations

import math

import numpy as np

from shared.scenario import DisturbanceSpec

__all__ = ["DisturbanceGenerator", "step_means"]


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
        self._buf: np.ndarray | None = None     # one row per step when not read in place
        self._pending_buffer = False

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

    def draw_rows(self, n_steps: int) -> np.ndarray:
        """``R d`` (k, 12) of every sample of physics steps ``0 .. n_steps - 1``, drawn now.

        Sample ``i`` is held over steps ``i * every .. (i + 1) * every - 1`` (for
        :func:`plant_sim.kernels.plant_steps` with ``every``, ``next_row`` counting from 0):
        the same numbers :meth:`at_step` gives step by step on a fresh generator, drawn
        block by block as :meth:`_refill` draws them (or sample by sample for Gauss-Markov).
        A one-row dummy when disabled.  Call it on a fresh generator only.
        """
        if not self.enabled:
            return np.zeros((1, 12))
        n = max(-(-n_steps // self.every), 1)
        if self._phi:
            return np.array([self.at_step(i * self.every) for i in range(n)])
        blocks = []
        have = 0
        while have < n:
            self._refill()
            blocks.append(self._block_Rd)
            have += len(self._block_Rd)
        return np.ascontiguousarray(np.concatenate(blocks)[:n])

    def plan(self, first_step: int, n_steps: int
             ) -> tuple[np.ndarray, int, int, int, np.ndarray | None] | None:
        """Rows of ``R d`` for physics steps ``first_step .. first_step + n_steps - 1``.

        For :func:`plant_sim.kernels.plant_steps`: returns ``(rows, every, step0, next_row,
        d_first)`` -- ``rows`` (k, 12) from which step ``s`` takes row ``next_row, next_row
        + 1, ...`` at each ``s % every == 0`` and holds the previous row otherwise --
        and ``d`` (n_d,) of the first step; then call :meth:`commit` with the kernel's
        returned row.  White samples are read straight from the drawn block (no copy);
        otherwise (Gauss-Markov, or a block running out within the steps) the steps go
        through :meth:`at_step` now into a buffer of one row per step.  Same numbers as
        :meth:`at_step` step by step.  None when disabled, or when a step would see no
        sample yet (the caller then steps one by one).
        """
        if not self.enabled:
            return None
        every = self.every
        if not self._phi:
            # Samples drawn in [first, last]: multiples of `every` (floor division).
            n_new = (first_step + n_steps - 1) // every - (first_step - 1) // every
            holds_first = first_step % every != 0
            if self._i + n_new <= len(self._block) and (self._i > 0 or not holds_first):
                i0 = self._i - 1 if holds_first else self._i
                return self._block_Rd, every, first_step, self._i, self._block[i0]
        buf = self._buf
        if buf is None or len(buf) < n_steps:
            buf = self._buf = np.empty((n_steps, 12))
        d_first = None
        for j in range(n_steps):
            rd = self.at_step(first_step + j)
            if rd is None:
                return None
            buf[j] = rd
            if j == 0:
                d_first = self.d
        self._pending_buffer = True
        return buf, 1, 0, 0, d_first

    def commit(self, next_row: int) -> None:
        """Record what :func:`plant_sim.kernels.plant_steps` used after a :meth:`plan`."""
        if self._pending_buffer:   # the steps already went through at_step()
            self._pending_buffer = False
            return
        self._i = next_row
        self.d = self._block[next_row - 1]
        self.Rd = self._block_Rd[next_row - 1]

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


def step_means(spec: DisturbanceSpec, sample_time_s: float, n_steps: int,
               rng: np.random.Generator) -> np.ndarray:
    """``R d`` averaged over each of ``n_steps`` control steps of ``sample_time_s`` (n_steps, 12).

    The generator runs at ``lcm(rate_hz, 1 / sample_time_s)`` physics steps per second (a
    multiple of both, so every sample and every control step starts on a physics step) and
    ``w_k = mean R d`` over control step k's physics steps: for a linear model
    ``x' = A x + R d`` with ``|A| dt << 1`` the state at the step's end is that of ``d``
    held at its mean (the white paper disturbance at 1 kHz, four samples per 4 ms step,
    has half the per-sample spread).  Zeros when the spec is disabled.
    """
    control_hz = int(round(1.0 / sample_time_s))
    if abs(control_hz * sample_time_s - 1.0) > 1e-9:
        raise ValueError(f"sample_time_s {sample_time_s} is not 1 / an integer rate")
    physics_hz = math.lcm(int(spec.rate_hz), control_hz)
    gen = DisturbanceGenerator(spec, physics_hz, rng)
    if not gen.enabled or n_steps <= 0:
        return np.zeros((max(n_steps, 0), 12))
    sub = physics_hz // control_hz
    rows = gen.draw_rows(n_steps * sub)                     # one row per sample
    per_step = np.repeat(rows, gen.every, axis=0)[:n_steps * sub]
    return per_step.reshape(n_steps, sub, 12).mean(axis=1)
