"""The design pipeline as explicit stages: model -> LPV -> LMIs -> certificate -> gains file.

Each stage is a function you can call and test alone; :func:`run_design` chains them.
"""

from __future__ import annotations

import datetime as _dt
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from design import gains as gains_io
from design import isolability, lpv
from design.certificate import Check, certify
from design.errors import InfeasibleLMIError
from design.conventions import INPUT_NAMES, STATE_NAMES, TRACKED_STATES
from design.lpv import DEFAULT_VERTICES_RAD, LPVModel, build_lpv
from design.measurements import CHANNEL_NAMES, CHANNELS, channels_without
from design.synthesis import (DEFAULT_GAMMA_SLACKS, DEFAULT_NOISE_WEIGHT, DEFAULT_OBSERVER_ALPHA,
                              DEFAULT_OBSERVER_RADIUS, DEFAULT_SAMPLE_TIME_S, DEFAULT_SOLVER,
                              DEFAULT_TRACKER_ALPHA, DEFAULT_TRACKER_INPUT_WEIGHT,
                              DEFAULT_TRACKER_RADIUS, MarginPolicy, observer_matrices,
                              observer_structure, synthesize_observer, synthesize_tracker, zoh)
from design.vehicle import Airframe, load_airframe, thrust_authority

log = logging.getLogger(__name__)


@dataclass
class DesignOptions:
    """Every knob of the design, with the defaults of SPEC sections 5 and 6."""

    airframe: str = "paper"
    vertices_deg: tuple[float, ...] = tuple(float(np.degrees(v)) for v in DEFAULT_VERTICES_RAD)
    sigma_deg: float | None = None
    sample_time_s: float = DEFAULT_SAMPLE_TIME_S
    #: the GOS bank's failure units; None (default): every unit the isolability analysis
    #: finds observable without its own channels (:func:`design.isolability.analyse`)
    monitored_sensors: tuple[str, ...] | None = None
    channels: tuple[str, ...] = CHANNEL_NAMES
    observer_alpha: float = DEFAULT_OBSERVER_ALPHA
    observer_radius: float = DEFAULT_OBSERVER_RADIUS
    noise_channel: bool = True
    noise_weight: float = DEFAULT_NOISE_WEIGHT
    noise_std: dict[str, float] = field(default_factory=dict)   # channel -> 1-sigma override
    #: channel -> the rate (Hz) the stream refreshes it at (the scenario's ``[rates]``:
    #: ``realistic``'s barometer and magnetometer at 50 Hz), written to the channel records
    #: (``rate_hz``) for the companion's threshold calibration; absent: every set
    #: (``1 / sample_time_s``).  Not used by the LMIs.
    channel_rates_hz: dict[str, float] = field(default_factory=dict)
    disturbance_matrix: tuple[tuple[float, ...], ...] | None = None  # R as columns; None: e1
    #: the disturbance process through R the design is for (design.lpv.PAPER_DISTURBANCE's
    #: keys; the default is the paper's), written to the gains file for the companion's
    #: threshold calibration
    disturbance: dict[str, Any] = field(default_factory=lambda: dict(lpv.PAPER_DISTURBANCE))
    tracker_formulation: str = "heading-frame"
    tracker_vertices_deg: tuple[float, ...] | None = None
    tracker_alpha: float = DEFAULT_TRACKER_ALPHA
    tracker_radius: float = DEFAULT_TRACKER_RADIUS
    tracker_input_weight: float = DEFAULT_TRACKER_INPUT_WEIGHT
    #: noise-to-input bound of the tracker, motor setpoint std (issue 16); None: the
    #: airframe's default (design.synthesis.synthesize_tracker), 0: no bound
    tracker_motor_std: float | None = None
    solver: str = DEFAULT_SOLVER
    #: gamma slacks of the margin stage, tried in turn (:class:`design.synthesis.MarginPolicy`)
    gamma_slacks: tuple[float, ...] = DEFAULT_GAMMA_SLACKS
    #: None: the margin stage; a number: impose this relative margin instead (studies, tests)
    fixed_margin: float | None = None

    @property
    def margin(self) -> MarginPolicy:
        return MarginPolicy(slacks=tuple(self.gamma_slacks), fixed=self.fixed_margin)


