"""Non-blocking Zenoh publisher (and setpoint subscriber) of the companion.

The control loop calls :meth:`ZenohPublisher.publish`, which only appends ``(topic,
payload)`` to a bounded deque and returns: when the deque is full the *oldest* entry is
dropped and counted.  A separate daemon thread opens the Zenoh session (so a slow open, an
absent peer or a bad configuration never stalls the loop), encodes each payload with
:func:`companion.schema.encode` and puts it with congestion control DROP (Zenoh itself drops
rather than blocks when a link is congested).

Default configuration (:func:`build_config`): peer mode, multicast scouting off, listen on
``tcp/127.0.0.1:<free port>`` and connect to the endpoints given, so two processes on one
machine find each other without a router.  ``--zenoh-config FILE`` (JSON5, Zenoh's own
format) replaces those defaults for a real network; explicit ``--zenoh-listen`` /
``--zenoh-connect`` endpoints still override its ``listen``/``connect`` sections.
"""

from __future__ import annotations

import collections
import json
import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Final, Mapping, Sequence

from companion import schema
from shared.net import free_tcp_port

log = logging.getLogger(__name__)

DEFAULT_QUEUE_SIZE: Final[int] = 256
LOOPBACK: Final[str] = "127.0.0.1"


def loopback_endpoint(port: int | None = None) -> str:
    """``tcp/127.0.0.1:<port>`` (a free port if None)."""
    return f"tcp/{LOOPBACK}:{free_tcp_port() if port is None else int(port)}"


@dataclass
class ZenohSettings:
    """Where the Zenoh session listens/connects (resolved before the session opens)."""

    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    config_file: str | None = None

    def resolved(self) -> "ZenohSettings":
        """A copy with a free loopback listen endpoint when neither listen nor a file is set."""
        listen = list(self.listen)
        if not listen and self.config_file is None:
            listen = [loopback_endpoint()]
        return ZenohSettings(listen=listen, connect=list(self.connect),
                             config_file=self.config_file)


def build_config(settings: ZenohSettings) -> Any:
    """A ``zenoh.Config`` for ``settings`` (see the module docstring for the defaults)."""
    import zenoh

    if settings.config_file is not None:
        cfg = zenoh.Config.from_file(str(Path(settings.config_file)))
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps("peer"))
        cfg.insert_json5("scouting/multicast/enabled", "false")
    if settings.listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    if settings.connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    return cfg


