"""Command line of the design pipeline.

``python -m design --airframe paper --out gains/paper.json [--json]``
    run the LMI syntheses, certify, write the gains file; exit 1 when not certified.
``python -m design verify GAINS [--json]``
    re-run the certificate on an existing gains file; exit 1 when it fails.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

from design.errors import QuadfdiError

log = logging.getLogger("design")


def _design_parser() -> argparse.ArgumentParser:
    from design.measurements import CHANNEL_NAMES, PAPER_MONITORED_SENSORS
    from design.pipeline import DesignOptions
    from design.vehicle import builtin_airframes

    d = DesignOptions()
    ap = argparse.ArgumentParser(
        prog="python -m design",
        description="LMI design of the LPV observer bank (GOS) and the integral tracker, with "
                    "an independent certificate check.  Subcommand: `verify GAINS`.",
        epilog="Exit status: 0 certified, 1 not certified, 2 bad input or infeasible LMI.")
    ap.add_argument("--airframe", default=d.airframe,
                    help=f"built-in airframe {builtin_airframes()} or a TOML file (default: "
                         f"%(default)s)")
    ap.add_argument("--out", type=Path, help="write the gains file here (JSON)")
    ap.add_argument("--noise-std", default="",
                    help="channel noise overrides, e.g. x=0.15,y=0.15 (channel units, 1-sigma)")
    ap.add_argument("--channel-rates", default="",
                    help="channels the stream refreshes slower than every set, e.g. "
                         "z_baro=50,psi_mag=50 (Hz); written to the gains file's channel "
                         "records (rate_hz), the companion calibrates its thresholds with "
                         "each channel at its rate (default: every channel every set)")
    ap.add_argument("--disturbance-matrix", default=None, metavar="JSON",
                    help="disturbance input matrix R: a JSON list of 12 numbers (one column) "
                         "or of 12-number columns, STATE_NAMES order (default: the paper's "
                         "R = e1)")
    ap.add_argument("--disturbance", default=None, metavar="JSON",
                    help="the disturbance process through R the design is for, a JSON object "
                         "with the scenario format's [disturbance] keys kind (none | uniform | "
                         "gaussian), amplitude, rate_hz, correlation_time_s; written to the "
                         "gains file, the companion calibrates its thresholds with it "
                         "(default: the paper's, uniform +-0.5 at 1000 Hz)")
    ap.add_argument("--scenario", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--json", action="store_true", help="print one JSON object, not a table")
    ap.add_argument("--write-uncertified", action="store_true",
                    help="write the gains file even when the certificate fails (it is marked "
                         "\"certified\": false; the companion warns when it loads it)")
    ap.add_argument("--vertices-deg", type=float, nargs="+", default=list(d.vertices_deg),
                    help="yaw vertices of the LPV model, deg (default: %(default)s)")
    ap.add_argument("--sigma-deg", type=float, default=None,
                    help="width of the scheduling functions, deg (default: half the spacing)")
    ap.add_argument("--sample-rate-hz", type=float, default=1.0 / d.sample_time_s,
                    help="companion update rate the discrete matrices are made for "
                         "(default: %(default)s)")
    ap.add_argument("--monitored", "--sensors", dest="sensors", default="",
                    metavar="UNITS",
                    help="restrict the GOS bank to these failure units, comma separated "
                         f"(the paper's mode: {','.join(PAPER_MONITORED_SENSORS)}); default: "
                         "every unit the isolability analysis finds observable without its "
                         "own channels")
    ap.add_argument("--channels", default=",".join(CHANNEL_NAMES),
                    help="measured channels the observers may use (default: all)")
    ap.add_argument("--observer-alpha", type=float, default=d.observer_alpha,
                    help="observer decay rate, 1/s (default: %(default)s)")
    ap.add_argument("--observer-radius", type=float, default=d.observer_radius,
                    help="observer pole disk radius, rad/s (default: %(default)s)")
    ap.add_argument("--no-noise-channel", action="store_true",
                    help="drop the measurement-noise input from the observer's H-inf LMI")
    ap.add_argument("--noise-weight", type=float, default=d.noise_weight,
                    help="weight of the measurement noise against the disturbance in the "
                         "observer's H-inf LMI (default: %(default)s)")
    ap.add_argument("--tracker", choices=("heading-frame", "paper-lpv"),
                    default=d.tracker_formulation,
                    help="tracker formulation (default: %(default)s)")
    ap.add_argument("--tracker-vertices-deg", type=float, nargs="+", default=None,
                    help="yaw vertices of the paper-lpv tracker, deg (default: the model's)")
    ap.add_argument("--tracker-alpha", type=float, default=d.tracker_alpha,
                    help="tracker decay rate alpha, 1/s (default: %(default)s)")
    ap.add_argument("--tracker-radius", type=float, default=d.tracker_radius,
                    help="tracker pole disk radius, rad/s (default: %(default)s)")
    ap.add_argument("--tracker-input-weight", type=float, default=d.tracker_input_weight,
                    help="weight of u in the tracker's performance output, 1/N (default: "
                         "%(default)s)")
    ap.add_argument("--tracker-motor-std", type=float, default=None,
                    help="noise-to-input bound of the tracker: std of the motor setpoints the "
                         "channel noise may cause (normalised thrust; 0: none; default: 0.09 "
                         "on an airframe with thrust limits, none where saturation is ignored)")
    ap.add_argument("--gamma-slacks", type=float, nargs="+", default=list(d.gamma_slacks),
                    help="after the minimum-gamma solve, gamma is fixed at (1 + slack) x its "
                         "minimum and every LMI's strictness margin maximised; the slacks are "
                         "tried in turn until the required margin is reached (default: "
                         "%(default)s)")
    ap.add_argument("--solver", default=d.solver, choices=("CLARABEL", "SCS"),
                    help="conic solver (default: %(default)s)")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return ap


def _verify_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m design verify",
                                 description="Re-run the independent certificate check on a "
                                             "gains file (LMI margins, pole regions at every "
                                             "vertex and sampled headings, discrete update).")
    ap.add_argument("gains", type=Path, help="gains file (JSON)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return ap


def _parse_channel_values(text: str, flag: str) -> dict[str, float]:
    """``x=0.15,y=0.15`` -> {"x": 0.15, "y": 0.15}; names checked against the channels,
    values positive (``flag`` names the option in the errors)."""
    from design.measurements import CHANNEL_NAMES

    out: dict[str, float] = {}
    for item in (t for t in text.split(",") if t.strip()):
        name, _, val = item.partition("=")
        name = name.strip()
        if name not in CHANNEL_NAMES:
            raise ValueError(f"{flag}: unknown channel '{name}' (channels: "
                             f"{', '.join(CHANNEL_NAMES)})")
        try:
            v = float(val)
        except ValueError:
            raise ValueError(f"{flag}: '{item}' is not channel=number") from None
        if not v > 0:
            raise ValueError(f"{flag}: {name} must be positive, got {v}")
        out[name] = v
    return out


def _parse_disturbance(text: str | None) -> tuple[tuple[float, ...], ...] | None:
    """``--disturbance-matrix`` -> columns of R (each 12 numbers), or None for the default."""
    from design.conventions import N_STATE

    if text is None:
        return None
    try:
        v = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--disturbance-matrix: not JSON ({exc})") from None
    cols = [v] if isinstance(v, list) and v and not isinstance(v[0], list) else v
    if not (isinstance(cols, list) and cols and all(
            isinstance(c, list) and len(c) == N_STATE
            and all(isinstance(x, (int, float)) and math.isfinite(x) for x in c)
            for c in cols)):
        raise ValueError(f"--disturbance-matrix: expected a list of {N_STATE} finite numbers "
                         f"or a list of such columns, got {text!r}")
    return tuple(tuple(float(x) for x in c) for c in cols)


def _parse_disturbance_process(text: str) -> dict:
    """``--disturbance`` -> a checked process record (design.lpv.check_disturbance)."""
    from design.lpv import check_disturbance

    try:
        v = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--disturbance: not JSON ({exc})") from None
    try:
        return check_disturbance(v)
    except ValueError as exc:
        raise ValueError(f"--disturbance: {exc}") from None


def _print_input_bound(t: dict, file) -> None:
    """The tracker's noise-to-input bound per block (issue 16, design.synthesis.InputBound)."""
    ib = t.get("input_bound") or []
    if not ib:
        print("  no noise-to-input bound (motor_std 0: the airframe ignores saturation; the "
              "paper airframe's thrust-limited speed: docs/design.md)", file=file)
        return
    print(f"  noise-to-input bound, motor setpoint std budget {t.get('motor_std')} against the "
          f"channel noise (per block: decay, budget, input bound nu, objective):", file=file)
    for b in ib:
        print(f"    {','.join(b['states']):<22} {'/'.join(b['inputs']):<3} alpha "
              f"{b['alpha']:.3g}  budget {b['motor_std']:.3g}  nu {b['nu']:.3g}  "
              f"{b.get('objective', '')}", file=file)