@dataclass
class DesignReport:
    """What a design run produced: the gains, the certificate, and the timings."""

    gains: gains_io.Gains
    checks: dict[str, Check]
    solve_seconds: dict[str, float]
    options: DesignOptions
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def certified(self) -> bool:
        return all(c.passed for c in self.checks.values())

    def summary(self) -> dict[str, Any]:
        """The ``--json`` object of ``python -m design``."""
        obs = []
        for o in self.gains.observers:
            ck = self.checks[o.name]
            obs.append({"name": o.name, "gamma": o.gamma,
                        "gamma_min": o.certificate.get("gamma_min"),
                        "min_margin": ck.figures["min_margin"],
                        "max_lmi_eig": ck.figures["max_lmi_eig"],
                        "max_pole_real": ck.figures["max_pole_real"],
                        "min_pole_real": ck.figures["min_pole_real"],
                        "max_gain": ck.figures["max_gain"],
                        "dead_reckoned_states": list(o.dead_reckoned_states),
                        "certified": ck.passed, "failures": ck.failures})
        t = self.gains.tracker
        tk = self.checks["tracker"]
        return {
            "airframe": self.gains.airframe["name"],
            "observers": obs,
            "tracker": {"formulation": t.formulation, "gamma": t.gamma,
                        "gamma_min": t.certificate.get("gamma_min"),
                        "min_margin": tk.figures["min_margin"], "alpha": t.alpha,
                        "max_lmi_eig": tk.figures["max_lmi_eig"],
                        "max_pole_real": tk.figures["max_pole_real"],
                        "min_pole_real": tk.figures["min_pole_real"],
                        "max_gain": tk.figures["max_gain"],
                        "certified": tk.passed, "failures": tk.failures,
                        "motor_std": t.certificate.get("motor_std"),
                        "input_bound": t.certificate.get("input_bound") or []},
            "thrust_authority": thrust_authority(load_airframe(self.options.airframe)),
            "monitored_sensors": list(self.gains.monitored_sensors),
            "isolability": self.gains.isolability,
            "solve_seconds": self.solve_seconds,
            "required_margin": tk.figures["required_margin"],
            "certified": self.certified,
        }


def channel_rates(opts: DesignOptions) -> dict[str, float]:
    """Every channel's refresh rate (Hz) for the gains file's channel records:
    ``opts.channel_rates_hz``, else the set rate ``1 / opts.sample_time_s``.  ValueError
    for an unknown channel, or a rate not positive or above the set rate (a channel can
    be fresh at most once per set)."""
    set_rate = 1.0 / float(opts.sample_time_s)
    unknown = sorted(set(opts.channel_rates_hz) - set(CHANNEL_NAMES))
    if unknown:
        raise ValueError(f"channel rates: unknown channels {unknown} (channels: "
                         f"{', '.join(CHANNEL_NAMES)})")
    out = {c: float(opts.channel_rates_hz.get(c, set_rate)) for c in CHANNEL_NAMES}
    for c, r in out.items():
        if not (np.isfinite(r) and 0.0 < r <= set_rate * (1.0 + 1e-9)):
            raise ValueError(f"channel rate of {c} must be positive and at most the set "
                             f"rate {set_rate:g} Hz, got {r}")
    return out


def stage_model(opts: DesignOptions) -> tuple[Airframe, LPVModel]:
    """Airframe file -> LPV vertices."""
    af = load_airframe(opts.airframe)
    R = None if opts.disturbance_matrix is None else np.array(opts.disturbance_matrix).T
    model = build_lpv(af, np.radians(opts.vertices_deg),
                      None if opts.sigma_deg is None else float(np.radians(opts.sigma_deg)), R=R)
    return af, model


def stage_isolability(model: LPVModel, opts: DesignOptions) -> dict[str, Any]:
    """Which units can have an observer, their signatures, pairwise isolability, groups
    (:func:`design.isolability.analyse`); ``["monitored"]`` is the bank's units."""
    return isolability.analyse(model.A, opts.channels, opts.monitored_sensors)


