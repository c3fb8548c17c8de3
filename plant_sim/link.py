"""MAVLink 2 over UDP: the thin I/O shell around :class:`plant_sim.session.PlantSession`.

The plant is the vehicle (system 1, component 1, HEARTBEAT MAV_TYPE_QUADROTOR /
MAV_AUTOPILOT_GENERIC).  It listens (``udpin:127.0.0.1:14560`` by default, bound without
SO_REUSEADDR: a second plant on the port is an error) and pairs with one peer, the
companion (the pairing rule: :class:`MavlinkLink`); MAVProxy or any other client that sends
HEARTBEAT gets the ground-station stream and never flies the vehicle.  Each
tick it sends LOCAL_POSITION_NED, ATTITUDE, HIGHRES_IMU (those due), then SYSTEM_TIME
(time_unix_usec = 0, time_boot_ms = t_k) as the end-of-set marker, and a HEARTBEAT at
``rates.heartbeat`` (simulation time).  A tick's packets go out in one UDP datagram, as
PX4 bundles them (a receiver must parse every packet of a datagram, e.g. pymavlink's
``parse_buffer``; mavutil's ``recv_match`` does).  It takes HIL_ACTUATOR_CONTROLS (controls[0..3] =
normalised motor thrust, MOTOR_NAMES order); bad ones are dropped and counted.  Anything
else that arrives -- garbage bytes, bad CRC, unknown ids, unsigned packets when signing is
on -- is counted, never fatal.

Lockstep (:func:`run_lockstep`): set k is sent (set 0 to every candidate until one answers
it, :data:`RESEND_S` apart; later sets to the peer, again after :data:`RESEND_S` without an
answer), the plant waits for the peer's command with ``time_usec == t_k`` (timeout:
:class:`LockstepTimeoutError`), integrates [t_k, t_k+1) and sends set k+1.  Real time (:func:`run_realtime`): ticks follow
the wall clock (times ``speed``), the last command is held, and after
``command_loss_timeout_s`` without a valid command the plant's own failsafe flies
(:mod:`plant_sim.failsafe`, :class:`FailsafeConfig`): a closed-loop attitude and altitude
hold, then a controlled descent to the ground plane, then motors at their minimum once
landed; the next valid command ends it and is applied as it comes.

Signing (optional): the key file holds 32 raw bytes, or 64 hex digits, or a passphrase
(text, stripped) hashed with SHA-256 -- the same derivation as MAVProxy's
``signing setup <passphrase>``.  With a key, outgoing packets are signed and unsigned or
wrongly signed incoming packets are rejected and counted.  A lockstep set is resent as the
same bytes, so the sets are signed on a signing stream of their own (link id
:data:`SET_LINK_ID`) and everything else (the 1 Hz HEARTBEAT while a set waits, STATUSTEXT)
on :data:`SIDE_LINK_ID`: a receiver keeps one replay window per (link id, system,
component), and a fresher side packet on the sets' stream would make every later copy of
the waiting set a replay (a peer that first heard the plant's HEARTBEAT could then never
answer set 0).
"""

from __future__ import annotations

import logging
import math
import os
import select
import socket
import struct
import threading
import time
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

os.environ.setdefault("MAVLINK20", "1")  # before mavutil is imported: MAVLink 2 framing

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from shared import mavlink_wire as _wire
from shared.mavlink_signing import configure_signing, load_signing_key  # noqa: F401
from plant_sim.errors import CommandError, LockstepTimeoutError, PeerTimeoutError
from plant_sim.logs import TlogWriter
from plant_sim.physics import validate_command
from plant_sim.sensors import SensorSet
from plant_sim.session import (
    CMD_FAILSAFE_CUT,
    CMD_FAILSAFE_DESCEND,
    CMD_FAILSAFE_HOLD,
    CMD_FRESH,
    CMD_HELD,
    PlantSession,
)

if TYPE_CHECKING:
    from plant_sim.failsafe import Failsafe

log = logging.getLogger("plant_sim.link")

DEFAULT_MAVLINK: str = "udpin:127.0.0.1:14560"   # companion default: udpout:127.0.0.1:14560
PLANT_SYSID, PLANT_COMPID = 1, 1
FLAG_LOCKSTEP = 1  # HIL_ACTUATOR_CONTROLS.flags bit 0
_UDP_MAX = mavutil.UDP_MAX_PACKET_LEN   # what pymavlink's mavudp.recv reads at most
# HIL_ACTUATOR_CONTROLS in shared.mavlink_wire.scan's payload tuples (pymavlink's layout).
_HIL_ID = mavlink2.MAVLink_hil_actuator_controls_message.id
_HIL_FIELDS = _wire.wire_index(mavlink2.MAVLink_hil_actuator_controls_message)
_HIL_TIME, _HIL_CONTROLS = _HIL_FIELDS["time_usec"], _HIL_FIELDS["controls"]


#: Connection-string schemes the plant accepts (pymavlink would take anything else for a
#: serial device name).
SCHEMES = ("udpin:", "udpout:", "udp:", "udpbcast:", "tcp:", "tcpin:")


def check_device(device: str) -> str | None:
    """Why ``device`` is not a usable connection string (None if it is): ``scheme:host:port``."""
    if not device.startswith(SCHEMES):
        return f"{device!r}: must start with one of {', '.join(SCHEMES)}"
    rest = device.split(":", 1)[1]
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        return f"{device!r}: expected scheme:host:port, e.g. udpin:127.0.0.1:14560"
    return None


def ensure_mavlink2() -> None:
    """Make mavutil use the MAVLink 2 ``common`` dialect even if imported earlier without it."""
    os.environ["MAVLINK20"] = "1"
    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0" or mavutil.current_dialect != "common":
        mavutil.set_dialect("common")


