"""Command line of the plant simulator: ``python -m plant_sim --help``.

Order of work (nothing is half-run): parse arguments, load and validate the scenario and the
signing key, then open the sockets, then create the log directory, then run.  Exit codes:
0 done or stopped by SIGINT/SIGTERM (logs written), 2 invalid scenario or arguments,
3 lockstep command timeout, 4 no peer within --peer-timeout-s, 1 anything else.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from shared.channels import target_table
from plant_sim.errors import LockstepTimeoutError, PeerTimeoutError
from shared.errors import ScenarioError
from shared.fault_spec import FAULT_KINDS, is_required
from shared.scenario import builtin_scenarios, load_scenario

log = logging.getLogger("plant_sim")

EXIT_OK, EXIT_ERROR, EXIT_INVALID, EXIT_LOCKSTEP_TIMEOUT, EXIT_NO_PEER = 0, 1, 2, 3, 4


def build_parser() -> argparse.ArgumentParser:
    from plant_sim.link import DEFAULT_MAVLINK, FailsafeConfig
    fs = FailsafeConfig()
    p = argparse.ArgumentParser(
        prog="python -m plant_sim",
        description="quadfdi plant simulator: nonlinear quadrotor, sensors, fault injection, "
                    "MAVLink 2 over UDP (the vehicle side; the companion connects to it).",
        epilog="Logs: <log-dir>/truth.csv, run_meta.json, link_stats.json, plant.tlog "
               "(see plant_sim/README.md).  Exit codes: 0 ok/stopped, 2 invalid input, "
               "3 lockstep timeout, 4 no peer.")
    p.add_argument("--scenario", help="built-in scenario name or TOML file")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="mode", action="store_const", const="lockstep",
                      help="advance a tick only after the command answering it (default)")
    mode.add_argument("--realtime", dest="mode", action="store_const", const="realtime",
                      help="run on the wall clock, holding the last command")
    p.set_defaults(mode="lockstep")
    p.add_argument("--mavlink", default=DEFAULT_MAVLINK,
                   help=f"pymavlink connection string of the main link (default {DEFAULT_MAVLINK})")
    p.add_argument("--gcs", help="second output for a ground station, e.g. udpout:127.0.0.1:14550")
    p.add_argument("--gcs-rate-hz", type=float, default=50.0,
                   help="sensor sets per simulated second forwarded to --gcs (default 50; "
                        "HEARTBEAT always)")
    p.add_argument("--peer", metavar="HOST:PORT",
                   help="pair only with this address (the companion's source address); "
                        "default: the first peer whose HIL_ACTUATOR_CONTROLS answers a set")
    p.add_argument("--resend-timeout-s", type=float, default=None,
                   help="lockstep: send an unanswered set again after this (s, default 0.1)")
    p.add_argument("--log-dir", help="directory for the run logs (default runs/<scenario>-<UTC time>)")
    p.add_argument("--no-logs", action="store_true", help="write no logs at all")
    p.add_argument("--signing-key", help="MAVLink 2 signing key file (32 raw bytes, 64 hex "
                                         "digits, or a passphrase hashed with SHA-256)")
    p.add_argument("--command-timeout-s", type=float, default=5.0,
                   help="lockstep: give up if a tick is not answered within this (s, default 5)")
    p.add_argument("--peer-timeout-s", type=float, default=0.0,
                   help="give up if no peer HEARTBEAT arrives within this (s; 0 = wait forever)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="real time: simulation speed as a multiple of the wall clock (default 1)")
    p.add_argument("--command-loss-timeout-s", type=float, default=fs.command_loss_timeout_s,
                   help=f"real time: failsafe after this long without a valid command "
                        f"(s, default {fs.command_loss_timeout_s})")
    p.add_argument("--failsafe-hold-s", type=float, default=fs.hold_s,
                   help=f"real time: failsafe attitude and altitude hold before the descent "
                        f"(s, default {fs.hold_s})")
    p.add_argument("--failsafe-descend-s", type=float, default=fs.descend_s,
                   help=f"real time: longest failsafe descent; the motors go to their minimum "
                        f"at touchdown, or after this without one (s, default {fs.descend_s})")
    p.add_argument("--failsafe-descend-rate-m-s", type=float, default=fs.descend_rate_m_s,
                   help=f"real time: failsafe descent rate above --failsafe-slow-height-m "
                        f"(m/s, default {fs.descend_rate_m_s})")
    p.add_argument("--failsafe-land-rate-m-s", type=float, default=fs.land_rate_m_s,
                   help=f"real time: failsafe descent rate at the ground (m/s, default "
                        f"{fs.land_rate_m_s})")
    p.add_argument("--failsafe-slow-height-m", type=float, default=fs.slow_height_m,
                   help=f"real time: height over the ground ([ground] z_m of the scenario) "
                        f"below which the failsafe descent slows down (m, default "
                        f"{fs.slow_height_m})")
    p.add_argument("--duration-s", type=float, help="override the scenario duration (s)")
    p.add_argument("--seed", type=int, help="override the scenario seed")
    p.add_argument("--check", action="store_true", help="validate the scenario and exit")
    p.add_argument("--list-scenarios", action="store_true", help="list the built-in scenarios")
    p.add_argument("--list-fault-targets", action="store_true",
                   help="list the fault targets (scenario 'sensor = ...') and fault kinds")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def _print_targets() -> None:
    rows = target_table()
    w = max(len(r[0]) for r in rows)
    print(f"{'target':<{w}}  {'kind':<11}  {'unit':<6}  description")
    for name, kind, unit, desc in rows:
        print(f"{name:<{w}}  {kind:<11}  {unit:<6}  {desc}")
    print("\nfault kinds and parameters (* required):")
    for kind, params in FAULT_KINDS.items():
        ps = ", ".join(f"{n}{'*' if is_required(d) else '=' + repr(d)}" for n, d in params.items())
        print(f"  {kind:<13} {ps or '-'}")


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.list_scenarios:
        items = builtin_scenarios()
        w = max(len(n) for n in items)
        for name, desc in items.items():
            print(f"{name:<{w}}  {desc}")
        return EXIT_OK
    if args.list_fault_targets:
        _print_targets()
        return EXIT_OK
    if not args.scenario:
        log.error("--scenario is required (python -m plant_sim --list-scenarios)")
        return EXIT_INVALID

    # ---- validation: everything before any socket or file
    try:
        scenario = load_scenario(args.scenario).with_overrides(args.duration_s, args.seed)
    except ScenarioError as exc:
        log.error("invalid scenario: %s", exc)
        return EXIT_INVALID
    for f in scenario.faults:
        if f.start_s >= scenario.duration_s:
            log.warning("fault %d (%s %s at %.3f s) starts after the end of this %.3f s run",
                        f.index, f.sensor, f.kind, f.start_s, scenario.duration_s)
    if args.resend_timeout_s is not None and not args.resend_timeout_s > 0:
        log.error("--resend-timeout-s must be positive, got %s", args.resend_timeout_s)
        return EXIT_INVALID
    for name, v in (("--command-timeout-s", args.command_timeout_s), ("--speed", args.speed),
                    ("--command-loss-timeout-s", args.command_loss_timeout_s),
                    ("--failsafe-descend-rate-m-s", args.failsafe_descend_rate_m_s),
                    ("--failsafe-land-rate-m-s", args.failsafe_land_rate_m_s),
                    ("--failsafe-slow-height-m", args.failsafe_slow_height_m)):
        if not v > 0:
            log.error("%s must be positive, got %s", name, v)
            return EXIT_INVALID
    # pymavlink is imported only now, after the cheap checks: --help and --list-* stay fast.
    from plant_sim import link as linkmod
    for name, dev in (("--mavlink", args.mavlink), ("--gcs", args.gcs)):
        why = linkmod.check_device(dev) if dev else None
        if why:
            log.error("%s %s", name, why)
            return EXIT_INVALID
    peer = None
    if args.peer:
        try:
            peer = linkmod.parse_peer(args.peer)
        except ValueError as exc:
            log.error("--peer %s", exc)
            return EXIT_INVALID
    key = None
    if args.signing_key:
        try:
            key = linkmod.load_signing_key(args.signing_key)
        except (OSError, ValueError) as exc:
            log.error("signing key: %s", exc)
            return EXIT_INVALID
    if args.check:
        print(f"{scenario.source}: ok ({scenario.name}, {scenario.duration_s} s, "
              f"{len(scenario.faults)} faults)")
        return EXIT_OK

    from plant_sim.logs import TlogWriter, write_json_atomic
    from plant_sim.session import PlantSession

    # ---- sockets
    try:
        link = linkmod.MavlinkLink(args.mavlink, args.gcs, key, None,
                                   sim_stamps=args.mode == "lockstep",
                                   gcs_rate_hz=args.gcs_rate_hz, peer=peer,
                                   resend_s=args.resend_timeout_s or linkmod.RESEND_S)
    except linkmod.LinkOpenError as exc:
        # e.g. the port is taken (a second plant): name the option and the address.
        log.error("cannot open %s %s: %s", "--gcs" if exc.role == "gcs" else "--mavlink",
                  exc.device, exc.reason)
        return EXIT_INVALID
    except (OSError, ValueError) as exc:
        log.error("cannot open MAVLink %s: %s", args.mavlink, exc)
        return EXIT_INVALID
    # ---- logs
    log_dir: Path | None = None
    if not args.no_logs:
        log_dir = Path(args.log_dir) if args.log_dir else Path("runs") / (
            f"{scenario.name}-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}")
        try:
            log_dir.mkdir(parents=True, exist_ok=True)
            link.tlog = TlogWriter(log_dir / "plant.tlog")
        except OSError as exc:
            log.error("cannot create log dir %s: %s", log_dir, exc)
            link.close()
            return EXIT_ERROR

    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping, writing logs", signum)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    session = PlantSession(scenario, record=log_dir is not None)
    wall0 = time.monotonic()

    def link_stats(code: int | None) -> dict:
        """link_stats.json: the counters, ticks, wall times (``code`` None: a partial one)."""
        now = time.monotonic()
        loop = now - link.t_first_tick if link.t_first_tick is not None else 0.0
        ticks, stats = session.k, linkmod.stats_dict(link)
        return {**stats, "ticks_done": ticks, "wall_time_s": round(now - wall0, 3),
                "loop_time_s": round(loop, 3),
                "plant_busy_us_per_tick": round((loop - stats["wait_s"]) / ticks * 1e6, 1)
                if ticks and args.mode == "lockstep" else None,
                "ticks_per_s": round(ticks / loop, 1) if loop > 0 else None,
                "exit_code": code, **({"partial": True} if code is None else {})}

    if log_dir is not None:
        # Nothing lost on a SIGKILL: truth.csv in blocks of 0.1 s sim, run_meta.json and
        # link_stats.json rewritten (atomically) every second of sim time, the tlog
        # flushed with each truth block.
        def every_second(_rows: int) -> None:
            write_json_atomic(log_dir / "link_stats.json", link_stats(None))

        session.stream_logs(log_dir, {"mode": args.mode}, on_second=every_second)
        if link.tlog is not None:
            session.recorder.on_flush.append(lambda _rows: link.tlog.flush())
        every_second(0)
    log.info("scenario %s (%s): %.3f s, %d ticks, %s mode, MAVLink %s%s", scenario.name,
             scenario.source, scenario.duration_s, scenario.n_ticks, args.mode, args.mavlink,
             ", signed" if key else "")
    code = EXIT_OK
    try:
        if args.mode == "lockstep":
            linkmod.run_lockstep(session, link, args.command_timeout_s, args.peer_timeout_s, stop)
        else:
            linkmod.run_realtime(session, link, args.speed, args.peer_timeout_s,
                                 linkmod.FailsafeConfig(args.command_loss_timeout_s,
                                                        args.failsafe_hold_s,
                                                        args.failsafe_descend_s,
                                                        args.failsafe_descend_rate_m_s,
                                                        args.failsafe_land_rate_m_s,
                                                        args.failsafe_slow_height_m), stop)
        if session.done:
            link.send_statustext(session.t_us, linkmod.mavlink2.MAV_SEVERITY_INFO,
                                 "plant_sim: run complete")
            # "Run complete" for the peer (the companion then expects silence, not a lost
            # link); three copies, so that a lossy link still delivers one.
            for _ in range(3):
                link.send_heartbeat(session.t_us, linkmod.mavlink2.MAV_STATE_POWEROFF)
    except LockstepTimeoutError as exc:
        log.error("%s", exc)
        code = EXIT_LOCKSTEP_TIMEOUT
    except PeerTimeoutError as exc:
        log.error("%s", exc)
        code = EXIT_NO_PEER
    finally:
        final = link_stats(code)
        loop, ticks, stats = final["loop_time_s"], final["ticks_done"], final
        link.close()
        if link.tlog is not None:
            link.tlog.close()
        if log_dir is not None:
            session.write_logs(log_dir, {"mode": args.mode})
            write_json_atomic(log_dir / "link_stats.json", final)
        log.info("%d/%d ticks in %.2f s from tick 0 (%.0f ticks/s, %.1fx real time); rx bad %d, "
                 "bad signature %d, unknown %d, invalid commands %d%s", ticks, scenario.n_ticks,
                 loop, ticks / loop if loop > 0 else 0.0,
                 ticks * scenario.rates.tick_us * 1e-6 / loop if loop > 0 else 0.0,
                 stats["rx_bad_data"], stats["rx_bad_signature"], stats["rx_unknown_id"],
                 stats["rx_commands_invalid"], f"; logs in {log_dir}" if log_dir else "")
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