def _print_authority(a: dict, t: dict, file) -> None:
    """The airframe's thrust authority about hover and the tracker poles it allows
    (:func:`design.vehicle.thrust_authority`), against the tracker's decay rate."""
    beyond = float(t["alpha"]) > a["horizontal_pole_max"]
    print(f"  thrust authority about hover: roll/pitch {a['roll_pitch_rad_s2']:.3g} rad/s^2, yaw "
          f"{a['yaw_rad_s2']:.3g} rad/s^2; every tracker pole at -a stays within it on a "
          f"{a['step_m']:g} m step for a <= {a['horizontal_pole_max']:.3g} 1/s, on a "
          f"{a['step_rad']:g} rad yaw step for a <= {a['yaw_pole_max']:.3g} 1/s", file=file)
    if beyond:
        print(f"  the tracker's decay rate alpha {t['alpha']:g} is beyond this airframe's thrust"
              + (": it ignores saturation, so runs flag every setpoint outside [0, 1] "
                 "(PAPER MODE)" if a["ignores_saturation"] else
                 ": the companion desaturates the commands (setpoints at their limits)"),
              file=file)


def _fmt(v: float) -> str:
    return f"{v:.3g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.2e}"


def print_table(summary: dict, file=sys.stdout) -> None:
    """Readable table of a design / verify summary."""
    secs = summary.get("solve_seconds", {})
    print(f"airframe: {summary.get('airframe')}", file=file)
    hdr = f"{'observer':<10}{'gamma':>10}{'min margin':>12}{'max LMI eig':>14}" \
          f"{'pole Re max':>13}{'pole Re min':>13}{'max gain':>11}{'solve s':>9}  " \
          f"{'dead-reckoned':<14}{'ok':>4}"
    print(hdr, file=file)
    print("-" * len(hdr), file=file)
    for o in summary["observers"]:
        print(f"{o['name']:<10}{_fmt(o['gamma']):>10}{_fmt(o['min_margin']):>12}"
              f"{_fmt(o['max_lmi_eig']):>14}"
              f"{_fmt(o['max_pole_real']):>13}{_fmt(o['min_pole_real']):>13}"
              f"{_fmt(o['max_gain']):>11}{secs.get(o['name'], float('nan')):>9.2f}  "
              f"{','.join(o['dead_reckoned_states']) or '-':<14}"
              f"{'yes' if o['certified'] else 'NO':>4}", file=file)
    t = summary["tracker"]
    print(f"\ntracker ({t['formulation']}): gamma_c {_fmt(t['gamma'])}, "
          f"min margin {_fmt(t['min_margin'])}, alpha {t['alpha']}, "
          f"max LMI eig {_fmt(t['max_lmi_eig'])}, poles Re in [{_fmt(t['min_pole_real'])}, "
          f"{_fmt(t['max_pole_real'])}], max gain {_fmt(t['max_gain'])}, "
          f"solve {secs.get('tracker', float('nan')):.2f} s, "
          f"{'certified' if t['certified'] else 'NOT certified'}", file=file)
    _print_input_bound(t, file)
    if summary.get("thrust_authority"):
        _print_authority(summary["thrust_authority"], t, file)
    if "required_margin" in summary:
        print(f"margins are relative to each LMI's scale; required "
              f"{summary['required_margin']:.0e} (100 x the solver's feasibility tolerance)",
              file=file)
    if "total_solve" in secs:
        print(f"solve total {secs['total_solve']:.2f} s, design wall {secs['design_wall']:.2f} s,"
              f" certificate {secs['certificate']:.2f} s", file=file)
    for o in [*summary["observers"], t]:
        for f in o.get("failures", []):
            print(f"  FAIL {o.get('name', 'tracker')}: {f}", file=file)
    if summary.get("isolability"):
        from design.isolability import format_table
        print("\n" + format_table(summary["isolability"]), file=file)
    print(f"\ncertified: {'yes' if summary['certified'] else 'NO'}", file=file)