class LatestValue:
    """A thread-safe slot holding the latest value written (for the setpoint subscriber)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._value: Any = None
        self.updates = 0

    def set(self, value: Any) -> None:
        with self._lock:
            self._value = value
            self.updates += 1

    def get(self) -> Any:
        with self._lock:
            return self._value


def parse_setpoint(data: bytes | str) -> tuple[float, float, float, float]:
    """(x_m, y_m, z_m, psi_rad) from a setpoint payload; raises :class:`schema.SchemaError`.

    Accepts the bare form ``{x_m, y_m, z_m, psi_rad}`` (what a person types) and the full
    ``quadfdi.setpoint`` payload (schema + version, checked when present).
    """
    obj = schema.decode(data, check=False)
    if "schema" in obj:
        schema.validate(obj)
    else:
        schema.validate({"schema": schema.SCHEMAS["setpoint"], "version": schema.VERSION,
                         **obj})
    return float(obj["x_m"]), float(obj["y_m"]), float(obj["z_m"]), float(obj["psi_rad"])


class ZenohPublisher:
    """Bounded, drop-oldest publishing queue drained by a Zenoh thread.

    Parameters
    ----------
    vehicle : vehicle id (key expressions ``quadfdi/<vehicle>/<topic>``).
    settings : endpoints / config file (resolved: a free loopback port by default).
    queue_size : entries the queue holds before the oldest is dropped.
    setpoint : if given, a subscriber on ``quadfdi/<vehicle>/setpoint`` writes
        (x_m, y_m, z_m, psi_rad) tuples into it.
    start : start the thread now (tests pass False to exercise the queue alone).
    """

    def __init__(self, vehicle: str, settings: ZenohSettings | None = None,
                 queue_size: int = DEFAULT_QUEUE_SIZE, setpoint: LatestValue | None = None,
                 start: bool = True) -> None:
        self.vehicle = schema.check_vehicle(vehicle)
        self.settings = (settings or ZenohSettings()).resolved()
        self.queue_size = int(queue_size)
        self._q: collections.deque[tuple[str, Mapping[str, Any]]] = collections.deque(
            maxlen=self.queue_size)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._setpoint = setpoint
        self.enqueued = 0
        self.dropped = 0          # dropped because the queue was full (oldest first)
        self.published = 0
        self.errors = 0           # encode/put failures (payload lost, thread keeps going)
        self.setpoints_rejected = 0
        self.session_open = False
        self.session_error: str | None = None
        self._thread: threading.Thread | None = None
        if start:
            self.start()

    # ------------------------------------------------------------------ loop side
    def publish(self, topic: str, payload: Mapping[str, Any]) -> None:
        """Queue ``payload`` for ``topic``; never blocks (drops the oldest when full)."""
        with self._lock:
            if len(self._q) == self.queue_size:
                self.dropped += 1  # the deque's maxlen drops the oldest on append
            self._q.append((topic, payload))
            self.enqueued += 1
        self._wake.set()

    @property
    def queued(self) -> int:
        return len(self._q)

    def counters(self) -> dict[str, Any]:
        """Counters for the status payload and the summary."""
        return {"enqueued": self.enqueued, "published": self.published,
                "dropped": self.dropped, "queued": self.queued, "errors": self.errors,
                "session_open": self.session_open, "listen": list(self.settings.listen),
                "connect": list(self.settings.connect),
                "setpoints_rejected": self.setpoints_rejected}

    # ------------------------------------------------------------------ thread side
    def start(self) -> None:
        """Start the publishing thread (idempotent)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="zenoh-publisher",
                                            daemon=True)
            self._thread.start()

    def _on_setpoint(self, sample: Any) -> None:
        try:
            sp = parse_setpoint(sample.payload.to_bytes())
        except schema.SchemaError as exc:
            self.setpoints_rejected += 1
            log.warning("setpoint rejected: %s", exc)
            return
        assert self._setpoint is not None
        self._setpoint.set(sp)
        log.info("setpoint from Zenoh: x=%.3f y=%.3f z=%.3f psi=%.3f", *sp)

    def _run(self) -> None:
        import zenoh

        try:
            session = zenoh.open(build_config(self.settings))
        except Exception as exc:  # bad config/endpoint: keep counting, never raise
            self.session_error = str(exc)
            log.error("Zenoh session did not open (%s); diagnoses are not published", exc)
            self._drain_without_session()
            return
        self.session_open = True
        log.info("Zenoh peer session open, listen %s, connect %s", self.settings.listen,
                 self.settings.connect)
        pubs: dict[str, Any] = {}
        sub = None
        try:
            for topic in ("diagnosis", "residuals", "status"):
                pubs[topic] = session.declare_publisher(
                    schema.key_expr(self.vehicle, topic),
                    encoding=zenoh.Encoding.APPLICATION_JSON,
                    congestion_control=zenoh.CongestionControl.DROP)
            if self._setpoint is not None:
                sub = session.declare_subscriber(schema.key_expr(self.vehicle, "setpoint"),
                                                 self._on_setpoint)
            while True:
                self._wake.wait(0.2)
                self._wake.clear()
                self._drain(pubs)
                if self._stop.is_set():
                    self._drain(pubs)
                    break
        finally:
            try:
                if sub is not None:
                    sub.undeclare()
                for p in pubs.values():
                    p.undeclare()
                session.close()
            except Exception as exc:
                log.debug("Zenoh close: %s", exc)
            self.session_open = False

    def _pop(self) -> tuple[str, Mapping[str, Any]] | None:
        with self._lock:
            return self._q.popleft() if self._q else None

    def _drain(self, pubs: Mapping[str, Any]) -> None:
        while (item := self._pop()) is not None:
            topic, payload = item
            try:
                pubs[topic].put(schema.encode(payload))
                self.published += 1
            except Exception as exc:
                self.errors += 1
                log.debug("Zenoh put on %s failed: %s", topic, exc)

    def _drain_without_session(self) -> None:
        # Without a session the queue still drops oldest when full; nothing else to do.
        self._stop.wait()

    def close(self, timeout_s: float = 2.0) -> None:
        """Flush what is queued (up to ``timeout_s``), close the session, join the thread."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("Zenoh thread did not stop within %.1f s; abandoning it", timeout_s)


class NullPublisher:
    """Stand-in when Zenoh is disabled (``--no-zenoh``): counts and discards."""

    def __init__(self) -> None:
        self.enqueued = 0
        self.settings = ZenohSettings()

    def publish(self, topic: str, payload: Mapping[str, Any]) -> None:
        self.enqueued += 1

    def counters(self) -> dict[str, Any]:
        return {"enabled": False, "enqueued": self.enqueued, "published": 0, "dropped": 0,
                "queued": 0}

    def close(self, timeout_s: float = 2.0) -> None:
        pass


def subscribe(settings: ZenohSettings, key: str, callback: Callable[[str, bytes], None]) -> Any:
    """Open a peer session and subscribe ``callback(key, payload_bytes)`` to ``key``.

    Returns ``(session, subscriber)``; close the session when done.  For tests and tools.
    """
    import zenoh

    session = zenoh.open(build_config(settings))
    sub = session.declare_subscriber(
        key, lambda s: callback(str(s.key_expr), s.payload.to_bytes()))
    return session, sub


def close_quietly(objs: Sequence[Any]) -> None:
    """Close Zenoh sessions/subscribers, ignoring errors (teardown helper)."""
    for o in objs:
        try:
            o.close() if hasattr(o, "close") else o.undeclare()
        except Exception:
            pass

