"""The companion's MAVLink 2 endpoint: a thin socket shell around a pure decoder.

* :class:`Decoder` (pure, no sockets): bytes of one datagram -> decoded pymavlink messages
  (:meth:`Decoder.feed`), or straight to measurement sets (:meth:`Decoder.feed_sets`: the
  plain datagram's payload tuples into the compiled assembly, the rest through pymavlink).
  pymavlink's robust parser turns garbage, bad CRCs and rejected signatures into BAD_DATA
  records (which :class:`companion.assembly.Assembler` counts by reason); anything else the
  parser raises is caught and counted as ``parse_error``, so hostile bytes are never fatal.
* :class:`MavlinkEndpoint`: opens a pymavlink connection string (``udpout:127.0.0.1:14560``
  by default: the plant listens with ``udpin``), forces MAVLink 2 (a v2.0 ``common``
  MAVLink object is installed whatever the ``MAVLINK20`` environment says), reads raw
  datagrams itself (``select`` on the connection's socket, non-blocking) and sends
  HEARTBEAT (1 Hz, MAV_TYPE_ONBOARD_CONTROLLER), HIL_ACTUATOR_CONTROLS and STATUSTEXT as
  system 1, component 191 (MAV_COMP_ID_ONBOARD_COMPUTER).  On a numeric udpout link it
  takes datagrams only from the plant's address (the one it sends to: anyone else's are
  dropped unread, counted ``rx_not_from_plant``), asks for a :data:`RCVBUF_BYTES` receive
  buffer, and answers a set that comes again byte for byte (the lockstep plant re-sends an
  unanswered set) with its command again (``sent["HIL_ACTUATOR_CONTROLS_resent"]``).

Signing key file (the rule of :mod:`shared.mavlink_signing`, shared with the plant): a
file of exactly 32 bytes is the raw key; otherwise its UTF-8 text, stripped, is either 64
hexadecimal digits (the key) or a passphrase whose SHA-256 digest is the key (what MAVProxy's
``signing setup <passphrase>`` does).  :func:`write_signing_key` writes the hex form (0600).  With
a key, outgoing packets are signed and incoming unsigned or wrongly signed packets are
dropped by the parser and counted (``unsigned`` / ``bad_signature``).
"""

from __future__ import annotations

import functools
import logging
import select
import socket
import time
from collections.abc import Sequence
from typing import Any, Final

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from companion.assembly import Assembler, MeasurementSet, RejectCounters
from design.errors import SigningKeyError  # noqa: F401  (re-exported: callers catch it here)
from shared import mavlink_wire as _wire
from shared.mavlink_signing import (  # noqa: F401
    check_signature_first,
    configure_signing,
    load_signing_key,
    parse_signing_key,
    signing_timestamp_now,
    write_signing_key,
)

log = logging.getLogger(__name__)

_UDP_MAX: Final[int] = 65535  # largest UDP payload: a datagram is never cut on read

COMPANION_SYSID: Final[int] = 1
COMPANION_COMPID: Final[int] = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
DEFAULT_URL: Final[str] = "udpout:127.0.0.1:14560"  # plant_sim listens udpin:...:14560
HEARTBEAT_PERIOD_S: Final[float] = 1.0
#: HIL_ACTUATOR_CONTROLS.flags bit 0: the plant runs in lockstep (INTERFACES.md).
HIL_FLAG_LOCKSTEP: Final[int] = 1
STATUSTEXT_MAX: Final[int] = 50  # characters in one STATUSTEXT (no chunking)
#: Receive buffer asked for (:func:`shared.mavlink_wire.set_rcvbuf`, 8 MiB).
RCVBUF_BYTES: Final[int] = _wire.RCVBUF_BYTES

SEVERITY: Final[dict[str, int]] = {
    "EMERGENCY": mavlink2.MAV_SEVERITY_EMERGENCY, "ALERT": mavlink2.MAV_SEVERITY_ALERT,
    "CRITICAL": mavlink2.MAV_SEVERITY_CRITICAL, "ERROR": mavlink2.MAV_SEVERITY_ERROR,
    "WARNING": mavlink2.MAV_SEVERITY_WARNING, "NOTICE": mavlink2.MAV_SEVERITY_NOTICE,
    "INFO": mavlink2.MAV_SEVERITY_INFO, "DEBUG": mavlink2.MAV_SEVERITY_DEBUG,
}



def new_mavlink(file: Any = None, sysid: int = COMPANION_SYSID,
                compid: int = COMPANION_COMPID, key: bytes | None = None) -> Any:
    """A MAVLink 2 ``common`` protocol object (robust parsing on) for encoding/decoding."""
    mav = mavlink2.MAVLink(file, srcSystem=sysid, srcComponent=compid)
    mav.robust_parsing = True
    configure_signing(mav, key)
    return mav


# --------------------------------------------------------------------------- decoder
# The unsigned fast paths live in shared.mavlink_wire (shared with the plant); re-exported
# here because tests and tools import them from companion.link.
FAST_DECODE: Final[tuple[str, ...]] = _wire.FAST_DECODE
fast_parse = _wire.fast_parse


class Decoder:
    """Pure datagram decoder around one pymavlink MAVLink object (shared signing state)."""

    def __init__(self, mav: Any, counters: RejectCounters) -> None:
        self.mav = mav
        self.counters = counters
        self.datagrams = 0
        self.bytes = 0

    def feed(self, data: bytes | bytearray, datagram: bool = True) -> list[Any]:
        """Decode ``data``; return the messages (BAD_DATA records included, for counting).

        With ``datagram`` (UDP), a packet cut at the end of the datagram cannot continue in
        the next one, so the leftover bytes are dropped (counted ``parse_error``) instead of
        corrupting the next datagram.
        """
        self.datagrams += 1
        self.bytes += len(data)
        if datagram:
            fast = fast_parse(self.mav, bytes(data))
            if fast is not None:
                return fast
        return self._parse(data, datagram)

    def feed_sets(self, data: bytes, assembler: Assembler) -> list[MeasurementSet]:
        """One UDP datagram -> the measurement sets ``assembler`` completes with it.

        The plain datagram (unsigned, well-formed MAVLink 2 of the fast types:
        :func:`shared.mavlink_wire.scan`) goes from its payload tuples to the assembly
        kernel without message objects (:meth:`Assembler.ingest_frames`); anything else is
        parsed by pymavlink (:meth:`feed`) and each message taken by
        :meth:`Assembler.ingest`.  Both end in the same kernel, and leave the parser in
        the state ``parse_buffer`` would.
        """
        if type(data) is not bytes:
            data = bytes(data)
        self.datagrams += 1
        self.bytes += len(data)
        mav = self.mav
        frames = _wire.scan(data) if _wire.plain_ready(mav) else None
        if frames is not None:
            _wire.commit(mav, len(data), len(frames))
            return assembler.ingest_frames(frames)
        ingest = assembler.ingest
        return [ms for m in self._parse(data, True) for ms in ingest(m)]

    def _parse(self, data: bytes | bytearray, datagram: bool) -> list[Any]:
        """pymavlink's parser on ``data`` (whatever the fast paths declined)."""
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception as exc:  # hostile bytes must never end the process
            log.debug("parser raised %r; buffer reset", exc)
            self.counters.count("parse_error", "parser_exception")
            self._reset_parser()
            return []
        if datagram and len(self.mav.buf) - self.mav.buf_index > 0:
            self.counters.count("parse_error", "truncated")
            self._reset_parser()
        return msgs

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        self.mav.have_prefix_error = False


# --------------------------------------------------------------------------- endpoint
_ZERO_CONTROLS: Final[tuple[float, ...]] = (0.0,) * 12   # HIL_ACTUATOR_CONTROLS controls[4..15]


def _is_ipv4(host: str) -> bool:
    """True if ``host`` is a dotted IPv4 address (nothing to resolve)."""
    try:
        return socket.inet_aton(host) is not None and host.count(".") == 3
    except OSError:
        return False


def _send_ignoring_errors(sendto: Any, addr: tuple[str, int], buf: bytes) -> None:
    """``sendto(buf, addr)``; a socket error is ignored, as pymavlink's mavudp.write does
    (e.g. ECONNREFUSED while the plant is not up yet: the datagram is lost, as on UDP)."""
    try:
        sendto(buf, addr)
    except OSError:
        pass