def verify_summary(path: Path) -> dict:
    """Certificate summary of an existing gains file (same keys as the design summary)."""
    from design import gains as gains_io
    from design.certificate import certify

    g = gains_io.load(path)
    checks = certify(g)
    obs = [{"name": o.name, "gamma": o.gamma, **{k: checks[o.name].figures[k] for k in (
        "min_margin", "max_lmi_eig", "max_pole_real", "min_pole_real", "max_gain")},
        "dead_reckoned_states": list(o.dead_reckoned_states),
        "certified": checks[o.name].passed, "failures": checks[o.name].failures}
        for o in g.observers]
    tk = checks["tracker"]
    return {"airframe": g.airframe.get("name"), "gains": str(path), "observers": obs,
            "required_margin": tk.figures["required_margin"],
            "tracker": {"formulation": g.tracker.formulation, "gamma": g.tracker.gamma,
                        "alpha": g.tracker.alpha, **{k: tk.figures[k] for k in (
                            "min_margin", "max_lmi_eig", "max_pole_real", "min_pole_real",
                            "max_gain")},
                        "certified": tk.passed, "failures": tk.failures},
            "certified": all(c.passed for c in checks.values())}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    verify = bool(argv) and argv[0] == "verify"
    args = (_verify_parser() if verify else _design_parser()).parse_args(argv[1:] if verify else argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("cvxpy").setLevel(logging.WARNING)
    try:
        if verify:
            summary = verify_summary(args.gains)
        else:
            import warnings

            from design.pipeline import DesignOptions, run_design, write

            if args.scenario:
                # design sits below plant_sim: it does not read scenario files
                raise ValueError(
                    "python -m design takes no --scenario (scenarios belong to plant_sim); "
                    f"`python -m tools.sitl --scenario {args.scenario} --design-only` designs "
                    "for a scenario's airframe, sensor noise and disturbance matrix, or pass "
                    "--airframe, --noise-std and --disturbance-matrix")
            opts = DesignOptions(
                airframe=args.airframe,
                noise_std=_parse_channel_values(args.noise_std, "--noise-std"),
                channel_rates_hz=_parse_channel_values(args.channel_rates, "--channel-rates"),
                disturbance_matrix=_parse_disturbance(args.disturbance_matrix),
                **({} if args.disturbance is None
                   else {"disturbance": _parse_disturbance_process(args.disturbance)}),
                vertices_deg=tuple(args.vertices_deg),
                sigma_deg=args.sigma_deg, sample_time_s=1.0 / args.sample_rate_hz,
                monitored_sensors=tuple(s for s in args.sensors.split(",") if s) or None,
                channels=tuple(c for c in args.channels.split(",") if c),
                observer_alpha=args.observer_alpha, observer_radius=args.observer_radius,
                noise_channel=not args.no_noise_channel, noise_weight=args.noise_weight,
                tracker_formulation=args.tracker,
                tracker_vertices_deg=None if args.tracker_vertices_deg is None
                else tuple(args.tracker_vertices_deg),
                tracker_alpha=args.tracker_alpha, tracker_radius=args.tracker_radius,
                tracker_input_weight=args.tracker_input_weight, solver=args.solver,
                tracker_motor_std=args.tracker_motor_std,
                gamma_slacks=tuple(args.gamma_slacks))
            with warnings.catch_warnings():
                # cvxpy warns "solution may be inaccurate"; the certificate decides instead.
                warnings.simplefilter("ignore", UserWarning)
                report = run_design(opts)
            summary = report.summary()
            if args.out and (report.certified or args.write_uncertified):
                write(report, args.out)
                summary["gains"] = str(args.out)
                log.log(logging.INFO if report.certified else logging.WARNING,
                        "%s gains written to %s", "certified" if report.certified
                        else "UNCERTIFIED", args.out)
            elif args.out:
                log.error("not certified: no gains written to %s (the failures are listed "
                          "below; --write-uncertified writes them anyway, marked "
                          "\"certified\": false)", args.out)
    except (QuadfdiError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    if args.json:
        print(json.dumps(summary))
    else:
        print_table(summary)
    return 0 if summary["certified"] else 1


if __name__ == "__main__":
    sys.exit(main())