#: Socket receive buffer asked for (:func:`shared.mavlink_wire.set_rcvbuf`, 8 MiB).
RCVBUF_BYTES = _wire.RCVBUF_BYTES
#: Lockstep: a set not answered within this (wall s) is sent again, the same bytes (a lost
#: set or a lost command then costs this, not the run).
RESEND_S = 0.1
#: MAVLink 2 signing link ids (module docstring): the sets' stream, and the rest's.
SET_LINK_ID = 0
SIDE_LINK_ID = 1
#: A paired peer silent (no valid command) for this long (wall s) loses the pairing: the
#: next peer that answers a set pairs (a restarted companion has a new address).
PEER_RELEASE_S = 1.0
#: Real time: a command must answer a set sent in the last REALTIME_WINDOW_S of sim time
#: (time_usec a tick stamp within the window) and be newer than the last accepted one.
REALTIME_WINDOW_S = 0.5
#: A ground station (an address that sent HEARTBEAT) not heard from for this long (wall s)
#: gets nothing more; at most MAX_CLIENTS of them are served.
CLIENT_TIMEOUT_S = 10.0
MAX_CLIENTS = 16
#: Datagrams read from the main socket per poll at most (bounded: a flood must not starve
#: the simulation; the paired peer's are handled first).
DRAIN_MAX = 4096
_MAGICS = (0xFD, 0xFE)   # first byte of a MAVLink 2 / 1 frame


class LinkOpenError(OSError):
    """A socket of the plant could not be opened: ``role`` ("main" or "gcs"), ``device``."""

    def __init__(self, role: str, device: str, reason: str) -> None:
        self.role, self.device, self.reason = role, device, reason
        super().__init__(f"{device}: {reason}")


@dataclass
class LinkStats:
    """Counters of one run (link_stats.json).  Rejected commands by reason:
    ``rx_commands_not_paired`` (not from the paired peer, or from a ground station),
    ``rx_commands_stale`` (time_usec answers no set: lockstep, not the tick waited for; real
    time, not a tick stamp within :data:`REALTIME_WINDOW_S`), ``rx_commands_invalid``
    (motor values), ``rx_commands_duplicate`` (real time: not newer than the last accepted)."""

    tx_packets: int = 0
    tx_errors: int = 0
    tx_resent_sets: int = 0      # lockstep sets sent again (no answer within RESEND_S)
    tx_forwarded: int = 0        # the peer's packets forwarded to ground stations
    rx_packets: int = 0
    rx_bad_data: int = 0
    rx_bad_signature: int = 0
    rx_unknown_id: int = 0
    rx_heartbeats: int = 0
    rx_commands_ok: int = 0
    rx_commands_invalid: int = 0
    rx_commands_stale: int = 0
    rx_commands_not_paired: int = 0
    rx_commands_duplicate: int = 0
    #: accepted commands with a motor value outside [0, 1] (only the airframes that ignore
    #: saturation accept them; on the others they are refused, rx_commands_invalid)
    rx_commands_out_of_range: int = 0
    rx_other: int = 0
    rx_socket_errors: int = 0
    failsafe_ticks: int = 0
    touchdowns: int = 0          # ground contacts begun (real time: plant_sim.failsafe)
    overruns: int = 0
    wait_s: float = 0.0          # wall time spent waiting for the peer's commands (lockstep)


def _bind_exclusive(conn: Any) -> None:
    """Re-bind a pymavlink udpin socket without SO_REUSEADDR: a second plant on the same
    port then fails with EADDRINUSE instead of silently sharing (and stealing) it."""
    addr = conn.port.getsockname()
    conn.port.close()
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(addr)
    except OSError:
        s.close()
        raise
    s.setblocking(False)
    mavutil.set_close_on_exec(s.fileno())
    conn.port = s
    conn.fd = s.fileno()


def parse_peer(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (numeric IPv4 host) of ``--peer``; ValueError says why not."""
    host, _, port = text.rpartition(":")
    try:
        socket.inet_aton(host)
        if host.count(".") != 3 or not port.isdigit() or not 0 < int(port) < 65536:
            raise OSError
    except OSError:
        raise ValueError(f"{text!r}: expected HOST:PORT with a numeric IPv4 host, "
                         f"e.g. 127.0.0.1:14600") from None
    return host, int(port)


class MavlinkLink:
    """The plant's MAVLink endpoints: the main link, an optional GCS output, the tlog.

    Parameters
    ----------
    device : pymavlink connection string of the main link (e.g. ``udpin:127.0.0.1:14560``).
    gcs : optional second output for a ground station (e.g. ``udpout:127.0.0.1:14550``).
    signing_key : 32-byte key, or None for no signing.
    tlog : where sent and received packets are logged, or None.
    sim_stamps : stamp the tlog with simulation time (lockstep) instead of wall time.
    gcs_rate_hz : sensor sets forwarded to the GCS output per simulated second (a ground
        station needs far less than the control rate); HEARTBEAT and STATUSTEXT always go.
    peer : the one address (host, port) allowed to pair (None: the first that answers).
    resend_s : lockstep re-send timeout (:data:`RESEND_S`).

    Pairing (udpin main link): an address that sends a HEARTBEAT is a *client*; a client
    whose HEARTBEAT is not MAV_TYPE_GCS is a *candidate*.  Until paired, sets go to the
    candidates (and to ``peer``); the first candidate (or ``peer``) whose
    HIL_ACTUATOR_CONTROLS answers a set sent becomes the paired peer.  Then sets go to the
    peer alone, commands from any other address are rejected (``rx_commands_not_paired``),
    and every other client (a GCS, MAVProxy) gets the ground-station stream: HEARTBEAT,
    every ``gcs_every``-th set, STATUSTEXT, and the peer's own packets (HEARTBEAT,
    STATUSTEXT: everything but its commands) forwarded as a router would.
    """

    def __init__(self, device: str, gcs: str | None = None, signing_key: bytes | None = None,
                 tlog: TlogWriter | None = None, sim_stamps: bool = True,
                 gcs_rate_hz: float = 50.0, peer: tuple[str, int] | None = None,
                 resend_s: float = RESEND_S) -> None:
        ensure_mavlink2()
        for d in (device, gcs):
            why = check_device(d) if d else None
            if why:
                raise ValueError(why)
        try:
            self.conn = mavutil.mavlink_connection(device, source_system=PLANT_SYSID,
                                                   source_component=PLANT_COMPID)
            if isinstance(self.conn, mavutil.mavudp) and self.conn.udp_server:
                _bind_exclusive(self.conn)
        except (OSError, ValueError) as exc:
            if getattr(self, "conn", None) is not None:
                self.conn.close()
            raise LinkOpenError("main", device, str(exc)) from exc
        self.mav = self.conn.mav
        self.mav.robust_parsing = True
        try:
            self.gcs = (mavutil.mavlink_connection(gcs, source_system=PLANT_SYSID,
                                                   source_component=PLANT_COMPID) if gcs else None)
            if (self.gcs is not None and isinstance(self.gcs, mavutil.mavudp)
                    and self.gcs.udp_server):
                _bind_exclusive(self.gcs)
        except (OSError, ValueError) as exc:
            self.conn.close()
            if getattr(self, "gcs", None) is not None:
                self.gcs.close()
            raise LinkOpenError("gcs", gcs, str(exc)) from exc
        if signing_key is not None:
            # Reject every unsigned packet (counted by pymavlink's reject_count), and check
            # the HMAC before the replay window (shared.mavlink_signing says why).
            configure_signing(self.conn.mav, signing_key, count_unsigned=True)
            if self.gcs is not None:
                configure_signing(self.gcs.mav, signing_key, count_unsigned=True)
        self.signing = signing_key is not None
        self.tlog = tlog
        self._tlog_pending: list[tuple[int, bytes]] = []   # (stamp us, packet) to log
        self.sim_stamps = sim_stamps
        self.stats = LinkStats()
        self.peer: tuple[int, int] | None = None     # (sysid, compid) of the peer HEARTBEAT
        self.stamp_us = 0                 # tlog stamp of received packets (sim time)
        self.gcs_rate_hz = gcs_rate_hz
        self._datagrams = device.startswith(("udp", "mcast"))
        self.t_first_tick: float | None = None   # monotonic time of tick 0 (for ticks/s)
        self._fd = self.conn.fd if self.conn.fd is not None else self.conn.port.fileno()
        # Pairing state (udpin main link only; another link kind has one peer by nature).
        self._server = isinstance(self.conn, mavutil.mavudp) and self.conn.udp_server
        self._sock: socket.socket | None = self.conn.port if self._server else None
        self.rcvbuf_bytes = _wire.set_rcvbuf(self._sock) if self._sock is not None else 0
        self.pinned_peer = peer
        self.peer_addr: tuple[str, int] | None = None
        self.resend_s = resend_s
        self.clients: dict[tuple[str, int], list] = {}   # addr -> [last seen, is GCS]
        self._next_expiry = 0.0
        self.last_cmd_wall = time.monotonic()
        self.last_set_t_us = -1           # time of the last set sent
        self._last_cmd_t_us = -1          # time_usec of the last accepted command
        self._window_us = int(REALTIME_WINDOW_S * 1e6)
        self.pairings = 0                 # times a peer was paired (1 in a clean run)
        self.rx_datagrams_not_peer = 0    # datagrams from any address but the peer's

    @property
    def paired(self) -> bool:
        return self.peer_addr is not None or not self._server

    def gcs_every(self, control_hz: int) -> int:
        """Ticks between two sensor sets forwarded to the GCS output."""
        return max(1, round(control_hz / self.gcs_rate_hz)) if self.gcs_rate_hz > 0 else 1 << 62

    def close(self) -> None:
        for c in (self.conn, self.gcs):
            if c is not None:
                try:
                    c.close()
                except OSError:
                    pass

    # ------------------------------------------------------------------ addresses
    def _candidates(self) -> list[tuple[str, int]]:
        """Where sets go while unpaired: the pinned peer, else every non-GCS client."""
        if self.pinned_peer is not None:
            return [self.pinned_peer]
        return [a for a, (_, is_gcs) in self.clients.items() if not is_gcs]

    def _ground(self) -> list[tuple[str, int]]:
        """Clients that get the ground-station stream (not the peer, not a candidate that
        already gets every set)."""
        now = time.monotonic()
        if now >= self._next_expiry:
            self._next_expiry = now + 1.0
            for a in [a for a, (t, _) in self.clients.items() if now - t > CLIENT_TIMEOUT_S]:
                del self.clients[a]
        if self.peer_addr is None:
            return [a for a, (_, is_gcs) in self.clients.items()
                    if is_gcs and a != self.pinned_peer]
        return [a for a in self.clients if a != self.peer_addr]

    def _client_seen(self, addr: tuple[str, int] | None, mav_type: int) -> None:
        if addr is None:
            return
        c = self.clients.get(addr)
        if c is not None:
            c[0] = time.monotonic()
        elif len(self.clients) < MAX_CLIENTS:
            self.clients[addr] = [time.monotonic(), mav_type == mavlink2.MAV_TYPE_GCS]
            log.info("client %s:%d (HEARTBEAT type %d)%s", addr[0], addr[1], mav_type,
                     " ground station" if mav_type == mavlink2.MAV_TYPE_GCS else "")

    def _sendto(self, addrs: Any, data: bytes) -> None:
        sock = self._sock
        for a in addrs:
            try:
                sock.sendto(data, a)
            except OSError:
                self.stats.tx_errors += 1

    def release_if_silent(self, now: float) -> None:
        """Drop the pairing of a peer without a valid command for :data:`PEER_RELEASE_S`."""
        if self.peer_addr is not None and now - self.last_cmd_wall > PEER_RELEASE_S:
            log.warning("paired peer %s:%d silent for %.1f s: pairing released",
                        *self.peer_addr, now - self.last_cmd_wall)
            self.peer_addr = None

    # ------------------------------------------------------------------ sending
    def _stamp(self, t_us: int) -> int:
        return t_us if self.sim_stamps else int(time.time() * 1e6)

    def _pack(self, msg: Any, t_us: int, link_id: int = SIDE_LINK_ID) -> bytes | None:
        """Pack (and sign, on signing stream ``link_id``) one message with the next sequence
        number; log it in the tlog."""
        mav = self.mav
        mav.signing.link_id = link_id
        try:
            buf = msg.pack(mav)
        except (OverflowError, ValueError, TypeError, struct.error) as exc:
            # e.g. a scale fault pushed a float past float32: drop the message, keep running.
            self.stats.tx_errors += 1
            log.debug("cannot pack %s: %s", msg.get_type(), exc)
            return None
        return self._sent(buf, t_us)

    def _sent(self, buf: bytes, t_us: int) -> bytes:
        """Book-keeping of a packed message: next sequence number, counter, tlog (queued:
        :meth:`_flush` writes it after the datagram is out, off the lockstep round trip)."""
        mav = self.mav
        mav.seq = (mav.seq + 1) % 256
        self.stats.tx_packets += 1
        if self.tlog is not None:
            self._tlog_pending.append((self._stamp(t_us), buf))
        return buf

    def _pack_fixed(self, frame: "FixedFrame", values: tuple, t_us: int) -> bytes | None:
        """:meth:`_pack` for an unsigned fixed-layout message given by its field values."""
        mav = self.mav
        try:
            buf = frame.pack(mav.seq, mav.srcSystem, mav.srcComponent, values)
        except (OverflowError, ValueError, TypeError, struct.error) as exc:
            self.stats.tx_errors += 1
            log.debug("cannot pack %s: %s", frame.name, exc)
            return None
        return self._sent(buf, t_us)

    def _flush(self, packets: list[bytes | None], msgs: list[Any], to_gcs: bool,
               to_peer: bool = True) -> bytes:
        """Send packed messages as one datagram (one syscall: far cheaper than one each)
        to the peer (or the candidates; not with ``to_peer`` False), and with ``to_gcs``
        to the ground stations; the datagram sent (for :meth:`resend`)."""
        data = b"".join(p for p in packets if p is not None)
        if data and to_peer:
            if not self._server:
                self.conn.write(data)
            elif self.peer_addr is not None:
                try:
                    self._sock.sendto(data, self.peer_addr)
                except OSError:
                    self.stats.tx_errors += 1
            else:
                self._sendto(self._candidates(), data)
        if data and to_gcs and self._server and self.clients:
            self._sendto(self._ground(), data)
        if self._tlog_pending:
            for stamp, buf in self._tlog_pending:
                self.tlog.write(stamp, buf)
            self._tlog_pending.clear()
        if not data:
            return data
        if to_gcs and self.gcs is not None:
            if self.signing:
                # The GCS link has its own sequence numbers and signature stream.
                gm = self.gcs.mav
                out = []
                for m in msgs:
                    try:
                        out.append(m.pack(gm))
                        gm.seq = (gm.seq + 1) % 256
                    except (OverflowError, ValueError, TypeError, struct.error):
                        pass
                self.gcs.write(b"".join(out))
            else:
                self.gcs.write(data)
        return data

    def resend(self, data: bytes) -> None:
        """Send a lockstep set again (the same bytes) to the peer, or the candidates."""
        if not data:
            return
        self.stats.tx_resent_sets += 1
        if self.peer_addr is not None:
            self.release_if_silent(time.monotonic())
        if not self._server:
            self.conn.write(data)
        else:
            self._sendto([self.peer_addr] if self.peer_addr is not None
                         else self._candidates(), data)

    def _forward(self, bufs: list[bytes]) -> None:
        """The peer's packets to the ground stations (the --gcs output, the clients)."""
        data = b"".join(bufs)
        self.stats.tx_forwarded += len(bufs)
        if self.gcs is not None:
            self.gcs.write(data)
        if self.clients:
            self._sendto(self._ground(), data)

    def _relay_statustext(self, m: Any) -> None:
        """The peer's STATUSTEXT again, from the plant itself (component 1), to the ground
        stations: MAVProxy's console prints only its target component's (the autopilot's)
        STATUSTEXT, so the forwarded copy alone (component 191) stays in its tlog."""
        text = m.text.encode() if isinstance(m.text, str) else bytes(m.text)
        msg = self.mav.statustext_encode(m.severity, text[:50])
        self._flush([self._pack(msg, self.stamp_us)], [msg], True, to_peer=False)

    def send(self, msgs: list[Any], t_us: int, to_gcs: bool = True) -> None:
        """Send messages (already encoded, not packed) in one datagram, stamped ``t_us``."""
        self._flush([self._pack(m, t_us) for m in msgs], msgs, to_gcs)

    def heartbeat_msg(self, state: int = mavlink2.MAV_STATE_ACTIVE) -> Any:
        """HEARTBEAT: quadrotor, generic autopilot, HIL enabled (armed while running)."""
        mode = mavlink2.MAV_MODE_FLAG_HIL_ENABLED
        if state in (mavlink2.MAV_STATE_ACTIVE, mavlink2.MAV_STATE_CRITICAL):
            mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        return self.mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR,
                                         mavlink2.MAV_AUTOPILOT_GENERIC, mode, 0, state)

    def send_heartbeat(self, t_us: int, state: int = mavlink2.MAV_STATE_ACTIVE) -> None:
        self.send([self.heartbeat_msg(state)], t_us)

    def send_statustext(self, t_us: int, severity: int, text: str) -> None:
        self.send([self.mav.statustext_encode(severity, text.encode()[:50])], t_us)

    def send_set(self, sset: SensorSet, heartbeat_state: int | None = None,
                 to_gcs: bool = True) -> bytes:
        """One tick in one datagram: [HEARTBEAT], the due sensor messages, SYSTEM_TIME marker.

        Unsigned, the sensor messages and the marker are packed by :class:`FixedFrame`
        (byte-identical to pymavlink's ``pack``, without building message objects);
        signed, pymavlink packs and signs them.  A set with a HEARTBEAT also goes to the
        ground stations (their own HEARTBEAT stream).  Returns the datagram.
        """
        self.last_set_t_us = sset.t_us
        if self.peer_addr is not None:
            self.release_if_silent(time.monotonic())
        to_gcs = to_gcs or heartbeat_state is not None
        if not self.mav.signing.sign_outgoing:
            t_us = sset.t_us
            pf = self._pack_fixed
            packets = []
            if heartbeat_state is not None:
                packets.append(self._pack(self.heartbeat_msg(heartbeat_state), t_us))
            packets.extend(pf(frame, values, t_us) for frame, values in set_frames(sset))
            return self._flush(packets, [], to_gcs)
        msgs = encode_set(self.mav, sset)
        if heartbeat_state is not None:
            msgs.insert(0, self.heartbeat_msg(heartbeat_state))
        return self._flush([self._pack(m, sset.t_us, SET_LINK_ID) for m in msgs], msgs,
                           to_gcs)

    # ------------------------------------------------------------------ receiving
    def poll(self, timeout_s: float) -> list[Any]:
        """Wait up to ``timeout_s`` for input; return the valid decoded messages (all counted).

        Each HIL_ACTUATOR_CONTROLS carries its sender's address as ``_quadfdi_addr``
        (for :meth:`accept_realtime`)."""
        return self._poll(timeout_s, False)

    def poll_command(self, timeout_s: float, session: PlantSession,
                     t_us: int) -> tuple[float, float, float, float] | None:
        """Lockstep: :meth:`poll`, then :meth:`accept` on each command in turn until one
        answers tick ``t_us``; that command, or None.

        The same counters, tlog records and peer as that sequence; the usual datagram (one
        unsigned, well-formed HIL_ACTUATOR_CONTROLS) is taken from its payload without
        building a message object.
        """
        accept = self.accept
        items = self._poll(timeout_s, True)
        for j, m in enumerate(items):
            f = _command_fields(m)
            if f is None:
                continue
            c = accept(f[0], f[1], f[2], session, t_us)
            if c is not None:
                if j + 1 < len(items):
                    self._count_foreign(items[j + 1:])
                return c
        return None

    def _count_foreign(self, items: list[Any]) -> None:
        """Commands read with the one taken but not looked at: those from another address
        than the peer's are still counted (not paired); the peer's extra ones are dropped
        uncounted, as before pairing existed."""
        peer = self.peer_addr
        for m in items:
            f = _command_fields(m)
            if f is not None and f[0] != peer:
                self.stats.rx_commands_not_paired += 1

    def accept_realtime(self, m: Any, session: PlantSession
                        ) -> tuple[float, float, float, float] | None:
        """Real time: the command of a message from :meth:`poll`, or None (counted)."""
        if m.get_type() != "HIL_ACTUATOR_CONTROLS":
            return None
        return self.accept(getattr(m, "_quadfdi_addr", None), m.time_usec, m.controls,
                           session, None)

    def accept(self, addr: tuple[str, int] | None, time_usec: int, controls: Any,
               session: PlantSession, t_us: int | None
               ) -> tuple[float, float, float, float] | None:
        """The pairing rule, then the time rule, then the values: the command, or None
        with the reason counted.

        From ``addr``: the paired peer's; unpaired, a candidate's (or the pinned peer's),
        which then becomes the peer.  Time: lockstep (``t_us`` given) ``time_usec ==
        t_us``; real time a tick stamp of a set sent within :data:`REALTIME_WINDOW_S`,
        newer than the last accepted command (else a duplicate).
        """
        stats = self.stats
        if self._server and addr != self.peer_addr:
            c = self.clients.get(addr)
            if self.peer_addr is not None or addr is None or (
                    addr != self.pinned_peer if self.pinned_peer is not None
                    else (c is None or c[1])):
                stats.rx_commands_not_paired += 1
                return None
        if t_us is None:
            last = self.last_set_t_us
            if not (last - self._window_us <= time_usec <= last
                    and time_usec % session.tick_us == 0):
                stats.rx_commands_stale += 1
                return None
        c = _check_command(time_usec, controls, session, stats, t_us)
        if c is None:
            return None
        if t_us is None and time_usec <= self._last_cmd_t_us:
            stats.rx_commands_duplicate += 1
            return None
        self._last_cmd_t_us = time_usec
        if self._server and self.peer_addr != addr:
            self.peer_addr = addr
            self.pairings += 1
            log.info("paired with %s:%d (its HIL_ACTUATOR_CONTROLS answered t = %.3f s)",
                     addr[0], addr[1], time_usec * 1e-6)
        self.last_cmd_wall = time.monotonic()
        stats.rx_commands_ok += 1
        _count_out_of_range(c, stats)
        return c

    def _poll(self, timeout_s: float, plain: bool) -> list[Any]:
        try:
            ready, _, _ = select.select([self._fd], [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            ready = [self._fd]
        out: list[Any] = []
        if self.gcs is not None:
            self._drain_gcs()
        if ready:
            self._drain(out, plain and not self.signing)
        return out

    def _drain_gcs(self) -> None:
        """The GCS link is output only: its input is read and discarded."""
        for _ in range(DRAIN_MAX):
            try:
                data = self.gcs.recv()
            except OSError:
                self.stats.rx_socket_errors += 1
                return
            if not data:
                return

    def _read(self) -> list[tuple[bytes, Any]]:
        """Every waiting datagram of the main link (at most :data:`DRAIN_MAX`) with its
        sender, the paired peer's first."""
        got: list[tuple[bytes, Any]] = []
        if self._server:
            recvfrom = self._sock.recvfrom
            for _ in range(DRAIN_MAX):
                try:
                    got.append(recvfrom(_UDP_MAX))
                except (BlockingIOError, ConnectionRefusedError):
                    break
                except OSError:
                    self.stats.rx_socket_errors += 1
                    break
            if len(got) > 1:
                peer = self.peer_addr
                got.sort(key=lambda d: d[1] != peer)     # stable: order kept within each
            return got
        recv = self.conn.recv
        for _ in range(DRAIN_MAX):
            try:
                data = recv()
            except OSError:
                self.stats.rx_socket_errors += 1
                break
            if not data:
                break
            got.append((data, None))
        return got

    def _drain(self, out: list[Any], plain: bool = False) -> None:
        """Read and decode every waiting datagram of the main link into ``out`` (a
        HIL_ACTUATOR_CONTROLS carries its sender's address as ``_quadfdi_addr``).

        ``plain``: a datagram of exactly one unsigned HIL_ACTUATOR_CONTROLS goes into
        ``out`` as ``(time_usec, controls[0..4], sender)`` instead of a message object (counted and
        logged the same).  A datagram that does not even start like a MAVLink frame is
        counted once as bad data, without parsing.
        """
        stats = self.stats
        mav = self.mav
        peer = self.peer_addr
        for data, addr in self._read():
            if not data:
                continue
            from_peer = addr == peer
            if self._server and not from_peer:
                self.rx_datagrams_not_peer += 1
            if data[0] not in _MAGICS:
                stats.rx_bad_data += 1     # not even the start of a frame: not parsed
                continue
            if plain and _wire.plain_ready(mav):
                frames = _wire.scan(data)
                if frames is not None and len(frames) == 1 and frames[0][0] == _HIL_ID:
                    _, _, _, fields, _, _, _, i, end, _ = frames[0]
                    _wire.commit(mav, len(data), 1)
                    stats.rx_packets += 1
                    if self.tlog is not None:
                        self.tlog.write(self._stamp(self.stamp_us), data[i:end])
                    out.append((fields[_HIL_TIME], fields[_HIL_CONTROLS:_HIL_CONTROLS + 4],
                                addr))
                    continue
            # Unsigned, a datagram of well-formed packets (the companion's command) is
            # decoded by the fast path into the very messages parse_buffer would give, with
            # the parser left as parse_buffer leaves it; anything else (None) goes to
            # pymavlink, which classifies it as before.
            try:
                msgs = None if self.signing else _wire.fast_parse(mav, data)
                if msgs is None:
                    msgs = mav.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - a corrupt packet must never stop the plant
                stats.rx_bad_data += 1
                self._reset_parser(mav)
                continue
            if self._datagrams and len(mav.buf) - mav.buf_index > 0:
                # A packet cut at the end of a UDP datagram cannot continue in the next one;
                # keeping the bytes would swallow the next (good) datagram.
                stats.rx_bad_data += 1
                self._reset_parser(mav)
            forward: list[bytes] | None = None
            for m in msgs:
                mtype = m.get_type()
                if mtype == "BAD_DATA":
                    if "signature" in str(getattr(m, "reason", "")).lower():
                        stats.rx_bad_signature += 1
                    else:
                        stats.rx_bad_data += 1
                    continue
                if mtype.startswith("UNKNOWN_"):
                    stats.rx_unknown_id += 1
                    continue
                stats.rx_packets += 1
                if self.tlog is not None:
                    self.tlog.write(self._stamp(self.stamp_us), m.get_msgbuf())
                if mtype == "HIL_ACTUATOR_CONTROLS":
                    m._quadfdi_addr = addr
                    out.append(m)
                    continue
                if from_peer and self._server:
                    # The companion's own packets reach the ground stations (a router).
                    if forward is None:
                        forward = []
                    forward.append(bytes(m.get_msgbuf()))
                if mtype == "HEARTBEAT":
                    src = (m.get_srcSystem(), m.get_srcComponent())
                    if src != (PLANT_SYSID, PLANT_COMPID):
                        stats.rx_heartbeats += 1
                        if self.peer is None:
                            log.info("peer HEARTBEAT from system %d component %d", *src)
                        self.peer = src
                        self._client_seen(addr, m.type)
                    continue
                stats.rx_other += 1
                out.append(m)
            if forward and (self.gcs is not None or len(self.clients) > 1):
                self._forward(forward)
                for m in msgs:
                    if m.get_type() == "STATUSTEXT" and from_peer:
                        self._relay_statustext(m)

    @staticmethod
    def _reset_parser(mav: Any) -> None:
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def wait_for_peer(self, timeout_s: float, stop: threading.Event) -> None:
        """Send HEARTBEAT at 1 Hz (wall clock) until a candidate peer's HEARTBEAT arrives
        (not a ground station's: MAV_TYPE_GCS; with ``peer``, that address's).

        ``timeout_s`` <= 0 waits forever (until ``stop``).  Raises PeerTimeoutError.
        """
        t0 = time.monotonic()
        next_hb = t0
        log.info("waiting for a peer HEARTBEAT on %s", self.conn.address)
        while not self._has_candidate() and not stop.is_set():
            now = time.monotonic()
            if timeout_s > 0 and now - t0 > timeout_s:
                raise PeerTimeoutError(f"no peer HEARTBEAT within {timeout_s} s on "
                                       f"{self.conn.address}")
            if now >= next_hb:
                self.send_heartbeat(0, mavlink2.MAV_STATE_STANDBY)
                next_hb += 1.0
            self.poll(min(0.1, max(0.0, next_hb - now)))

    def _has_candidate(self) -> bool:
        if not self._server:
            return self.peer is not None
        if self.pinned_peer is not None:
            return self.pinned_peer in self.clients
        return any(not is_gcs for _, is_gcs in self.clients.values())


def _command_fields(m: Any) -> tuple[Any, int, Any] | None:
    """(sender, time_usec, controls) of a command item of :meth:`MavlinkLink._poll` (a plain
    command's tuple or a HIL_ACTUATOR_CONTROLS message), None for anything else."""
    if type(m) is tuple:       # (time_usec, controls[0..4], sender) of a plain command
        return m[2], m[0], m[1]
    if m.get_type() == "HIL_ACTUATOR_CONTROLS":
        return m._quadfdi_addr, m.time_usec, m.controls
    return None


def _udp_server_recv(conn: Any) -> bytes | str:
    """``conn.recv()`` of a pymavlink udpin link (``mavutil.mavudp``, ``udp_server``): one
    datagram, or "" when none is waiting (EAGAIN) or on ECONNREFUSED, the sender recorded
    as a client (whom ``conn.write`` answers); other socket errors raise, as there."""
    try:
        data, addr = conn.port.recvfrom(_UDP_MAX)
    except (BlockingIOError, ConnectionRefusedError):
        return ""
    conn.clients.add(addr)
    conn.clients_last_alive[addr] = time.time()
    return data


# The unsigned packer and the sensor frames live in shared.mavlink_wire (shared with the
# companion); re-exported here because tools and tests import them from plant_sim.link.
FixedFrame = _wire.FixedFrame
FRAME_LOCAL_POSITION_NED = _wire.FRAME_LOCAL_POSITION_NED
FRAME_ATTITUDE = _wire.FRAME_ATTITUDE
FRAME_HIGHRES_IMU = _wire.FRAME_HIGHRES_IMU
FRAME_SYSTEM_TIME = _wire.FRAME_SYSTEM_TIME


def set_frames(sset: SensorSet) -> list[tuple[FixedFrame, tuple]]:
    """The unsigned wire form of one sensor set: (frame, field values) in wire order.

    LOCAL_POSITION_NED, ATTITUDE, HIGHRES_IMU (those in the set), then the SYSTEM_TIME
    marker (time_unix_usec 0, time_boot_ms = t_k): the same messages as :func:`encode_set`,
    for :meth:`FixedFrame.pack` (``MavlinkLink.send_set`` and ``tools.inprocess``).
    """
    frames = []
    if sset.local_position_ned is not None:
        frames.append((FRAME_LOCAL_POSITION_NED, sset.local_position_ned))
    if sset.attitude is not None:
        frames.append((FRAME_ATTITUDE, sset.attitude))
    if sset.highres_imu is not None:
        frames.append((FRAME_HIGHRES_IMU, sset.highres_imu))
    frames.append((FRAME_SYSTEM_TIME, (0, sset.t_us // 1000)))
    return frames


def encode_set(mav: Any, sset: SensorSet) -> list[Any]:
    """MAVLink messages of one sensor set, in wire order, ending with the SYSTEM_TIME marker.

    Pure (no I/O): ``mav`` is any pymavlink ``MAVLink`` object (only its encoders are used).
    """
    msgs = []
    if sset.local_position_ned is not None:
        msgs.append(mav.local_position_ned_encode(*sset.local_position_ned))
    if sset.attitude is not None:
        msgs.append(mav.attitude_encode(*sset.attitude))
    if sset.highres_imu is not None:
        msgs.append(mav.highres_imu_encode(*sset.highres_imu))
    msgs.append(mav.system_time_encode(0, sset.t_us // 1000))
    return msgs


def _valid_motors(controls: Any, session: PlantSession
                  ) -> tuple[float, float, float, float] | None:
    """The validated command of HIL_ACTUATOR_CONTROLS ``controls`` (first 4), or None."""
    try:
        return validate_command(list(controls[:4]), session.scenario.airframe)
    except (CommandError, TypeError, ValueError):
        return None


def _accept_command(m: Any, session: PlantSession, stats: Any,
                    t_us: int | None = None) -> tuple[float, float, float, float] | None:
    """The motor command of a received message, or None (counted: stale, invalid, ok).

    ``t_us``: in lockstep, the tick the command must answer; None in real time (any fresh
    command is taken, the last one held).
    """
    if m.get_type() != "HIL_ACTUATOR_CONTROLS":
        return None
    return _take_command(m.time_usec, m.controls, session, stats, t_us)


def _take_command(time_usec: int, controls: Any, session: PlantSession, stats: Any,
                  t_us: int | None) -> tuple[float, float, float, float] | None:
    """:func:`_accept_command` of a HIL_ACTUATOR_CONTROLS given by ``time_usec`` (us) and
    ``controls`` (its first 4: normalised motor thrusts)."""
    c = _check_command(time_usec, controls, session, stats, t_us)
    if c is not None:
        stats.rx_commands_ok += 1
        _count_out_of_range(c, stats)
    return c


def _count_out_of_range(c: tuple[float, float, float, float], stats: Any) -> None:
    """Count an accepted command with a motor setpoint outside [0, 1] (issue 16)."""
    if not (0.0 <= c[0] <= 1.0 and 0.0 <= c[1] <= 1.0 and 0.0 <= c[2] <= 1.0
            and 0.0 <= c[3] <= 1.0):
        stats.rx_commands_out_of_range += 1


def _check_command(time_usec: int, controls: Any, session: PlantSession, stats: Any,
                   t_us: int | None) -> tuple[float, float, float, float] | None:
    """The stamp (lockstep: ``time_usec == t_us``) and the values of a command: the
    validated command, or None with ``rx_commands_stale`` / ``rx_commands_invalid`` counted."""
    if t_us is not None and time_usec != t_us:
        stats.rx_commands_stale += 1
        return None
    c = _valid_motors(controls, session)
    if c is None:
        stats.rx_commands_invalid += 1
    return c


def run_lockstep(session: PlantSession, link: MavlinkLink, command_timeout_s: float,
                 peer_timeout_s: float, stop: threading.Event) -> None:
    """Lockstep loop (see module docstring).  Raises LockstepTimeoutError / PeerTimeoutError.

    Set 0 goes to the candidates (:class:`MavlinkLink`) and is sent again every
    ``link.resend_s`` until a candidate's command answers it (that one is paired;
    ``peer_timeout_s`` > 0 bounds the wait: PeerTimeoutError); every later set likewise to
    the peer until its command comes (``command_timeout_s``: LockstepTimeoutError).
    A HEARTBEAT goes to everyone once a second (wall) while a set waits.
    Returns normally at the end of the scenario or when ``stop`` is set.
    """
    hb_every = session.scenario.rates.period_ticks("heartbeat")
    gcs_every = link.gcs_every(session.scenario.rates.control)
    stats = link.stats
    recorder = session.recorder
    resend_s = link.resend_s
    t_start = time.monotonic()
    log.info("lockstep: set 0 to the first peer that answers it on %s", link.conn.address)
    while not session.done and not stop.is_set():
        k, t_us = session.k, session.t_us
        link.stamp_us = t_us
        data = link.send_set(session.tick(),
                             mavlink2.MAV_STATE_ACTIVE if k % hb_every == 0 else None,
                             k % gcs_every == 0)
        if recorder is not None:
            recorder.catch_up()    # truth rows now, while the companion computes
        now = time.monotonic()
        paired = link.paired
        if paired:
            deadline = now + command_timeout_s
        else:
            deadline = t_start + peer_timeout_s if peer_timeout_s > 0 else math.inf
        next_resend = now + resend_s
        next_hb = now + 1.0
        cmd = None
        while cmd is None:
            now = time.monotonic()
            if now >= deadline:
                if paired:
                    raise LockstepTimeoutError(k, t_us, command_timeout_s)
                raise PeerTimeoutError(f"no peer answered set 0 within {peer_timeout_s} s "
                                       f"on {link.conn.address}")
            if stop.is_set():
                return
            if now >= next_resend:
                link.resend(data)
                next_resend = now + resend_s
            if now >= next_hb:
                link.send_heartbeat(t_us, mavlink2.MAV_STATE_ACTIVE if link.peer_addr
                                    else mavlink2.MAV_STATE_STANDBY)
                next_hb = now + 1.0
            tw = time.monotonic()
            cmd = link.poll_command(max(0.0, min(deadline, next_resend, next_hb) - tw),
                                    session, t_us)
            stats.wait_s += time.monotonic() - tw
        if link.t_first_tick is None:
            link.t_first_tick = time.monotonic()
        session.apply(cmd, CMD_FRESH)


@dataclass(frozen=True)
class FailsafeConfig:
    """Real-time command-loss failsafe (:mod:`plant_sim.failsafe` flies it).

    After ``command_loss_timeout_s`` (wall clock) without a valid command: closed-loop
    attitude and altitude hold for ``hold_s``, then a descent at ``descend_rate_m_s``
    slowing to ``land_rate_m_s`` over the last ``slow_height_m`` above the ground, then the
    motors at their minimum from touchdown on (or after ``descend_s`` of descent, a last
    resort when there is no ground to land on).  Seconds, m, m/s.
    """

    command_loss_timeout_s: float = 0.5
    hold_s: float = 2.0
    descend_s: float = 60.0
    descend_rate_m_s: float = 0.7     # PX4's MPC_LAND_SPEED default
    land_rate_m_s: float = 0.3
    slow_height_m: float = 1.0

    def controller(self, session: PlantSession) -> Failsafe:
        """The failsafe controller of ``session``'s airframe and ground plane."""
        # Imported here, not with this module: numba loads with the plant's kernels, after
        # the socket is open (plant_sim.physics says why).
        from plant_sim.failsafe import Failsafe, failsafe_params
        p = session.plant
        return Failsafe(failsafe_params(session.scenario.airframe, self.hold_s, self.descend_s,
                                        self.descend_rate_m_s, self.land_rate_m_s,
                                        self.slow_height_m, p.ground_z_m))


#: cmd_source of each plant_sim.failsafe phase (PHASE_HOLD, PHASE_DESCEND, PHASE_LANDED).
_FS_SOURCE = (CMD_FAILSAFE_HOLD, CMD_FAILSAFE_DESCEND, CMD_FAILSAFE_CUT)


def failsafe_command(age_s: float, cfg: FailsafeConfig, fs: Failsafe, session: PlantSession
                     ) -> tuple[tuple[float, ...] | None, int]:
    """(command, cmd_source) for a command ``age_s`` old: None = keep the last command.

    Past the loss timeout, :meth:`Failsafe.step` on the plant's true state at this tick
    (hold / descend / landed -> ``cmd_source`` failsafe_hold / failsafe_descend /
    failsafe_cut).
    """
    if age_s <= cfg.command_loss_timeout_s:
        return None, CMD_HELD
    cmd, phase = fs.step_plant(session.plant, age_s - cfg.command_loss_timeout_s)
    return cmd, _FS_SOURCE[phase]


def run_realtime(session: PlantSession, link: MavlinkLink, speed: float, peer_timeout_s: float,
                 failsafe: FailsafeConfig, stop: threading.Event) -> None:
    """Real-time loop (see module docstring): the wall clock (x ``speed``) paces the ticks."""
    link.wait_for_peer(peer_timeout_s, stop)
    hb_every = session.scenario.rates.period_ticks("heartbeat")
    gcs_every = link.gcs_every(session.scenario.rates.control)
    period = session.tick_us * 1e-6 / speed
    fs = failsafe.controller(session)
    stats = link.stats
    t0 = link.t_first_tick = time.monotonic()
    last_cmd_wall = t0          # the initial hover command counts as the first one
    in_failsafe = False
    prev_source = CMD_HELD
    start_k = session.k
    while not session.done and not stop.is_set():
        k, t_us = session.k, session.t_us
        link.stamp_us = t_us
        hb = None
        if k % hb_every == 0:
            hb = mavlink2.MAV_STATE_CRITICAL if in_failsafe else mavlink2.MAV_STATE_ACTIVE
        link.send_set(session.tick(), hb, k % gcs_every == 0)
        deadline = t0 + (k + 1 - start_k) * period
        fresh: tuple[float, float, float, float] | None = None
        while True:
            now = time.monotonic()
            if now >= deadline:
                break
            for m in link.poll(deadline - now):
                c = link.accept_realtime(m, session)
                if c is not None:
                    fresh, last_cmd_wall = c, time.monotonic()
        if now - deadline > 0.1:
            # Far behind the wall clock (slow machine, debugger): re-anchor instead of
            # racing through ticks to catch up.
            stats.overruns += 1
            t0 = now - (k + 1 - start_k) * period
        if fresh is not None:
            if in_failsafe:
                log.warning("t = %.3f s: commands are back, failsafe ends", t_us * 1e-6)
                in_failsafe = False
                fs.end()
            session.apply(fresh, CMD_FRESH)
            continue
        cmd, source = failsafe_command(time.monotonic() - last_cmd_wall, failsafe, fs, session)
        if cmd is not None:
            if not in_failsafe:
                log.warning("t = %.3f s: no valid command for %.2f s, failsafe (attitude and "
                            "altitude hold, then descent to the ground at z = %.2f m, then "
                            "motors at minimum)", t_us * 1e-6,
                            failsafe.command_loss_timeout_s, session.plant.ground_z_m)
                in_failsafe = True
            stats.failsafe_ticks += 1
            if source == CMD_FAILSAFE_CUT and prev_source != CMD_FAILSAFE_CUT:
                log.warning("t = %.3f s: failsafe: %s, motors at minimum", t_us * 1e-6,
                            "landed" if session.plant.on_ground else "descent time over")
        prev_source = source
        session.apply(cmd, source)
        stats.touchdowns = session.plant.touchdowns


def stats_dict(link: MavlinkLink) -> dict[str, Any]:
    """Counters of the link, with the signing counters of pymavlink when signing is on,
    the pairing (peer address, pairings, clients, receive buffer) and ``rejected``: what
    was refused, by reason (commands: not_paired, stale_time, duplicate, invalid_values;
    packets: bad_signature, malformed (bad data: garbage, bad CRC, cut), unknown_id)."""
    d = asdict(link.stats)
    st = link.stats
    d["rejected"] = {"not_paired": st.rx_commands_not_paired,
                     "stale_time": st.rx_commands_stale,
                     "duplicate": st.rx_commands_duplicate,
                     "invalid_values": st.rx_commands_invalid,
                     "bad_signature": st.rx_bad_signature, "malformed": st.rx_bad_data,
                     "unknown_id": st.rx_unknown_id}
    d["paired_peer"] = f"{link.peer_addr[0]}:{link.peer_addr[1]}" if link.peer_addr else None
    d["pairings"] = link.pairings
    d["rx_datagrams_not_peer"] = link.rx_datagrams_not_peer
    d["clients"] = sorted(f"{a[0]}:{a[1]}" for a in link.clients)
    d["rcvbuf_bytes"] = link.rcvbuf_bytes
    if link.signing:
        s = link.mav.signing
        d.update({"signing_goodsig": s.goodsig_count, "signing_badsig": s.badsig_count,
                  "signing_rejected_unsigned": s.reject_count})
    return d
