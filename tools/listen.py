"""Print the companion's diagnoses as they arrive: ``python -m tools.listen --connect EP``.

One line per ``quadfdi/<vehicle>/diagnosis`` payload, for a person at a terminal::

    t=  20.348 s  ISOLATED        sensor y     onset 20.212 s  fired x.zp  ftc no_y   [change]

``fired`` shows the signature in monitored-sensor order, the letter when that residual fired
and ``.`` when it did not (a fault on sensor k fires every residual but k's).  ``--json``
prints each raw payload as one JSON line instead (for scripts).  ``--all`` adds the
residuals and status topics (with ``--json`` only).  Key expressions, decoding and
validation come from :mod:`companion.schema`.

The companion listens on a loopback endpoint it logs at start (``tools.sitl`` logs it too
and writes it to ``run_info.json``); pass it with ``--connect``, or give a Zenoh JSON5
config for a router network with ``--zenoh-config``.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import signal
import sys
import threading
from typing import Any, Sequence

from companion import schema

log = logging.getLogger("tools.listen")


def format_diagnosis(p: dict[str, Any]) -> str:
    """One human-readable line for a ``quadfdi.diagnosis`` payload (see the module docstring)."""
    t = p.get("t_sim_s")
    onset = p.get("onset_t_s")
    sig = p.get("signature") or {}
    fired = "".join(s[0] if v else "." for s, v in sig.items()) or "-"
    ftc = p.get("ftc") or {}
    src = ftc.get("source", "?") + ("" if ftc.get("enabled", True) else " (FTC off)")
    extra = ""
    if p.get("invalid_sensors"):
        extra += f"  invalid {','.join(p['invalid_sensors'])}"
    if p.get("state") == "ambiguous" and p.get("candidates"):
        extra += f"  candidates {','.join(p['candidates'])}"
    return (f"t={'   -   ' if t is None else f'{t:8.3f}'} s  {str(p.get('state')).upper():<14}  "
            f"sensor {str(p.get('sensor') or '-'):<8}  "
            f"onset {'-' if onset is None else f'{onset:.3f} s':<9}  fired {fired:<6}  "
            f"ftc {src:<8}  [{p.get('reason', '?')}]{extra}  ({p.get('vehicle')})")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tools.listen",
        description="Subscribe to quadfdi/<vehicle>/diagnosis on Zenoh and print each "
                    "diagnosis on one line (or the raw payloads with --json).")
    p.add_argument("--vehicle", default="*",
                   help="vehicle id to follow (default: every vehicle, '*')")
    p.add_argument("--connect", action="append", default=[], metavar="EP",
                   help="endpoint to connect to, e.g. the companion's tcp/127.0.0.1:PORT "
                        "(repeatable)")
    p.add_argument("--listen", action="append", default=[], metavar="EP",
                   help="endpoint to listen on (repeatable; default a free loopback port)")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 configuration (replaces the loopback peer defaults)")
    p.add_argument("--json", action="store_true", help="print the raw payloads, one JSON per line")
    p.add_argument("--all", action="store_true",
                   help="also residuals and status (only with --json)")
    p.add_argument("--count", type=int, default=0,
                   help="exit after this many payloads (0: run until Ctrl-C)")
    p.add_argument("--timeout-s", type=float, default=0.0,
                   help="exit (status 1) if nothing arrived within this long (0: wait forever)")
    p.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"))
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper()),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if not args.connect and not args.zenoh_config and not args.listen:
        log.error("nothing to connect to: give --connect tcp/127.0.0.1:PORT (the companion "
                  "logs its listen endpoint; tools.sitl writes it to run_info.json), "
                  "--listen EP (and start the companion with --zenoh-connect EP), or "
                  "--zenoh-config FILE")
        return 2
    if args.all and not args.json:
        log.error("--all needs --json (only diagnoses have a one-line form)")
        return 2
    try:
        topics = ("diagnosis", "residuals", "status") if args.all else ("diagnosis",)
        keys = [schema.key_expr(args.vehicle, t) for t in topics]
    except schema.SchemaError as exc:
        log.error("%s", exc)
        return 2

    import zenoh

    from companion.zenoh_io import ZenohSettings, build_config, close_quietly

    settings = ZenohSettings(listen=list(args.listen), connect=list(args.connect),
                             config_file=args.zenoh_config).resolved()
    try:
        session = zenoh.open(build_config(settings))
    except Exception as exc:
        log.error("Zenoh session did not open: %s", exc)
        return 2
    q: queue.Queue[tuple[str, bytes]] = queue.Queue()
    subs = [session.declare_subscriber(k, lambda s: q.put((str(s.key_expr), s.payload.to_bytes())))
            for k in keys]
    log.info("listening on %s (listen %s, connect %s)", keys, settings.listen, settings.connect)
    stop = threading.Event()

    def on_signal(_sig: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    n = 0
    code = 0
    waited = 0.0
    try:
        while not stop.is_set():
            try:
                key, data = q.get(timeout=0.2)
            except queue.Empty:
                waited += 0.2
                if args.timeout_s and n == 0 and waited >= args.timeout_s:
                    log.error("no payload within %.1f s", args.timeout_s)
                    code = 1
                    break
                continue
            try:
                payload = schema.decode(data)
            except schema.SchemaError as exc:
                log.warning("payload on %s rejected: %s", key, exc)
                continue
            if args.json:
                print(json.dumps(payload, separators=(",", ":")), flush=True)
            else:
                print(format_diagnosis(payload), flush=True)
            n += 1
            if args.count and n >= args.count:
                break
    except BrokenPipeError:  # e.g. piped into head
        pass
    finally:
        close_quietly([*subs, session])
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
