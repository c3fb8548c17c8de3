"""TEST SCAFFOLDING: an in-process closed loop of the companion core (no sockets, no MAVLink).

The nonlinear model :func:`design.vehicle.dynamics` is integrated with RK4 at
``substeps`` per control period.  With a decision, the companion runs once per period as
:class:`companion.app.Core` (the compiled core: bank, decision, FTC, tracker); without one,
the bank and tracker shells alone (``bank.correct`` -> ``tracker.step(nominal)`` ->
``bank.propagate(cmd.U - u0)``).  Measurements are ``C x`` plus white
Gaussian noise (the design's channel noise), yaw channels wrapped to [-pi, pi) as on the
wire, plus an optional fault function.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from companion.app import Core
from companion.control import Tracker
from companion.decision import FaultDecision
from companion.estimation import ObserverBank
from design.conventions import wrap_pi
from design.gains import Gains
from design.vehicle import Airframe, dynamics

PAPER_X0 = np.array([0.2, 0.5, 0.0, 1.2217, 0, 0, 0, 0, 0, 0, 0, 0], dtype=float)
PAPER_XHAT0 = np.array([0.2, 0.3, 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0], dtype=float)


def rk4(x: np.ndarray, u: np.ndarray, af: Airframe, h: float,
        dist: np.ndarray | None = None) -> np.ndarray:
    """One RK4 step of the nonlinear model with the input (and disturbance) held."""
    k1 = dynamics(x, u, af, dist)
    k2 = dynamics(x + 0.5 * h * k1, u, af, dist)
    k3 = dynamics(x + 0.5 * h * k2, u, af, dist)
    k4 = dynamics(x + h * k3, u, af, dist)
    return x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


@dataclass
class Run:
    t: np.ndarray            # (n,) s
    x: np.ndarray            # (n, 12) true state at t
    xhat: np.ndarray         # (n, 12) estimate fed to the tracker
    xhat_all: np.ndarray     # (n, n_obs, 12)
    rn: np.ndarray           # (n, n_obs) residual norms
    stat: np.ndarray         # (n, n_gos) decision statistics (zeros without a decision)
    state: list[str]
    sensor: list[str | None]
    source: list[str]
    saturated: np.ndarray    # (n,) bool
    xi: np.ndarray           # (n, 4)


def simulate(gains: Gains, af: Airframe, seconds: float, x0: np.ndarray, xhat0: np.ndarray,
             reference: Callable[[float], np.ndarray], *,
             fault: Callable[[float, np.ndarray], np.ndarray] | None = None,
             decision: FaultDecision | None = None, ftc: bool = False,
             tracker: Tracker | None = None, seed: int = 0, substeps: int = 4,
             noise_scale: float = 1.0, disturbance_amplitude: float = 0.0,
             ramp_s: float = 0.5) -> Run:
    """Run the closed loop for ``seconds`` and record everything per control step."""
    rng = np.random.default_rng(seed)
    dt = gains.sample_time_s
    bank = ObserverBank(gains, xhat0)
    core = None
    if decision is not None:
        core = Core(gains, xhat0, ftc, decision=decision, airframe=af, ramp_s=ramp_s)
        from companion import core_kernels as ck
    else:
        trk = tracker if tracker is not None else Tracker(gains, af)
        trk.reset(xhat0)
    C = bank.C
    noise = noise_scale * np.array([c["noise_std"] for c in gains.channels])
    psi_ch = [k for k, c in enumerate(gains.channels) if c["state"] == "psi"]
    u0 = np.asarray(gains.trim_input, dtype=float)
    R = gains.R[0]
    n = int(round(seconds / dt))
    n_obs = len(gains.observers)
    valid = np.ones(len(noise), dtype=bool)
    rec = {k: [] for k in ("t", "x", "xhat", "xall", "rn", "stat", "state", "sensor", "source",
                           "sat", "xi")}
    x = np.asarray(x0, dtype=float).copy()
    for k in range(n):
        t = k * dt
        y = C @ x + noise * rng.standard_normal(len(noise))
        if fault is not None:
            y = fault(t, y)
        y[psi_ch] = wrap_pi(y[psi_ch])
        if core is not None:
            r = core.step(t, y, valid, reference(t), ())
            core.propagate(r.du)
            U, xs = r.U, r.xhat_source
            rec["xall"].append(core.mem.bank_out[:n_obs * 12].reshape(n_obs, 12).copy())
            rec["rn"].append(r.residual_norm)
            rec["stat"].append(r.statistic[core.mem.gos])
            rec["state"].append(r.state); rec["sensor"].append(r.sensor)
            rec["source"].append(r.source); rec["sat"].append(r.saturated)
            o = core.mem.trk_i[ck.T_XI]
            rec["xi"].append(core.mem.trk_f[o:o + 4].copy())
        else:
            bank.correct(y)
            xs = bank.xhat[0]
            cmd = trk.step(xs, reference(t))
            bank.propagate(cmd.U - u0)
            U = cmd.U
            rec["xall"].append(bank.xhat.copy()); rec["rn"].append(bank.residual_norm.copy())
            rec["stat"].append((0.0,) * len(bank.gos_index))
            rec["state"].append("nominal"); rec["sensor"].append(None)
            rec["source"].append("nominal"); rec["sat"].append(cmd.saturated)
            rec["xi"].append(trk.xi.copy())
        rec["t"].append(t); rec["x"].append(x.copy()); rec["xhat"].append(xs)
        h = dt / substeps
        for _ in range(substeps):
            dist = None
            if disturbance_amplitude > 0.0:
                dist = R @ rng.uniform(-disturbance_amplitude, disturbance_amplitude, R.shape[1])
            x = rk4(x, U, af, h, dist)
    return Run(t=np.array(rec["t"]), x=np.array(rec["x"]), xhat=np.array(rec["xhat"]),
               xhat_all=np.array(rec["xall"]), rn=np.array(rec["rn"]),
               stat=np.array(rec["stat"]), state=rec["state"], sensor=rec["sensor"],
               source=rec["source"], saturated=np.array(rec["sat"]), xi=np.array(rec["xi"]))


def step_reference(schedule: list[tuple[float, tuple[float, float, float, float]]]
                   ) -> Callable[[float], np.ndarray]:
    """Piecewise-constant reference from ``[(t_s, (x, y, z, psi)), ...]`` sorted by time."""
    times = [t for t, _ in schedule]
    values = [np.asarray(v, dtype=float) for _, v in schedule]

    def ref(t: float) -> np.ndarray:
        i = max(j for j, tj in enumerate(times) if tj <= t) if t >= times[0] else 0
        return values[i]

    return ref
