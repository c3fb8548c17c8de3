"""Measurement validation, NED/FRD -> ENU/FLU conversion and assembly of measurement sets.

Pure: no sockets, no clocks.  :class:`Assembler` takes decoded pymavlink messages (plant ->
companion: HIGHRES_IMU, LOCAL_POSITION_NED, ATTITUDE, the SYSTEM_TIME end-of-set marker,
HEARTBEAT, STATUSTEXT) and returns :class:`MeasurementSet` records: one per sensor time stamp,
the (14,) vector ``y`` in :data:`design.measurements.CHANNEL_NAMES` order (ENU/FLU, SI) and a
(14,) ``valid`` mask.  Rejected input is counted by reason in :class:`RejectCounters` and
never reaches a set.

Rules (the contract with the plant is ``notes/INTERFACES.md``):

* Sets are keyed by the sensor time in milliseconds (``time_boot_ms``, or
  ``HIGHRES_IMU.time_usec // 1000``).  A set is closed by its SYSTEM_TIME marker, or by a
  message with a later stamp.  A marker for a tick whose every message was rejected still
  closes an (all-invalid) set, because in lockstep the plant waits for an answer to each tick.
* A message is checked in this order: parse (BAD_DATA -> ``parse_error`` / ``bad_crc`` /
  ``unsigned`` / ``bad_signature``), MAVLink 1 framing (``mavlink1``), message id
  (``unknown_message``: not in the dialect; ``unexpected_message``: not consumed here),
  source (``wrong_sysid`` / ``wrong_compid``), time stamp (``duplicate``: same stamp as the
  last message of that type; ``backwards``: older than it; ``stale``: for a set already
  answered or older than the set being assembled; ``out_of_range``: a jump forward of more
  than ``max_forward_jump_s``), then each field (``non_finite``, ``out_of_range``).
* Fields are validated one by one on the wire values (before conversion, so a yaw outside
  [-pi, pi] is not hidden by wrapping): a bad field invalidates only the channel it feeds.
  HIGHRES_IMU fields whose ``fields_updated`` bit is clear are not fresh: their channels are
  left invalid for that set (counted in ``stats['not_updated']``, not as rejections).
* ``z_baro = pressure_alt - home_alt_m``.  ``home_alt_m`` comes from the scenario
  (``home_alt_m``, default 0 m, the plant's convention: pressure_alt is AMSL through the ISA
  atmosphere, home at ``home_alt_m``); ``home_alt_m=None`` zeroes the barometer at start
  instead: home = first valid pressure_alt - ``z_init_m``.
* ``psi_mag`` = :func:`design.conventions.heading_from_mag` of the FLU magnetometer vector,
  tilt-compensated with the ATTITUDE pitch/roll of the same set (or of the last valid
  ATTITUDE no older than ``attitude_max_age_s``; otherwise psi_mag is invalid).
* Invalid channels carry the last valid value (hold), never NaN, so a consumer that ignores
  the mask still gets finite numbers; before the first valid value they carry ``y_init``.
* A sensor (:func:`design.measurements.sensors`) with no valid channel for longer than
  ``sensor_timeout_s`` of sensor time is listed in ``MeasurementSet.invalid_sensors``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from operator import itemgetter
from typing import Any, Final

import numpy as np
from pymavlink.dialects.v20 import common as _dialect

from design.conventions import (DEFAULT_EARTH_FIELD_ENU_G, MS_PER_S, US_PER_S,
                                attitude_ned_to_enu, frd_to_flu, heading_from_mag, ned_to_enu,
                                rates_frd_to_flu)
from shared.mavlink_wire import Frame, wire_index
from design.measurements import CHANNEL_INDEX, CHANNELS, N_CHANNEL, sensors

# --------------------------------------------------------------------------- reasons
#: Every reason input is rejected for (the keys of :attr:`RejectCounters.by_reason`).
REJECT_REASONS: Final[tuple[str, ...]] = (
    "parse_error", "bad_crc", "unsigned", "bad_signature", "mavlink1", "unknown_message",
    "unexpected_message", "wrong_sysid", "wrong_compid", "non_finite", "out_of_range",
    "backwards", "duplicate", "stale",
)

#: Messages the assembler consumes (others known to the dialect are ``unexpected_message``).
SENSOR_MESSAGES: Final[tuple[str, ...]] = ("HIGHRES_IMU", "LOCAL_POSITION_NED", "ATTITUDE")
MARKER_MESSAGE: Final[str] = "SYSTEM_TIME"
_SET_MESSAGES: Final[frozenset[str]] = frozenset(SENSOR_MESSAGES + (MARKER_MESSAGE,))
INFO_MESSAGES: Final[tuple[str, ...]] = ("HEARTBEAT", "STATUSTEXT")

# HIGHRES_IMU.fields_updated bits (MAVLink HIGHRES_IMU_UPDATED_FLAGS).
_UPD_XGYRO, _UPD_YGYRO, _UPD_ZGYRO = 0x08, 0x10, 0x20
_UPD_MAG = 0x40 | 0x80 | 0x100
_UPD_PRESSURE_ALT = 0x800

_MAV_STATE_POWEROFF: Final[int] = 7   # MAVLink MAV_STATE_POWEROFF
_MAVLINK1_MAGIC: Final[int] = 0xFE
_MAVLINK2_MAGIC: Final[int] = 0xFD
_IFLAG_SIGNED: Final[int] = 0x01


@dataclass(frozen=True)
class FieldLimits:
    """Physical ranges of the wire fields (inclusive; MAVLink units as on the wire)."""

    position_m: float = 1.0e4            # |LOCAL_POSITION_NED.x/y/z|, m from home
    velocity_m_s: float = 100.0          # |vx/vy/vz|, m/s
    roll_rad: float = math.pi + 1e-6     # |ATTITUDE.roll|, rad (MAVLink range [-pi, pi])
    pitch_rad: float = math.pi / 2 + 1e-6  # |ATTITUDE.pitch|, rad
    yaw_rad: float = math.pi + 1e-6      # |ATTITUDE.yaw|, rad
    gyro_rad_s: float = 35.0             # |HIGHRES_IMU.x/y/zgyro|, rad/s (2000 deg/s parts)
    mag_gauss: float = 16.0              # |HIGHRES_IMU.x/y/zmag| per axis, gauss
    mag_min_norm_gauss: float = 0.02     # below this the field direction is meaningless
    pressure_alt_m: tuple[float, float] = (-1000.0, 20000.0)  # m AMSL


@dataclass(frozen=True)
class AssemblyConfig:
    """Tunables of :class:`Assembler` (times are sensor/simulation time)."""

    plant_sysid: int = 1
    plant_compid: int = 1
    home_alt_m: float | None = 0.0       # None: zero the barometer at start
    z_init_m: float = 0.0                # height (ENU z, m) assumed when zeroing the barometer
    earth_field_enu_g: tuple[float, float, float] = DEFAULT_EARTH_FIELD_ENU_G
    attitude_max_age_s: float = 0.05     # oldest ATTITUDE usable to tilt-compensate the mag
    sensor_timeout_s: float = 0.25       # no valid channel for this long -> sensor invalid
    max_forward_jump_s: float = 10.0     # larger jumps of the stamp are out_of_range
    respect_fields_updated: bool = True
    limits: FieldLimits = field(default_factory=FieldLimits)


class RejectCounters:
    """Rejected input, by reason (:data:`REJECT_REASONS`) and by ``MESSAGE.field:reason``."""

    def __init__(self) -> None:
        self.by_reason: dict[str, int] = {r: 0 for r in REJECT_REASONS}
        self.by_detail: dict[str, int] = {}

    def count(self, reason: str, detail: str | None = None) -> None:
        """Count one rejected item (a packet, a message or one field of it)."""
        self.by_reason[reason] = self.by_reason.get(reason, 0) + 1
        if detail is not None:
            key = f"{detail}:{reason}"
            self.by_detail[key] = self.by_detail.get(key, 0) + 1

    @property
    def total(self) -> int:
        return sum(self.by_reason.values())

    def as_dict(self) -> dict[str, int]:
        """Non-zero reasons only (what status payloads and summaries carry)."""
        return {k: v for k, v in self.by_reason.items() if v}


@dataclass
class MeasurementSet:
    """One measurement set: everything the plant sent for one sensor time stamp.

    ``y`` (14,) in CHANNEL_NAMES order, ENU/FLU, SI units (m, rad, m/s, rad/s), angles
    wrapped to [-pi, pi) (the caller unwraps them near its estimate); ``valid`` (14,) bool.
    """

    t_us: int                  # sensor time of the set, us (the answer's time_usec)
    t_s: float                 # the same in s
    key_ms: int                # set key (ms)
    y: np.ndarray
    valid: np.ndarray
    messages: tuple[str, ...]  # message types accepted into this set
    closed_by: str             # "marker" | "later" | "flush"
    invalid_sensors: tuple[str, ...] = ()


# --------------------------------------------------------------------------- helpers
def classify_bad_data(reason: str, data: bytes | bytearray) -> str:
    """Rejection reason of a pymavlink BAD_DATA record (its ``reason`` text and raw bytes)."""
    text = reason.lower()
    if "signature" in text:
        signed = (len(data) > 2 and data[0] == _MAVLINK2_MAGIC
                  and bool(data[2] & _IFLAG_SIGNED))
        return "bad_signature" if signed else "unsigned"
    if "crc" in text:
        return "bad_crc"
    return "parse_error"


def _bad(value: float, limit: float) -> str | None:
    """None if ``value`` is finite and within +-limit, else the rejection reason."""
    if not math.isfinite(value):
        return "non_finite"
    if abs(value) > limit:
        return "out_of_range"
    return None


_S_CHANNELS = {s: tuple(i for i, c in enumerate(CHANNELS) if c.sensor == s)
               for s in sensors()}
#: (sensor, getter of its channels' valid flags as a tuple): True in it <=> the sensor has a
#: valid channel (a one-channel sensor's getter repeats the channel to give a tuple too).
_S_FRESH: Final = tuple((s, itemgetter(*chans) if len(chans) > 1 else itemgetter(chans[0], chans[0]))
                        for s, chans in _S_CHANNELS.items())


def _axis_map(convert: Any) -> tuple[tuple[int, float], ...]:
    """(source index, sign) per output component of a 3-vector frame flip.

    Derived once from the :mod:`design.conventions` function itself (applied to the unit
    vectors), so conventions stays the only place that defines the flip while the hot loop
    does three scalar multiplications instead of building numpy arrays.
    """
    cols = [np.asarray(convert(np.eye(3)[j]), dtype=float) for j in range(3)]
    out = []
    for i in range(3):
        j = next(j for j in range(3) if abs(cols[j][i]) > 0.5)
        if sum(abs(cols[k][i]) > 1e-12 for k in range(3)) != 1 or abs(abs(cols[j][i]) - 1) > 1e-12:
            raise ValueError(f"{convert.__name__} is not a signed axis permutation")
        out.append((j, float(cols[j][i])))
    return tuple(out)


#: ENU component i = sign * NED component j (from design.conventions.ned_to_enu).
NED_TO_ENU_MAP: Final = _axis_map(ned_to_enu)
#: FLU component i = sign * FRD component j (from design.conventions.frd_to_flu).
FRD_TO_FLU_MAP: Final = _axis_map(frd_to_flu)
_IX, _IY, _IZ = CHANNEL_INDEX["x"], CHANNEL_INDEX["y"], CHANNEL_INDEX["z"]
_IPSI, _ITHETA, _IPHI = CHANNEL_INDEX["psi"], CHANNEL_INDEX["theta"], CHANNEL_INDEX["phi"]
_IU, _IV, _IW = CHANNEL_INDEX["u"], CHANNEL_INDEX["v"], CHANNEL_INDEX["w"]
_IP, _IQ, _IR = CHANNEL_INDEX["p"], CHANNEL_INDEX["q"], CHANNEL_INDEX["r"]
_IBARO, _IMAG = CHANNEL_INDEX["z_baro"], CHANNEL_INDEX["psi_mag"]
_ATT_CHANNELS: Final = (_IPSI, _ITHETA, _IPHI)     # from yaw, pitch, roll
_GYRO_CHANNELS: Final = (_IP, _IQ, _IR)            # from the FLU rates
#: LOCAL_POSITION_NED steps: (index into (x, y, z, vx, vy, vz), sign, channel, field name,
#: velocity?) -- positions then velocities, each in ENU component order.
_LPN_STEPS: Final = tuple(
    (j + 3 * block, sign, ch, names[j], block == 1)
    for block, (names, chans) in enumerate(((("x", "y", "z"), (_IX, _IY, _IZ)),
                                            (("vx", "vy", "vz"), (_IU, _IV, _IW))))
    for (j, sign), ch in zip(NED_TO_ENU_MAP, chans))

# --------------------------------------------------------------------------- plain datagrams
# Positions of the fields in the payload tuples of shared.mavlink_wire.scan (pymavlink's
# wire layout, through wire_index), for Assembler.ingest_plain.
_CLS_HB = _dialect.MAVLink_heartbeat_message
_CLS_LPN = _dialect.MAVLink_local_position_ned_message
_CLS_ATT = _dialect.MAVLink_attitude_message
_CLS_IMU = _dialect.MAVLink_highres_imu_message
_CLS_MARKER = _dialect.MAVLink_system_time_message
_W_HB, _W_LPN, _W_ATT, _W_IMU, _W_MARKER = (
    wire_index(c) for c in (_CLS_HB, _CLS_LPN, _CLS_ATT, _CLS_IMU, _CLS_MARKER))
_ID_HB, _ID_LPN, _ID_ATT, _ID_IMU, _ID_MARKER = (
    c.id for c in (_CLS_HB, _CLS_LPN, _CLS_ATT, _CLS_IMU, _CLS_MARKER))
#: sensor message id -> (type name, position of its stamp: time_usec for HIGHRES_IMU (us),
#: else time_boot_ms (ms)).
_PLAIN_SENSORS: Final[dict[int, tuple[str, int]]] = {
    _ID_LPN: (_CLS_LPN.msgname, _W_LPN["time_boot_ms"]),
    _ID_ATT: (_CLS_ATT.msgname, _W_ATT["time_boot_ms"]),
    _ID_IMU: (_CLS_IMU.msgname, _W_IMU["time_usec"]),
}
assert tuple(n for n, _ in _PLAIN_SENSORS.values()) == (
    "LOCAL_POSITION_NED", "ATTITUDE", "HIGHRES_IMU") and _CLS_MARKER.msgname == MARKER_MESSAGE
_HB_STATUS: Final = _W_HB["system_status"]
_MARKER_MS: Final = _W_MARKER["time_boot_ms"]
_GET_LPN: Final = itemgetter(*(_W_LPN[n] for n in ("x", "y", "z", "vx", "vy", "vz")))
_GET_ATT: Final = itemgetter(*(_W_ATT[n] for n in ("roll", "pitch", "yaw")))
_GET_GYRO: Final = itemgetter(*(_W_IMU[n] for n in ("xgyro", "ygyro", "zgyro")))
_GET_MAG: Final = itemgetter(*(_W_IMU[n] for n in ("xmag", "ymag", "zmag")))
_IMU_UPD, _IMU_ALT = _W_IMU["fields_updated"], _W_IMU["pressure_alt"]


class Assembler:
    """Validate messages and assemble measurement sets (see the module docstring)."""

    def __init__(self, config: AssemblyConfig | None = None,
                 counters: RejectCounters | None = None,
                 y_init: np.ndarray | None = None) -> None:
        self.cfg = config or AssemblyConfig()
        self.counters = counters if counters is not None else RejectCounters()
        self.stats: dict[str, int] = {"sets": 0, "empty_sets": 0, "heartbeats": 0,
                                      "statustext": 0, "not_updated": 0}
        self.accepted: dict[str, int] = {}
        self.plant_statustext: list[str] = []
        #: True after a plant HEARTBEAT with MAV_STATE_POWEROFF, until its next set.
        self.plant_finished = False
        self._home_alt_m = self.cfg.home_alt_m
        hold = (np.zeros(N_CHANNEL) if y_init is None
                else np.asarray(y_init, dtype=float).copy())
        if hold.shape != (N_CHANNEL,) or not np.all(np.isfinite(hold)):
            raise ValueError("y_init must be a finite (14,) vector")
        # Per-set working values as lists of Python floats/bools (element writes on numpy
        # arrays cost ~100 ns each); arrays are built once per emitted set.
        self._hold: list[float] = hold.tolist()
        self._y: list[float] = [0.0] * N_CHANNEL
        self._valid: list[bool] = [False] * N_CHANNEL
        self._plant_src = (self.cfg.plant_sysid, self.cfg.plant_compid)
        self._jump_ms = self.cfg.max_forward_jump_s * MS_PER_S
        self.reset_time_base()

    # ------------------------------------------------------------------ state
    def reset_time_base(self) -> None:
        """Forget stamps and the pending set (after a link loss: accept a restarted plant)."""
        self._last_t_us: dict[str, int] = {}
        self._last_emitted_ms: int | None = None
        self._pending_ms: int | None = None
        self._pending_t_us: int | None = None
        self._pending_msgs: list[str] = []
        self._pending_mag: tuple[float, float, float] | None = None
        self._pending_att_ok = False
        self._last_att: tuple[int, float, float] | None = None  # (t_us, theta, phi)
        self._sensor_last_s: dict[str, float | None] = {s: None for s in _S_CHANNELS}
        self._first_set_s: float | None = None
        self._valid = [False] * N_CHANNEL

    @property
    def home_alt_m(self) -> float | None:
        """Barometer home altitude (m AMSL) in use; None until zeroed (zero-at-start mode)."""
        return self._home_alt_m

    # ------------------------------------------------------------------ entry point
    def ingest(self, msg: Any) -> list[MeasurementSet]:
        """Take one decoded message; return the measurement sets it completes (0, 1 or 2)."""
        mtype = msg.get_type()
        if mtype in _SET_MESSAGES:
            # The per-tick case (a sensor message or the marker, MAVLink 2, from the plant)
            # without the chain of checks below; anything else takes the full path.
            header = getattr(msg, "_header", None)
            buf = getattr(msg, "_msgbuf", None)
            if (header is not None and (not buf or buf[0] != _MAVLINK1_MAGIC)
                    and header.srcSystem == self.cfg.plant_sysid
                    and header.srcComponent == self.cfg.plant_compid):
                return self._ingest_set_message(msg, mtype)
        return self._ingest_other(msg, mtype)

    def _ingest_other(self, msg: Any, mtype: str) -> list[MeasurementSet]:
        if mtype == "BAD_DATA":
            self.counters.count(classify_bad_data(str(getattr(msg, "reason", "")),
                                                  bytes(getattr(msg, "data", b""))))
            return []
        if mtype.startswith("UNKNOWN"):
            self.counters.count("unknown_message", mtype)
            return []
        buf = getattr(msg, "_msgbuf", None)
        if buf and buf[0] == _MAVLINK1_MAGIC:
            self.counters.count("mavlink1", mtype)
            return []
        if mtype not in SENSOR_MESSAGES and mtype != MARKER_MESSAGE and mtype not in INFO_MESSAGES:
            self.counters.count("unexpected_message", mtype)
            return []
        if msg.get_srcSystem() != self.cfg.plant_sysid:
            self.counters.count("wrong_sysid", mtype)
            return []
        if msg.get_srcComponent() != self.cfg.plant_compid:
            self.counters.count("wrong_compid", mtype)
            return []
        if mtype == "HEARTBEAT":
            self.stats["heartbeats"] += 1
            # MAV_STATE_POWEROFF: the plant's "run complete" (plant_sim/cli.py) -- its
            # silence from now on is the end of a run, not a lost link.
            self.plant_finished = int(getattr(msg, "system_status", -1)) == _MAV_STATE_POWEROFF
            return []
        if mtype == "STATUSTEXT":
            self.stats["statustext"] += 1
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(
                "utf-8", "replace")
            self.plant_statustext.append(text[:50])
            del self.plant_statustext[:-20]  # keep the last few only
            return []
        return self._ingest_set_message(msg, mtype)

    def _ingest_set_message(self, msg: Any, mtype: str) -> list[MeasurementSet]:
        """A sensor message or the marker from the plant (source and framing checked)."""
        t_us = int(msg.time_usec) if mtype == "HIGHRES_IMU" else int(msg.time_boot_ms) * 1000
        if not self._check_time(mtype, t_us):
            return []
        key = t_us // 1000
        out: list[MeasurementSet] = []
        if self._pending_ms is not None and key > self._pending_ms:
            out.append(self._emit("later"))
        if mtype == MARKER_MESSAGE:
            if self._pending_ms is None:
                self._open(key, t_us)
            self.accepted[mtype] = self.accepted.get(mtype, 0) + 1
            out.append(self._emit("marker"))
            return out
        if self._pending_ms is None:
            self._open(key, t_us)
        if mtype == "HIGHRES_IMU":
            self._pending_t_us = t_us  # the finest stamp of the tick: answer with it
            m = msg
            self._take_imu(m.fields_updated, (m.xgyro, m.ygyro, m.zgyro),
                           (m.xmag, m.ymag, m.zmag), m.pressure_alt)
        elif mtype == "LOCAL_POSITION_NED":
            m = msg
            self._take_local_position((m.x, m.y, m.z, m.vx, m.vy, m.vz))
        else:
            self._take_attitude(msg.roll, msg.pitch, msg.yaw, t_us)
        self._pending_msgs.append(mtype)
        self.accepted[mtype] = self.accepted.get(mtype, 0) + 1
        return out

    def flush(self) -> MeasurementSet | None:
        """Close the pending set without a marker (e.g. at shutdown); None if there is none."""
        return self._emit("flush") if self._pending_ms is not None else None

    def ingest_plain(self, frames: Sequence[Frame]) -> list[MeasurementSet] | None:
        """Take one datagram's packets (:func:`shared.mavlink_wire.scan`) when it is one set.

        The usual lockstep datagram -- [HEARTBEAT], then LOCAL_POSITION_NED, ATTITUDE,
        HIGHRES_IMU (each at most once, any order), then the SYSTEM_TIME marker, all from
        the plant, all with the marker's stamp key, no pending set, every stamp newer than
        the last of its type and within ``max_forward_jump_s`` -- is taken straight from the
        payload tuples: the same field validation, conversion, holds and counters as
        :meth:`ingest` of each decoded message in turn (the per-message ``_take_*`` and
        :meth:`_emit` are shared), without building message objects or re-checking each
        stamp.  Returns the one set it closes.  Anything else returns None *without
        changing any state*: the caller then decodes the datagram and calls :meth:`ingest`
        per message, which classifies it as always.  Packet framing, CRC, signing and
        MAVLink 1 are the caller's to have checked (``scan`` accepts only unsigned v2).
        """
        n = len(frames)
        if (n == 0 or self._pending_ms is not None or self._jump_ms < 0.0
                or frames[-1][0] != _ID_MARKER):
            return None
        src = self._plant_src
        marker = frames[-1]
        if (marker[1], marker[2]) != src:
            return None
        key = int(marker[3][_MARKER_MS])
        t_marker = key * 1000
        last_t = self._last_t_us
        last_em = self._last_emitted_ms
        # _check_time's rules for every message of the set at once: with no set pending
        # and one key, "stale" and "out_of_range" depend on the key only; "duplicate" and
        # "backwards" on each type's last stamp.  Any of them: the per-message path.
        if last_em is not None and (key <= last_em or (key - last_em) > self._jump_ms):
            return None
        lt = last_t.get(MARKER_MESSAGE)
        if lt is not None and t_marker <= lt:
            return None
        first = 0
        heartbeat = None
        if frames[0][0] == _ID_HB and n > 1:
            heartbeat = frames[0]
            if (heartbeat[1], heartbeat[2]) != src:
                return None
            first = 1
        taken: list[tuple[str, int, tuple]] = []
        seen = set()
        for k in range(first, n - 1):
            f = frames[k]
            kind = _PLAIN_SENSORS.get(f[0])
            if kind is None or f[0] in seen or (f[1], f[2]) != src:
                return None
            seen.add(f[0])
            mtype, stamp = kind
            t_us = int(f[3][stamp])
            if f[0] != _ID_IMU:
                t_us *= 1000
            if t_us // 1000 != key:
                return None
            lt = last_t.get(mtype)
            if lt is not None and t_us <= lt:
                return None
            taken.append((mtype, t_us, f[3]))
        # From here on the outcome is that of ingest() per message: no more fall-backs.
        if heartbeat is not None:
            self.stats["heartbeats"] += 1
            self.plant_finished = int(heartbeat[3][_HB_STATUS]) == _MAV_STATE_POWEROFF
        self._open(key, taken[0][1] if taken else t_marker)
        accepted = self.accepted
        for mtype, t_us, v in taken:
            last_t[mtype] = t_us
            if mtype == "HIGHRES_IMU":
                self._pending_t_us = t_us  # the finest stamp of the tick: answer with it
                self._take_imu(v[_IMU_UPD], _GET_GYRO(v), _GET_MAG(v), v[_IMU_ALT])
            elif mtype == "LOCAL_POSITION_NED":
                self._take_local_position(_GET_LPN(v))
            else:
                roll, pitch, yaw = _GET_ATT(v)
                self._take_attitude(roll, pitch, yaw, t_us)
            self._pending_msgs.append(mtype)
            accepted[mtype] = accepted.get(mtype, 0) + 1
        last_t[MARKER_MESSAGE] = t_marker
        accepted[MARKER_MESSAGE] = accepted.get(MARKER_MESSAGE, 0) + 1
        return [self._emit("marker")]

    # ------------------------------------------------------------------ time stamps
    def _check_time(self, mtype: str, t_us: int) -> bool:
        last = self._last_t_us.get(mtype)
        key = t_us // 1000
        reason = None
        if last is not None and t_us == last:
            reason = "duplicate"
        elif last is not None and t_us < last:
            reason = "backwards"
        elif ((self._last_emitted_ms is not None and key <= self._last_emitted_ms)
              or (self._pending_ms is not None and key < self._pending_ms)):
            reason = "stale"
        else:
            ref_ms = self._pending_ms if self._pending_ms is not None else self._last_emitted_ms
            if ref_ms is not None and (key - ref_ms) > self.cfg.max_forward_jump_s * MS_PER_S:
                reason = "out_of_range"
        if reason is not None:
            self.counters.count(reason, f"{mtype}.time")
            return False
        self._last_t_us[mtype] = t_us
        return True

    def _open(self, key_ms: int, t_us: int) -> None:
        self._pending_ms = key_ms
        self._pending_t_us = t_us
        self._pending_msgs = []
        self._pending_mag = None
        self._pending_att_ok = False
        self._valid = [False] * N_CHANNEL

    # ------------------------------------------------------------------ fields
    def _field_ok(self, mtype: str, name: str, value: float, limit: float) -> bool:
        reason = _bad(value, limit)
        if reason is None:
            return True
        self.counters.count(reason, f"{mtype}.{name}")
        return False

    def _store3(self, ok0: bool, ok1: bool, ok2: bool, chans: tuple[int, int, int],
                v0: float, v1: float, v2: float) -> None:
        """Channels ``chans`` of the set take v0, v1, v2 (and turn valid) where ok."""
        y, valid = self._y, self._valid
        c0, c1, c2 = chans
        if ok0:
            y[c0] = v0
            valid[c0] = True
        if ok1:
            y[c1] = v1
            valid[c1] = True
        if ok2:
            y[c2] = v2
            valid[c2] = True

    def _take_local_position(self, vals: Sequence[Any]) -> None:
        """LOCAL_POSITION_NED ``vals`` = (x, y, z, vx, vy, vz): NED, m and m/s."""
        lim = self.cfg.limits
        mt = "LOCAL_POSITION_NED"
        y, valid, field_ok = self._y, self._valid, self._field_ok
        lp, lv = lim.position_m, lim.velocity_m_s
        # ENU component k comes from one NED field (conventions' flip, NED_TO_ENU_MAP): a
        # bad field invalidates only the channel it feeds.  Positions first, each triple in
        # ENU order (the order rejections are counted in).
        for j, sign, ch, name, is_vel in _LPN_STEPS:
            v = float(vals[j])
            limit = lv if is_vel else lp
            # v - v == 0 <=> finite; anything else takes _field_ok's counting path.
            if (v - v == 0.0 and abs(v) <= limit) or field_ok(mt, name, v, limit):
                y[ch] = sign * v
                valid[ch] = True

    def _take_attitude(self, roll: float, pitch: float, yaw: float, t_us: int) -> None:
        """ATTITUDE roll, pitch, yaw (rad, NED/FRD Euler angles) of stamp ``t_us`` (us)."""
        lim = self.cfg.limits
        mt = "ATTITUDE"
        roll, pitch, yaw = float(roll), float(pitch), float(yaw)
        # Fast accept (finite and in range), else _field_ok counts the reason.
        lr, lp, ly = lim.roll_rad, lim.pitch_rad, lim.yaw_rad
        ok_r = ((roll - roll == 0.0 and abs(roll) <= lr)
                or self._field_ok(mt, "roll", roll, lr))
        ok_p = ((pitch - pitch == 0.0 and abs(pitch) <= lp)
                or self._field_ok(mt, "pitch", pitch, lp))
        ok_y = ((yaw - yaw == 0.0 and abs(yaw) <= ly)
                or self._field_ok(mt, "yaw", yaw, ly))
        psi, theta, phi = attitude_ned_to_enu(roll if ok_r else 0.0, pitch if ok_p else 0.0,
                                              yaw if ok_y else 0.0)
        # roll is phi, pitch is theta, yaw is psi (by name); conventions owns the signs.
        self._store3(ok_y, ok_p, ok_r, _ATT_CHANNELS, psi, theta, phi)
        if ok_r and ok_p:
            self._pending_att_ok = True
            self._last_att = (t_us, theta, phi)

    def _take_imu(self, fields_updated: int, gyro: Sequence[Any], mag: Sequence[Any],
                  pressure_alt: Any) -> None:
        """HIGHRES_IMU: ``gyro`` (x, y, z) rad/s FRD, ``mag`` (x, y, z) gauss FRD,
        ``pressure_alt`` m AMSL; ``fields_updated`` says which are fresh."""
        lim = self.cfg.limits
        mt = "HIGHRES_IMU"
        field_ok, y, valid = self._field_ok, self._y, self._valid
        upd = int(fields_updated) if self.cfg.respect_fields_updated else 0xFFFF
        # gyro -> p, q, r
        gx, gy, gz = float(gyro[0]), float(gyro[1]), float(gyro[2])
        fx, fy, fz = bool(upd & _UPD_XGYRO), bool(upd & _UPD_YGYRO), bool(upd & _UPD_ZGYRO)
        lg = lim.gyro_rad_s
        ok_x = fx and ((gx - gx == 0.0 and abs(gx) <= lg) or field_ok(mt, "xgyro", gx, lg))
        ok_y = fy and ((gy - gy == 0.0 and abs(gy) <= lg) or field_ok(mt, "ygyro", gy, lg))
        ok_z = fz and ((gz - gz == 0.0 and abs(gz) <= lg) or field_ok(mt, "zgyro", gz, lg))
        self.stats["not_updated"] += 3 - (fx + fy + fz)
        self._store3(ok_x, ok_y, ok_z, _GYRO_CHANNELS,
                     *rates_frd_to_flu(gx if ok_x else 0.0, gy if ok_y else 0.0,
                                       gz if ok_z else 0.0))
        # magnetometer -> psi_mag (computed at emit, needs the attitude of the set)
        if (upd & _UPD_MAG) == _UPD_MAG:
            m = (float(mag[0]), float(mag[1]), float(mag[2]))
            lm = lim.mag_gauss
            # every axis is checked (and counted), not only up to the first bad one
            ok0 = (m[0] - m[0] == 0.0 and abs(m[0]) <= lm) or field_ok(mt, "xmag", m[0], lm)
            ok1 = (m[1] - m[1] == 0.0 and abs(m[1]) <= lm) or field_ok(mt, "ymag", m[1], lm)
            ok2 = (m[2] - m[2] == 0.0 and abs(m[2]) <= lm) or field_ok(mt, "zmag", m[2], lm)
            if ok0 and ok1 and ok2:
                (j0, s0), (j1, s1), (j2, s2) = FRD_TO_FLU_MAP
                if math.sqrt(m[0] ** 2 + m[1] ** 2 + m[2] ** 2) < lim.mag_min_norm_gauss:
                    self.counters.count("out_of_range", f"{mt}.mag_norm")
                else:
                    self._pending_mag = (s0 * m[j0], s1 * m[j1], s2 * m[j2])
        else:
            self.stats["not_updated"] += 1
        # barometer -> z_baro
        if upd & _UPD_PRESSURE_ALT:
            alt = float(pressure_alt)
            lo, hi = lim.pressure_alt_m
            if not math.isfinite(alt):
                self.counters.count("non_finite", f"{mt}.pressure_alt")
            elif not lo <= alt <= hi:
                self.counters.count("out_of_range", f"{mt}.pressure_alt")
            else:
                if self._home_alt_m is None:
                    self._home_alt_m = alt - self.cfg.z_init_m
                y[_IBARO] = alt - self._home_alt_m
                valid[_IBARO] = True
        else:
            self.stats["not_updated"] += 1

    # ------------------------------------------------------------------ emit
    def _emit(self, closed_by: str) -> MeasurementSet:
        assert self._pending_ms is not None and self._pending_t_us is not None
        t_us = self._pending_t_us
        t_s = t_us / US_PER_S
        if self._pending_mag is not None:
            att = None
            if self._pending_att_ok and self._last_att is not None:
                att = self._last_att
            elif (self._last_att is not None
                  and (t_us - self._last_att[0]) <= self.cfg.attitude_max_age_s * US_PER_S):
                att = self._last_att
            if att is not None:
                self._y[_IMAG] = heading_from_mag(self._pending_mag, att[1], att[2],
                                                  self.cfg.earth_field_enu_g)
                self._valid[_IMAG] = True
        vl = self._valid
        hold = self._hold = [y if v else h for y, v, h in zip(self._y, vl, self._hold)]
        if self._first_set_s is None:
            self._first_set_s = t_s
        first = self._first_set_s
        invalid: list[str] = []
        last_s = self._sensor_last_s
        timeout = self.cfg.sensor_timeout_s
        if False not in vl:
            # Every channel valid (the usual set): every sensor is fresh, and invalid only
            # if the timeout is negative -- the loop below, without its per-sensor work.
            for s in last_s:
                last_s[s] = t_s
            if timeout < 0.0:
                invalid = list(last_s)
        else:
            for s, fresh in _S_FRESH:
                if True in fresh(vl):
                    last_s[s] = t_s
                last = last_s[s]
                if t_s - (last if last is not None else first) > timeout:
                    invalid.append(s)
        # positional, in field order: t_us, t_s, key_ms, y, valid, messages, closed_by,
        # invalid_sensors (keywords cost about a microsecond per set)
        ms = MeasurementSet(t_us, t_s, self._pending_ms, np.array(hold),
                            np.array(vl, dtype=bool), tuple(self._pending_msgs), closed_by,
                            tuple(invalid))
        self.stats["sets"] += 1
        self.plant_finished = False
        if not any(vl):
            self.stats["empty_sets"] += 1
        self._last_emitted_ms = self._pending_ms
        self._pending_ms = None
        self._pending_t_us = None
        self._pending_msgs = []
        self._pending_mag = None
        self._pending_att_ok = False
        self._valid = [False] * N_CHANNEL
        return ms
