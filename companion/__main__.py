"""``python -m companion``: run the companion computer against a plant over MAVLink.

Examples::

    python -m companion --gains gains/paper.json --scenario paper \\
        --mavlink udpout:127.0.0.1:14540 --log-dir runs/paper
    python -m companion --gains gains/paper.json --setpoint 0,0,1.5,0 --no-zenoh
    python -m companion --gains gains/paper.json --scenario paper \\
        --zenoh-listen tcp/127.0.0.1:7448 --exit-after-silence-s 2

Exit status: 0 after a clean stop (signal, silence, max duration), 2 on a usage or input
error (bad gains/scenario/key file), 1 on an unexpected error.

Gains are checked on load (:func:`design.gains_check.check_file`: the file's integrity
record and the design's structural identities; no cvxpy): a file edited after the design
wrote it is refused (exit 2) with a message naming the first field that differs, e.g.
``gains file edited after certification: tracker.K differs from the certified hash``.
``--allow-uncertified-gains`` flies it anyway, with that message as a warning (for
hand-tuning experiments).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Sequence

from companion.link import DEFAULT_URL
from companion.detectors import DETECTORS

#: Default --link-timeout-s (wall s) by mode (see its help).
REALTIME_LINK_TIMEOUT_S = 0.5
LOCKSTEP_LINK_TIMEOUT_S = 2.0

log = logging.getLogger("companion")


class JsonFormatter(logging.Formatter):
    """One JSON object per line: t (unix s), level, logger, msg (+ exc)."""

    def format(self, record: logging.LogRecord) -> str:
        d = {"t": round(record.created, 6), "level": record.levelname,
             "logger": record.name, "msg": record.getMessage()}
        if record.exc_info:
            d["exc"] = self.formatException(record.exc_info)
        return json.dumps(d)


def setup_logging(level: str, as_json: bool) -> None:
    """Root logger to stderr, plain or JSON lines."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if as_json else logging.Formatter(
        "%(asctime)s %(levelname)-7s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(getattr(logging, level.upper()))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m companion",
        description="quadfdi companion: MAVLink 2 sensor input -> LPV observer bank, fault "
                    "detection/isolation, fault-tolerant tracking -> HIL_ACTUATOR_CONTROLS; "
                    "diagnoses on Zenoh.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--gains", required=True, type=Path,
                   help="gains file written by `python -m design` (JSON, schema quadfdi.gains)")
    p.add_argument("--allow-uncertified-gains", action="store_true",
                   help="fly a gains file that fails the load check (edited after the "
                        "design wrote it, no integrity record, a broken structural "
                        "identity): warn instead of exiting with code 2")
    p.add_argument("--scenario", default=None,
                   help="scenario name or TOML file: reference schedule, initial estimate, "
                        "home altitude (shared.scenario.load_scenario)")
    p.add_argument("--setpoint", default=None, metavar="X,Y,Z,PSI",
                   help="constant reference x,y,z (m, ENU) and psi (rad); overrides the "
                        "scenario schedule; a Zenoh setpoint overrides both")
    p.add_argument("--vehicle", default="quad1",
                   help="vehicle id in the Zenoh key expressions quadfdi/<vehicle>/...")
    p.add_argument("--mavlink", default=DEFAULT_URL,
                   help="pymavlink connection string of the plant (it listens with udpin)")
    p.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                   help="MAVLink 2 signing key file (64 hex digits or a passphrase); "
                        "unsigned input is then rejected")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=True,
                      help="set HIL_ACTUATOR_CONTROLS.flags bit 0 (plant waits for us)")
    mode.add_argument("--realtime", dest="lockstep", action="store_false",
                      help="clear the lockstep flag (plant runs on the wall clock)")
    p.add_argument("--detector", choices=DETECTORS, default="gos",
                   help="fault detector: the GOS bank or a peer (docs/detectors.md)")
    p.add_argument("--threshold-scale", type=float, default=1.0,
                   help="multiplies every alarm threshold of the detector")
    p.add_argument("--ftc", choices=("on", "off"), default="on",
                   help="fault-tolerant control: feed the tracker from the observer that "
                        "ignores the isolated sensor")
    z = p.add_argument_group("Zenoh")
    z.add_argument("--no-zenoh", action="store_true", help="do not open a Zenoh session")
    z.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="Zenoh JSON5 configuration (replaces the loopback peer defaults)")
    z.add_argument("--zenoh-listen", action="append", default=[], metavar="EP",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7448 (repeatable; "
                        "default: a free loopback port, logged at start)")
    z.add_argument("--zenoh-connect", action="append", default=[], metavar="EP",
                   help="endpoint to connect to (repeatable)")
    z.add_argument("--residual-rate-hz", type=float, default=10.0,
                   help="decimated rate of quadfdi/<vehicle>/residuals (sensor time)")
    t = p.add_argument_group("timing and supervision")
    t.add_argument("--link-timeout-s", type=float, default=None,
                   help="wall time without a measurement set before link-lost (default "
                        f"{REALTIME_LINK_TIMEOUT_S} s in real time, {LOCKSTEP_LINK_TIMEOUT_S} s "
                        "in lockstep: there a loaded host or a datagram flood slows the "
                        "plant's ticks without any loss, and it re-sends an unanswered set "
                        "every 0.1 s while it lives)")
    t.add_argument("--sensor-timeout-s", type=float, default=0.25,
                   help="sensor time without a valid channel before sensor-invalid")
    t.add_argument("--reinit-gap-s", type=float, default=0.5,
                   help="sensor-time gap across a link loss that re-initialises the bank")
    t.add_argument("--exit-after-silence-s", type=float, default=None,
                   help="exit when no measurement set arrived for this long after the "
                        "last one (wall s; never before the first set: see "
                        "--first-set-timeout-s)")
    t.add_argument("--first-set-timeout-s", type=float, default=None,
                   help="exit when no measurement set arrived this long after start (wall "
                        "s; default: wait for the plant until --max-duration-s)")
    t.add_argument("--max-duration-s", type=float, default=None,
                   help="exit after this much wall time")
    b = p.add_argument_group("barometer")
    b.add_argument("--home-alt-m", type=float, default=None,
                   help="home altitude (m AMSL) subtracted from pressure_alt; default: the "
                        "scenario's home_alt_m, else 0")
    b.add_argument("--baro-zero-at-start", action="store_true",
                   help="instead, zero z_baro at the first valid sample (z = initial "
                        "estimate's z)")
    o = p.add_argument_group("output")
    o.add_argument("--log-dir", type=Path, default=None,
                   help="write companion.csv (per step) and companion_summary.json here")
    o.add_argument("--log-level", default="info",
                   choices=("debug", "info", "warning", "error"))
    o.add_argument("--log-json", action="store_true", help="log as JSON lines on stderr")
    return p


def config_from_args(a: argparse.Namespace):
    """AppConfig from parsed arguments (ValueError with a message on bad values)."""
    from companion.app import AppConfig, parse_setpoint_arg
    from companion.schema import check_vehicle
    from companion.zenoh_io import ZenohSettings

    check_vehicle(a.vehicle)
    link_timeout_s = a.link_timeout_s if a.link_timeout_s is not None else (
        LOCKSTEP_LINK_TIMEOUT_S if a.lockstep else REALTIME_LINK_TIMEOUT_S)
    for name, value in (("link_timeout_s", link_timeout_s),
                        ("sensor_timeout_s", a.sensor_timeout_s),
                        ("reinit_gap_s", a.reinit_gap_s),
                        ("residual_rate_hz", a.residual_rate_hz)):
        if value <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive")
    return AppConfig(
        gains_path=a.gains, scenario=a.scenario, vehicle=a.vehicle, mavlink_url=a.mavlink,
        zenoh=None if a.no_zenoh else ZenohSettings(listen=a.zenoh_listen,
                                                    connect=a.zenoh_connect,
                                                    config_file=a.zenoh_config),
        ftc=a.ftc == "on", log_dir=a.log_dir, signing_key_file=a.signing_key,
        lockstep=a.lockstep, max_duration_s=a.max_duration_s,
        exit_after_silence_s=a.exit_after_silence_s,
        first_set_timeout_s=a.first_set_timeout_s,
        setpoint=parse_setpoint_arg(a.setpoint) if a.setpoint else None,
        link_timeout_s=link_timeout_s, reinit_gap_s=a.reinit_gap_s,
        sensor_timeout_s=a.sensor_timeout_s, residual_rate_hz=a.residual_rate_hz,
        home_alt_m=a.home_alt_m, baro_zero_at_start=a.baro_zero_at_start,
        detector=a.detector, threshold_scale=a.threshold_scale)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level, args.log_json)
    from companion.app import build_app
    from design.errors import QuadfdiError

    try:
        cfg = config_from_args(args)
        check_gains(args.gains, args.allow_uncertified_gains)
        app = build_app(cfg)
    except (QuadfdiError, ValueError, OSError) as exc:
        log.error("%s", exc)
        return 2

    def on_signal(signum: int, _frame) -> None:
        app.request_stop(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    status = 0
    t0 = time.monotonic()
    try:
        app.run()
    except Exception:
        log.exception("companion loop failed")
        app.request_stop("error")
        status = 1
    finally:
        summary = app.close()
        timing = summary["loop_timing"]
        log.info("%d steps in %.1f s; compute median %s ms, p99 %s ms; rejected %d input(s)",
                 summary["steps"], time.monotonic() - t0, _fmt(timing["compute_median_ms"]),
                 _fmt(timing["compute_p99_ms"]), summary["rejected_total"])
    return status


def check_gains(path: Path, allow: bool = False) -> None:
    """The load check of a gains file (module docstring); raises GainsIntegrityError, or
    (``allow``) logs it as a warning."""
    from design.gains_check import GainsIntegrityError, check_file

    try:
        check_file(path)
    except GainsIntegrityError as exc:
        if not allow:
            raise
        log.warning("%s; flying it anyway (--allow-uncertified-gains)", exc)
    else:
        log.info("gains %s: integrity record and structural identities check", path)


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


if __name__ == "__main__":
    sys.exit(main())