class MavlinkEndpoint:
    """UDP (or any pymavlink connection string) endpoint of the companion; never blocks long.

    Parameters
    ----------
    url : pymavlink connection string, e.g. ``udpout:127.0.0.1:14560``.
    counters : where rejected input is counted (shared with the assembler).
    signing_key : 32-byte key, or None for no signing.
    sysid, compid : our identity (1, 191).
    """

    def __init__(self, url: str, counters: RejectCounters, signing_key: bytes | None = None,
                 sysid: int = COMPANION_SYSID, compid: int = COMPANION_COMPID,
                 max_datagrams_per_poll: int = 512) -> None:
        self.url = url
        try:
            self.conn = mavutil.mavlink_connection(url, source_system=sysid,
                                                   source_component=compid, input=False)
        except (ValueError, OSError) as exc:
            raise ValueError(f"cannot open MAVLink connection {url!r}: {exc}") from exc
        # Force MAVLink 2 regardless of the MAVLINK20 environment variable and import order.
        self.conn.mav = new_mavlink(self.conn, sysid, compid, signing_key)
        self.conn.WIRE_PROTOCOL_VERSION = "2.0"
        self.conn.first_byte = False
        self.mav = self.conn.mav
        self.signing = signing_key is not None
        self.decoder = Decoder(self.mav, counters)
        self.max_datagrams = max_datagrams_per_poll
        self._next_heartbeat = 0.0
        self.sent = {"HEARTBEAT": 0, "HIL_ACTUATOR_CONTROLS": 0, "STATUSTEXT": 0,
                     "HIL_ACTUATOR_CONTROLS_resent": 0}
        self.rx_not_from_plant = 0        # datagrams from another address, dropped unread
        self.rcvbuf_bytes = 0
        self._set_data: bytes | None = None    # the datagram that completed the last set
        self._answered: tuple[bytes, tuple] | None = None   # (that datagram, its command)
        self._fd = self.conn.fd
        # A plain udpout socket (the rig's case): read it directly; pymavlink's recv only
        # adds an errno check per call there.  Other link kinds keep pymavlink's recv.
        port = getattr(self.conn, "port", None)
        direct = (isinstance(self.conn, mavutil.mavudp) and not self.conn.udp_server
                  and not self.conn.broadcast and isinstance(port, socket.socket))
        self._recv = functools.partial(port.recv, _UDP_MAX) if direct else self.conn.recv
        self._from: tuple[str, int] | None = None     # the plant's address, when known
        if isinstance(port, socket.socket):
            self.rcvbuf_bytes = _wire.set_rcvbuf(port, RCVBUF_BYTES)
        # Sending likewise: mavudp.write is sendto to its destination with socket errors
        # ignored, after a per-call broadcast and host-name check that cannot apply to a
        # numeric udpout address; other links (and host names) keep pymavlink's write.
        self._write = self.conn.write
        dest = getattr(self.conn, "destination_addr", None)
        if direct and dest is not None and _is_ipv4(dest[0]):
            self._write = functools.partial(_send_ignoring_errors, port.sendto, tuple(dest))
            self._from = (dest[0], int(dest[1]))
        log.info("MAVLink endpoint %s (sysid %d, compid %d, MAVLink 2, signing %s)",
                 url, sysid, compid, "on" if self.signing else "off")

    # ------------------------------------------------------------------ receive
    def poll(self, timeout_s: float) -> list[Any]:
        """Wait up to ``timeout_s`` for data, then read every waiting datagram; decode them."""
        out: list[Any] = []
        feed = self.decoder.feed
        for data in self._receive(timeout_s):
            out.extend(feed(data))
        return out

    def poll_sets(self, timeout_s: float, assembler: Assembler) -> list[MeasurementSet]:
        """Wait up to ``timeout_s``, read every waiting datagram: the sets ``assembler``
        completes with them (:meth:`Decoder.feed_sets`)."""
        out: list[MeasurementSet] = []
        feed_sets = self.decoder.feed_sets
        for data in self._receive(timeout_s):
            answered = self._answered
            if answered is not None and data == answered[0]:
                # The plant sent this set again: our command for it was lost (or is late).
                self.send_actuator_controls(*answered[1], resend=True)
                continue
            sets = feed_sets(data, assembler)
            if sets:
                self._set_data = data
                out.extend(sets)
        return out

    def _receive(self, timeout_s: float) -> list[bytes]:
        """Wait up to ``timeout_s`` for data, then read every waiting datagram (bytes each)."""
        out: list[bytes] = []
        try:
            ready, _, _ = select.select([self._fd], [], [], max(timeout_s, 0.0))
        except (OSError, ValueError) as exc:
            log.error("select on the MAVLink socket failed: %s", exc)
            time.sleep(min(max(timeout_s, 0.0), 0.1))
            return out
        if not ready:
            return out
        recv = self._recv
        plant = self._from
        if plant is not None:
            return self._receive_from(plant)
        for _ in range(self.max_datagrams):
            try:
                data = recv()            # one datagram; empty when none is waiting
            except BlockingIOError:      # (the direct socket read says so by raising)
                break
            except OSError as exc:       # e.g. ECONNREFUSED after an ICMP error
                log.debug("recv failed: %s", exc)
                break
            if not data:
                break
            if type(data) is not bytes:  # pymavlink's recv may hand a bytearray or str
                data = (bytes(data) if isinstance(data, bytearray)
                        else data.encode("latin-1"))
            out.append(data)
        return out

    def _receive_from(self, plant: tuple[str, int]) -> list[bytes]:
        """:meth:`_receive` of a numeric udpout link: the plant's datagrams only."""
        out: list[bytes] = []
        recvfrom = self.conn.port.recvfrom
        for _ in range(self.max_datagrams):
            try:
                data, addr = recvfrom(_UDP_MAX)
            except BlockingIOError:
                break
            except OSError as exc:       # e.g. ECONNREFUSED after an ICMP error
                log.debug("recv failed: %s", exc)
                break
            if addr != plant:
                self.rx_not_from_plant += 1
                continue
            if data:
                out.append(data)
        return out

    # ------------------------------------------------------------------ send
    def heartbeat(self, now_s: float | None = None) -> bool:
        """Send a HEARTBEAT if one is due (1 Hz, monotonic time ``now_s``); True if sent."""
        now_s = time.monotonic() if now_s is None else now_s
        if now_s < self._next_heartbeat:
            return False
        self._next_heartbeat = now_s + HEARTBEAT_PERIOD_S
        self.mav.heartbeat_send(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                mavlink2.MAV_STATE_ACTIVE)
        self.sent["HEARTBEAT"] += 1
        return True

    def send_actuator_controls(self, t_us: int, motors: Sequence[float],
                               lockstep: bool, resend: bool = False) -> None:
        """HIL_ACTUATOR_CONTROLS answering sensor time ``t_us`` (us): controls[0..3] = motors.

        ``motors``: normalised motor thrusts (thrust / thrust_max_per_motor, [0, 1]) in
        :data:`design.vehicle.MOTOR_NAMES` order; the other 12 controls are 0.
        """
        mav = self.mav
        if resend:
            self.sent["HIL_ACTUATOR_CONTROLS_resent"] += 1
        elif self._set_data is not None:
            self._answered = (self._set_data, (t_us, (float(motors[0]), float(motors[1]),
                                                      float(motors[2]), float(motors[3])),
                                               lockstep))
            self._set_data = None
        flags = HIL_FLAG_LOCKSTEP if lockstep else 0
        if mav.signing.sign_outgoing or mav.send_callback is not None:
            controls = [float(motors[0]), float(motors[1]), float(motors[2]), float(motors[3]),
                        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
            mav.hil_actuator_controls_send(int(t_us), controls, 0, flags)
        else:
            # Unsigned: the same bytes as the pymavlink call above (tests/test_mavlink_wire
            # checks it), without building a message object; then what MAVLink.send does.
            controls = (float(motors[0]), float(motors[1]), float(motors[2]),
                        float(motors[3])) + _ZERO_CONTROLS
            buf = _wire.FRAME_HIL_ACTUATOR_CONTROLS.pack(
                mav.seq, mav.srcSystem, mav.srcComponent, (int(t_us), controls, 0, flags))
            self._write(buf)
            mav.seq = (mav.seq + 1) % 256
            mav.total_packets_sent += 1
            mav.total_bytes_sent += len(buf)
        if not resend:
            self.sent["HIL_ACTUATOR_CONTROLS"] += 1

    def send_statustext(self, severity: str, text: str) -> None:
        """STATUSTEXT with a :data:`SEVERITY` name; text cut to 50 characters."""
        self.mav.statustext_send(SEVERITY[severity], text[:STATUSTEXT_MAX].encode("utf-8"))
        self.sent["STATUSTEXT"] += 1

    def signing_counters(self) -> dict[str, int]:
        """pymavlink's own signing counters (good/bad signatures, rejected unsigned)."""
        s = self.mav.signing
        return {"goodsig": s.goodsig_count, "badsig": s.badsig_count,
                "unsigned_rejected": s.reject_count,
                # (not signing: the endpoint's own receive counter, carried with these
                # because companion_summary.json's "mavlink" section reports this dict)
                "rx_not_from_plant": self.rx_not_from_plant}

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass
