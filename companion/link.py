"""The companion's MAVLink 2 endpoint: a thin socket shell around a pure decoder.

* :class:`Decoder` (pure, no sockets): bytes of one datagram -> decoded pymavlink messages.
  pymavlink's robust parser turns garbage, bad CRCs and rejected signatures into BAD_DATA
  records (which :class:`companion.assembly.Assembler` counts by reason); anything else the
  parser raises is caught and counted as ``parse_error``, so hostile bytes are never fatal.
* :class:`MavlinkEndpoint`: opens a pymavlink connection string (``udpout:127.0.0.1:14560``
  by default: the plant listens with ``udpin``), forces MAVLink 2 (a v2.0 ``common``
  MAVLink object is installed whatever the ``MAVLINK20`` environment says), reads raw
  datagrams itself (``select`` on the connection's socket, non-blocking) and sends
  HEARTBEAT (1 Hz, MAV_TYPE_ONBOARD_CONTROLLER), HIL_ACTUATOR_CONTROLS and STATUSTEXT as
  system 1, component 191 (MAV_COMP_ID_ONBOARD_COMPUTER).

Signing key file (the rule of :mod:`design.mavlink_signing`, shared with the plant): a
file of exactly 32 bytes is the raw key; otherwise its UTF-8 text, stripped, is either 64
hexadecimal digits (the key) or a passphrase whose SHA-256 digest is the key (what MAVProxy's
``signing setup <passphrase>`` does).  :func:`write_signing_key` writes the hex form (0600).  With
a key, outgoing packets are signed and incoming unsigned or wrongly signed packets are
dropped by the parser and counted (``unsigned`` / ``bad_signature``).
"""

from __future__ import annotations

import logging
import select
import struct
import time
from typing import Any, Final, Sequence

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from companion.assembly import RejectCounters
from design.errors import SigningKeyError  # noqa: F401  (re-exported: callers catch it here)
from design.mavlink_signing import (check_signature_first, configure_signing,  # noqa: F401
                                    load_signing_key, parse_signing_key,
                                    signing_timestamp_now, write_signing_key)

log = logging.getLogger(__name__)

COMPANION_SYSID: Final[int] = 1
COMPANION_COMPID: Final[int] = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
DEFAULT_URL: Final[str] = "udpout:127.0.0.1:14560"  # plant_sim listens udpin:...:14560
HEARTBEAT_PERIOD_S: Final[float] = 1.0
#: HIL_ACTUATOR_CONTROLS.flags bit 0: the plant runs in lockstep (INTERFACES.md).
HIL_FLAG_LOCKSTEP: Final[int] = 1
STATUSTEXT_MAX: Final[int] = 50  # characters in one STATUSTEXT (no chunking)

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
_V2_HEADER = struct.Struct("<BBBBBBBHB")
_CRC16 = struct.Struct("<H")
#: Messages the fast path decodes (all scalar fields; anything else goes to pymavlink).
FAST_DECODE: Final[tuple[str, ...]] = ("HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE",
                                       "HIGHRES_IMU", "SYSTEM_TIME")


def _fast_types() -> dict[int, tuple[Any, Any, bytes, tuple[int, ...] | None]]:
    out = {}
    for msgid, cls in mavlink2.mavlink_map.items():
        if cls.msgname not in FAST_DECODE:
            continue
        if any(cls.array_lengths) or "s" in cls.unpacker.format or "c" in cls.unpacker.format:
            raise ValueError(f"{cls.msgname}: arrays or strings, not for the fast decoder")
        order = tuple(cls.orders)
        out[msgid] = (cls, cls.unpacker, bytes((cls.crc_extra,)),
                      None if order == tuple(range(len(order))) else order)
    return out


_FAST_TYPES = _fast_types()


