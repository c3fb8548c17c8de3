"""A minimal stand-in for the companion: answers every sensor set with a fixed command.

``python -m plant_sim.hover_client --mavlink udpout:127.0.0.1:14560`` connects to a plant,
sends HEARTBEAT (system 1, component 191, MAV_TYPE_ONBOARD_CONTROLLER) until the plant's
HEARTBEAT arrives, then answers each SYSTEM_TIME marker with HIL_ACTUATOR_CONTROLS
(time_usec = the marker's time, flags bit 0 = lockstep).  Useful to smoke-test the plant,
to measure lockstep throughput, and in the tests.  It does not control anything: with the
hover command the vehicle drifts under the disturbance.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from plant_sim.link import ensure_mavlink2, load_signing_key, mavlink2, mavutil

log = logging.getLogger("plant_sim.hover_client")
COMPANION_COMPID = 191


@dataclass
class ClientResult:
    """What the client saw: sets answered, stamps of the markers, message counts."""

    answered: int = 0
    marker_ms: list[int] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    first: dict[str, Any] = field(default_factory=dict)   # first message of each type
    ended: bool = False
    wall_s: float = 0.0


def run_client(device: str, command: Sequence[float] | Callable[[int], Sequence[float]],
               max_sets: int | None = None, timeout_s: float = 10.0,
               signing_key: bytes | None = None, keep: Sequence[str] = ()) -> ClientResult:
    """Connect to a plant and answer each set until the run ends or ``max_sets`` are answered.

    Parameters
    ----------
    device : pymavlink connection string towards the plant (``udpout:127.0.0.1:PORT``).
    command : 4 normalised motor commands, or ``f(t_us) -> command``.
    max_sets : stop after answering this many sets (None: until the plant says it is done).
    timeout_s : give up after this long without any message from the plant (s).
    signing_key : sign outgoing packets with this key (None: unsigned).
    keep : message types whose every instance is kept in ``result.first[type + "_all"]``.
    """
    ensure_mavlink2()
    conn = mavutil.mavlink_connection(device, source_system=1, source_component=COMPANION_COMPID)
    if signing_key is not None:
        conn.setup_signing(signing_key, sign_outgoing=True)
    mav = conn.mav
    res = ClientResult()
    t0 = last_rx = time.monotonic()
    got_hb = False
    next_hb = 0.0
    try:
        while True:
            now = time.monotonic()
            if now - last_rx > timeout_s:
                log.warning("no message from the plant for %.1f s", timeout_s)
                break
            if not got_hb and now >= next_hb or now >= next_hb + 1.0:
                mav.heartbeat_send(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                   mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE)
                next_hb = now + (0.2 if not got_hb else 1.0)
            m = conn.recv_match(blocking=True, timeout=0.1)
            if m is None:
                continue
            last_rx = time.monotonic()
            t = m.get_type()
            res.counts[t] = res.counts.get(t, 0) + 1
            res.first.setdefault(t, m)
            if t in keep:
                res.first.setdefault(t + "_all", []).append(m)
            if t == "HEARTBEAT":
                got_hb = True
                if m.system_status == mavlink2.MAV_STATE_POWEROFF:
                    res.ended = True
                    break
            elif t == "SYSTEM_TIME":
                t_us = m.time_boot_ms * 1000
                c = command(t_us) if callable(command) else command
                mav.hil_actuator_controls_send(t_us, list(c) + [0.0] * 12, 0, 1)
                res.answered += 1
                res.marker_ms.append(m.time_boot_ms)
                if max_sets is not None and res.answered >= max_sets:
                    break
    finally:
        res.wall_s = time.monotonic() - t0
        conn.close()
    return res


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m plant_sim.hover_client",
                                description="Answer every plant sensor set with a constant "
                                            "normalised motor command (smoke test, throughput).")
    p.add_argument("--mavlink", default="udpout:127.0.0.1:14560", help="connection to the plant")
    p.add_argument("--command", type=float, nargs=4, default=[0.4291875] * 4,
                   metavar=("M1", "M2", "M3", "M4"),
                   help="normalised motor commands, MOTOR_NAMES order (default: paper hover)")
    p.add_argument("--max-sets", type=int, help="stop after this many sets")
    p.add_argument("--signing-key", help="signing key file (as for the plant)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    key = load_signing_key(args.signing_key) if args.signing_key else None
    r = run_client(args.mavlink, args.command, args.max_sets, signing_key=key)
    log.info("answered %d sets in %.2f s (%.0f sets/s)%s", r.answered, r.wall_s,
             r.answered / r.wall_s if r.wall_s else 0.0, "; plant finished" if r.ended else "")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