def stage_observers(model: LPVModel, opts: DesignOptions,
                    monitored: tuple[str, ...] | None = None,
                    skippable: tuple[str, ...] = (),
                    skipped: dict[str, str] | None = None,
                    extra_groups: Sequence[Sequence[str]] = (),
                    with_nominal: bool = True
                    ) -> tuple[list[gains_io.ObserverGains], dict[str, float]]:
    """One observer with every channel, then one per monitored sensor (GOS, eq. 24-25).

    A unit of ``skippable`` whose observer LMIs are infeasible is left out (its reason
    into ``skipped``) instead of stopping the design: the design's own choice of units
    keeps what it can certify; units the user asked for stop it.  Then one *safe* observer
    per group of ``extra_groups`` (units the decision reports together): on every channel
    but the group's, named ``no_<a|b>``, for the FTC selector when the group is isolated;
    one that cannot be designed is skipped (into ``skipped``)."""
    out, secs = [], {}
    skipped = {} if skipped is None else skipped
    if monitored is None:
        monitored = (tuple(opts.monitored_sensors) if opts.monitored_sensors is not None
                     else tuple(stage_isolability(model, opts)["monitored"]))
    groups = [tuple(gr) for gr in (extra_groups or ())]
    first = (None,) if with_nominal else ()
    for sensor in (*first, *monitored, *(isolability.group_name(gr) for gr in groups)):
        name = gains_io.observer_name(sensor)
        if sensor is not None and "|" in sensor:         # a group's safe observer
            chans = tuple(c for c in opts.channels
                          if c not in set().union(*(isolability.unit_channels(u, opts.channels)
                                                    for u in sensor.split("|"))))
        else:
            chans = channels_without(sensor, opts.channels)
        st = observer_structure(model, chans, sensor)
        try:
            res = synthesize_observer(model, st, alpha=opts.observer_alpha,
                                      radius=opts.observer_radius,
                                      noise_channel=opts.noise_channel,
                                      noise_weight=opts.noise_weight, noise_std=opts.noise_std,
                                      solver=opts.solver, margin=opts.margin)
        except InfeasibleLMIError as exc:
            if sensor is None or (sensor not in skippable and "|" not in sensor):
                raise
            skipped[sensor] = str(exc)
            log.warning("no observer for unit %s (the design's choice drops it): %s",
                        sensor, exc)
            continue
        secs[name] = res.solve_s
        mats = observer_matrices(model, res)
        Phi, Gu, Gy = zoh(mats["N"], mats["G"], mats["L"], opts.sample_time_s)
        K_full = np.zeros((model.h, len(STATE_NAMES), len(chans)))
        K_full[:, list(st.feedback_states)] = res.K
        out.append(gains_io.ObserverGains(
            name=name, excluded_sensor=sensor, channels=chans,
            dead_reckoned_states=tuple(STATE_NAMES[j] for j in st.dead_reckoned),
            lyapunov_states=tuple(STATE_NAMES[j] for j in st.feedback_states),
            gamma=res.gamma, alpha=res.alpha, radius=res.radius, T2=mats["T2"], W=res.W,
            N=mats["N"], G=mats["G"], L=mats["L"], K=K_full, Phi=Phi, Gamma_u=Gu, Gamma_y=Gy,
            P=res.P, noise_input_weight=opts.noise_weight if opts.noise_channel else 0.0,
            certificate={"solver": res.solver, "solver_status": res.status,
                         "gamma_min": res.gamma_min, **res.margin}))
        log.info("observer %-8s gamma=%.4g  solve %.2f s  dead-reckoned %s", name, res.gamma,
                 res.solve_s, [STATE_NAMES[j] for j in st.dead_reckoned] or "-")
    return out, secs


def stage_tracker(af: Airframe, model: LPVModel, opts: DesignOptions
                  ) -> tuple[gains_io.TrackerGains, float]:
    """Corollary 4.1 in the chosen formulation."""
    verts = None if opts.tracker_vertices_deg is None else np.radians(opts.tracker_vertices_deg)
    res = synthesize_tracker(af, model, formulation=opts.tracker_formulation,
                             vertices_rad=verts, alpha=opts.tracker_alpha,
                             radius=opts.tracker_radius, input_weight=opts.tracker_input_weight,
                             solver=opts.solver, margin=opts.margin, noise_std=opts.noise_std,
                             motor_std=opts.tracker_motor_std)
    log.info("tracker (%s) gamma_c=%.4g  solve %.2f s", res.formulation, res.gamma, res.solve_s)
    return gains_io.TrackerGains(
        formulation=res.formulation, tracked_states=TRACKED_STATES,
        vertices_rad=res.vertices_rad, sigma_rad=res.sigma_rad, K=res.K, gamma=res.gamma,
        alpha=res.alpha, radius=res.radius, input_weight=opts.tracker_input_weight, X=res.X,
        scaling=res.scaling,
        certificate={"solver": res.solver, "solver_status": res.status,
                     "gamma_min": res.gamma_min, **res.margin,
                     "decoupled_blocks": res.extra.get("blocks"),
                     # issue 16: noise-to-input bound per block (design.synthesis.InputBound)
                     **{k: res.extra[k] for k in ("block_alpha", "alpha_asked", "motor_std",
                                                  "disturbance_weight", "input_bound")
                        if k in res.extra}}), res.solve_s


def stage_certify(g: gains_io.Gains) -> dict[str, Check]:
    """Independent certificate; the results are written into the gain set."""
    checks = certify(g)
    for o in g.observers:
        o.certificate.update(checks[o.name].as_dict())
    g.tracker.certificate.update(checks["tracker"].as_dict())
    g.certified = all(c.passed for c in checks.values())
    return checks


def run_design(opts: DesignOptions | None = None) -> DesignReport:
    """Run every stage; nothing is written (see :func:`design.gains.save`)."""
    opts = opts or DesignOptions()
    t0 = time.perf_counter()
    rates = channel_rates(opts)
    af, model = stage_model(opts)
    iso = stage_isolability(model, opts)
    monitored = tuple(iso["monitored"])
    skipped: dict[str, str] = {}
    observers, secs = stage_observers(
        model, opts, monitored, skippable=monitored if opts.monitored_sensors is None else (),
        skipped=skipped)
    if skipped:
        # the analysis again, on the bank the LMIs allow
        monitored = tuple(u for u in monitored if u not in skipped)
        observers = [o for o in observers if o.excluded_sensor is None
                     or o.excluded_sensor in monitored]
        left = iso["left_out"]
        iso = isolability.analyse(model.A, opts.channels, monitored)
        iso["left_out"] = left
        iso["synthesis_failed"] = skipped
    # a safe observer per group that leaves the rest observable (FTC's target for the group)
    safe = [gr for gr in iso["groups"]
            if not isolability.unobservable_states(model.A, isolability.output_matrix(
                [c for c in opts.channels if isolability.CHANNELS[
                    isolability.CHANNEL_INDEX[c]].sensor not in gr]))]
    failed: dict[str, str] = {}
    if safe:
        extra, extra_secs = stage_observers(model, opts, (), skipped=failed, extra_groups=safe,
                                            with_nominal=False)
        observers += extra
        secs.update(extra_secs)
    iso["safe_observers"] = {
        isolability.group_name(gr): (gains_io.observer_name(isolability.group_name(gr))
                                     if gr in safe and isolability.group_name(gr) not in failed
                                     else None) for gr in iso["groups"]}
    log.info("monitored units %s (groups %s)", monitored, iso["groups"])
    tracker, t_secs = stage_tracker(af, model, opts)
    secs["tracker"] = t_secs
    secs["total_solve"] = float(sum(secs.values()))
    g = gains_io.Gains(
        created_utc=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        airframe={**asdict(af), "sha256": af.digest()}, model_sha256=model.digest(),
        sample_time_s=opts.sample_time_s, trim_input=model.u0, vertices_rad=model.vertices_rad,
        sigma_rad=model.sigma_rad, A=model.A, B=model.B, R=model.R,
        channels=[{**asdict(c), "noise_std": float(opts.noise_std.get(c.name, c.noise_std)),
                   "rate_hz": rates[c.name]}
                  for c in CHANNELS if c.name in opts.channels],
        monitored_sensors=monitored, observers=observers, tracker=tracker,
        isolability=iso, disturbance=lpv.check_disturbance(dict(opts.disturbance)),
        certified=False, solve_seconds=secs, state_names=STATE_NAMES, input_names=INPUT_NAMES)
    secs["design_wall"] = time.perf_counter() - t0
    checks = stage_certify(g)
    secs["certificate"] = time.perf_counter() - t0 - secs["design_wall"]
    secs["total_wall"] = time.perf_counter() - t0
    return DesignReport(g, checks, secs, opts)


def write(report: DesignReport, path: str | Path) -> Path:
    """Write the gains file of a design report."""
    return gains_io.save(report.gains, path)