def fast_parse(mav: Any, data: bytes) -> list[Any] | None:
    """Decode a datagram of well-formed, unsigned MAVLink 2 packets of :data:`FAST_DECODE`.

    Returns the message objects exactly as ``mav.parse_buffer(data)`` would (same classes,
    fields, ``_msgbuf``/``_payload``/``_crc``/``_header``, same parser counters), or None --
    without touching ``mav`` -- as soon as anything is not the plain case (a signing key,
    leftover parser bytes, a callback, a bad prefix, incompat flags, a length that does not
    fit, an id outside :data:`FAST_DECODE`, a payload longer than the message, a bad CRC):
    the caller then hands the datagram to pymavlink, which classifies it as it always did.
    """
    if (mav.signing.secret_key is not None or mav.callback is not None
            or len(mav.buf) != mav.buf_index):
        return None
    n = len(data)
    i = 0
    found = []
    types = _FAST_TYPES
    x25crc = mavlink2.x25crc
    while i < n:
        if n - i < 12 or data[i] != 253 or data[i + 2] != 0:
            return None
        mlen = data[i + 1]
        end = i + 12 + mlen
        if end > n:
            return None
        msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        t = types.get(msgid)
        if t is None:
            return None
        cls, unpacker, extra, order = t
        csize = unpacker.size
        if mlen > csize:
            return None
        crc = data[end - 2] | (data[end - 1] << 8)
        if x25crc(data[i + 1:end - 2] + extra).crc != crc:
            return None
        found.append((i, end, mlen, msgid, crc))
        i = end
    out = []
    for i, end, mlen, msgid, crc in found:
        cls, unpacker, extra, order = types[msgid]
        payload = data[i + 10:end - 2]
        csize = unpacker.size
        if mlen < csize:
            payload += bytes(csize - mlen)
        v = unpacker.unpack(payload)
        m = cls(*v) if order is None else cls(*[v[j] for j in order])
        msgbuf = bytearray(data[i:end])
        m._signed = False
        m._msgbuf = msgbuf
        m._payload = msgbuf[6:-2]
        m._crc = crc
        m._header = mavlink2.MAVLink_header(msgid, 0, data[i + 3], mlen, data[i + 4],
                                            data[i + 5], data[i + 6])
        out.append(m)
    # What parse_buffer leaves behind after a datagram of whole v2 packets.
    mav.total_bytes_received += n
    mav.total_packets_received += len(out)
    mav.buf = bytearray()
    mav.buf_index = 0
    if out:
        mav.expected_length = mavlink2.HEADER_LEN_V2 + 2
    mav.have_prefix_error = False
    return out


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
        self.sent = {"HEARTBEAT": 0, "HIL_ACTUATOR_CONTROLS": 0, "STATUSTEXT": 0}
        self._fd = self.conn.fd
        log.info("MAVLink endpoint %s (sysid %d, compid %d, MAVLink 2, signing %s)",
                 url, sysid, compid, "on" if self.signing else "off")

    # ------------------------------------------------------------------ receive
    def poll(self, timeout_s: float) -> list[Any]:
        """Wait up to ``timeout_s`` for data, then read every waiting datagram; decode them."""
        out: list[Any] = []
        try:
            ready, _, _ = select.select([self._fd], [], [], max(timeout_s, 0.0))
        except (OSError, ValueError) as exc:
            log.error("select on the MAVLink socket failed: %s", exc)
            time.sleep(min(max(timeout_s, 0.0), 0.1))
            return out
        if not ready:
            return out
        for _ in range(self.max_datagrams):
            try:
                data = self.conn.recv()  # one datagram; "" when none is waiting
            except OSError as exc:
                log.debug("recv failed: %s", exc)
                break
            if not data:
                break
            out.extend(self.decoder.feed(bytes(data) if isinstance(data, (bytes, bytearray))
                                         else data.encode("latin-1")))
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
                               lockstep: bool) -> None:
        """HIL_ACTUATOR_CONTROLS answering sensor time ``t_us`` (us): controls[0..3] = motors.

        ``motors``: normalised motor thrusts (thrust / thrust_max_per_motor, [0, 1]) in
        :data:`design.vehicle.MOTOR_NAMES` order; the other 12 controls are 0.
        """
        controls = [float(motors[0]), float(motors[1]), float(motors[2]), float(motors[3]),
                    0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        self.mav.hil_actuator_controls_send(int(t_us), controls, 0,
                                            HIL_FLAG_LOCKSTEP if lockstep else 0)
        self.sent["HIL_ACTUATOR_CONTROLS"] += 1

    def send_statustext(self, severity: str, text: str) -> None:
        """STATUSTEXT with a :data:`SEVERITY` name; text cut to 50 characters."""
        self.mav.statustext_send(SEVERITY[severity], text[:STATUSTEXT_MAX].encode("utf-8"))
        self.sent["STATUSTEXT"] += 1

    def signing_counters(self) -> dict[str, int]:
        """pymavlink's own signing counters (good/bad signatures, rejected unsigned)."""
        s = self.mav.signing
        return {"goodsig": s.goodsig_count, "badsig": s.badsig_count,
                "unsigned_rejected": s.reject_count}

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass
