"""Measurement assembly, compiled (numba): the one implementation of every assembly rule.

Wire messages (plant -> companion) in, measurement sets out: one set per sensor time stamp,
``y`` (14,) in :data:`design.measurements.CHANNEL_NAMES` order (ENU/FLU, SI: m, rad, m/s,
rad/s) and a ``valid`` (14,) mask, the invalid-sensor bit mask and the set's stamp.  Every
entry point runs the same per-message kernel (:func:`_ingest_message`):

* :func:`ingest_records` -- messages already decoded (``shared.mavlink_wire.scan`` tuples or
  pymavlink objects, flattened by :class:`companion.assembly.Assembler`): the companion's
  live path (``python -m companion``) and every test.
* :func:`assemble_step` -- one plant tick from the packed plant record
  (:mod:`shared.records`), with the wire emulated: float fields rounded to float32, and a
  message that ``struct`` could not pack dropped (a finite value past float32, a stamp < 0
  or past uint32 ms, fields_updated past uint16), as the plant drops it.  NaN and +-inf
  pack.  The in-process engine's path (``tools.loop_kernel``).
* :func:`flush` (close the pending set), :func:`reset_time_base` (after a link loss).

Rules (the contract with the plant is ``notes/INTERFACES.md``), applied in this order to
each message; the first that fails rejects the message and is counted by reason
(:data:`REJECT_REASONS`) and where (:data:`WHERE`, ``<where>:<reason>``):

==== ======================================================= =============================
step rule                                                    reason (where)
==== ======================================================= =============================
0    the parser: framing, CRC, signing (pymavlink; counted   parse_error, bad_crc,
     by ``Assembler`` / ``Decoder`` before this kernel)      unsigned, bad_signature
1    message id known to the dialect                         unknown_message (unknown)
2    MAVLink 2 framing                                       mavlink1 (<MESSAGE>)
3    a message this assembly consumes: the sensor messages   unexpected_message (other)
     LOCAL_POSITION_NED, ATTITUDE, HIGHRES_IMU, the
     SYSTEM_TIME end-of-set marker, HEARTBEAT, STATUSTEXT
4    source: the plant's sysid, then its compid              wrong_sysid, wrong_compid
5    stamp (sensor messages and the marker; us: HIGHRES_IMU  (<MESSAGE>.time)
     ``time_usec``, else ``time_boot_ms * 1000``; key = the
     stamp in ms): within [0, uint32 ms]                     out_of_range
     not the last accepted stamp of its type                 duplicate
     not older than it                                       backwards
     key not of a set already emitted, nor older than the    stale
     pending set's
     key at most ``max_forward_jump_s`` past the pending     out_of_range
     (else the last emitted) set's
6    fields, one by one on the wire values (before any       (<MESSAGE>.<field>)
     conversion: a yaw outside [-pi, pi] is not hidden by
     wrapping); a bad field invalidates only the channel it
     feeds: finite                                           non_finite
     |value| <= its :class:`FieldLimits` limit               out_of_range
     (pressure_alt within [lo, hi]; the mag vector, all      out_of_range
     three axes valid, of norm >= mag_min_norm_gauss)        (HIGHRES_IMU.mag_norm)
==== ======================================================= =============================

Then, for an accepted message:

* HIGHRES_IMU fields whose ``fields_updated`` bit is clear are not fresh: their channels
  stay invalid for that set (counted in ``not_updated``, not as rejections), unless
  ``respect_fields_updated`` is off.
* Sets are keyed by the stamp in ms.  A set is opened by its first accepted message and
  closed (emitted) by its SYSTEM_TIME marker (closed_by "marker"), by a message with a later
  key ("later") or by :func:`flush` ("flush").  A marker for a tick whose every message was
  rejected still closes an (all-invalid) set: in lockstep the plant waits for an answer to
  each tick.  The set's stamp is the HIGHRES_IMU ``time_usec`` if one was accepted into
  it (the finest stamp of the tick), else the stamp of its first message.
* Conversions (the signs and permutations come from :mod:`design.conventions`, read into
  the field table at build time): NED -> ENU ``(x, y, z) = (e, n, -d)`` for position and
  velocity; ``phi = roll``, ``theta = -pitch``, ``psi = wrap(pi/2 - yaw)``; FRD -> FLU
  ``(p, q, r) = (p, -q, -r)`` for the rates and the magnetometer.
* ``z_baro = pressure_alt - home`` (m).  ``home = home_alt_m`` (the scenario's, m AMSL), or,
  with ``home_alt_m=None``, the first valid pressure_alt minus ``z_init_m`` (zeroing the
  barometer at start).
* ``psi_mag`` (rad) = ``wrap(beta - atan2(l_y, l_x))`` with the FLU field ``m`` levelled by
  the set's attitude, ``l_x = cos(theta) m_x + sin(theta) (sin(phi) m_y + cos(phi) m_z)``,
  ``l_y = cos(phi) m_y - sin(phi) m_z``, ``beta = atan2(E_n, E_e)`` of the earth field (ENU)
  (:func:`design.conventions.heading_from_mag`).  The attitude is that of the same set, or
  the last valid one (roll and pitch valid) no older than ``attitude_max_age_s``; else
  psi_mag is invalid.
* Invalid channels carry their last valid value (hold), never NaN; before the first valid
  value they carry ``y_init``.
* A sensor (:func:`design.measurements.sensors`) with no valid channel for longer than
  ``sensor_timeout_s`` of sensor time (since its last valid channel, else since the first
  set) is invalid: bit i of the set's mask <=> ``SENSORS[i]``.
* A HEARTBEAT from the plant with MAV_STATE_POWEROFF marks the run finished (its silence
  from now on is the end of a run, not a lost link) until the next set.

Counters (``counts``, :data:`COUNTS`): every message that reaches the kernel is received,
then accepted (by type) or rejected at steps 1-5, so ``received == sum(accepted) +
rejected_messages`` always; field rejections (step 6) do not reject the message.

Everything owned elsewhere (channel indices, frame flips, field limits, record and payload
layout, fields_updated bits) is read into the :class:`AssemblyMemory` arrays by
:func:`assembly_memory` at build time, so the compiled code freezes no constant of another
module (numba's cache would not notice if one changed); the positions inside those arrays
are this module's layout (the ``_CI_*``, ``_CF_*``, ``_S_*``, ``_F_*``, ``_ROW_*``, ``_T_*``
names).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Final, NamedTuple

import numpy as np
from numba import njit
from pymavlink.dialects.v20 import common as mavlink2

from design.conventions import (DEFAULT_EARTH_FIELD_ENU_G, MS_PER_S, US_PER_S,
                                attitude_ned_to_enu, frd_to_flu, ned_to_enu, rates_frd_to_flu)
from design.measurements import CHANNEL_INDEX, CHANNELS, N_CHANNEL, sensors
from shared.channels import MESSAGES
from shared.mavlink_wire import wire_index
from shared.records import (N_REC, REC_ATT, REC_IMU, REC_LPN, Attitude, HighresImu,
                            LocalPositionNed)

# --------------------------------------------------------------------------- tables
#: Every reason input is rejected for (module docstring, the table's third column).
REJECT_REASONS: Final[tuple[str, ...]] = (
    "parse_error", "bad_crc", "unsigned", "bad_signature", "mavlink1", "unknown_message",
    "unexpected_message", "wrong_sysid", "wrong_compid", "non_finite", "out_of_range",
    "backwards", "duplicate", "stale",
)
(_R_PARSE, _R_CRC, _R_UNSIGNED, _R_BADSIG, _R_MAVLINK1, _R_UNKNOWN, _R_UNEXPECTED, _R_SYSID,
 _R_COMPID, _R_NON_FINITE, _R_OUT_OF_RANGE, _R_BACKWARDS, _R_DUPLICATE, _R_STALE) = range(14)
N_REASON: Final[int] = len(REJECT_REASONS)

#: Message kinds (the kernel's numbering): the three sensor messages (in the plant's wire
#: order), the marker, the two informational messages, then any other message of the
#: dialect and a message id the dialect does not know.
KINDS: Final[tuple[str, ...]] = ("LOCAL_POSITION_NED", "ATTITUDE", "HIGHRES_IMU",
                                 "SYSTEM_TIME", "HEARTBEAT", "STATUSTEXT", "other", "unknown")
K_LPN, K_ATT, K_IMU, K_MARKER, K_HEARTBEAT, K_STATUSTEXT, K_OTHER, K_UNKNOWN = range(8)
_N_SET_KIND = 4            # kinds that belong to a set (sensor messages and the marker)
_N_VALUE_KIND = 5          # kinds whose payload values the kernel reads (+ HEARTBEAT)
_N_KIND = len(KINDS)
_KIND_CLASSES: Final = (mavlink2.MAVLink_local_position_ned_message,
                        mavlink2.MAVLink_attitude_message, mavlink2.MAVLink_highres_imu_message,
                        mavlink2.MAVLink_system_time_message, mavlink2.MAVLink_heartbeat_message,
                        mavlink2.MAVLink_statustext_message)
_KIND_OF_ID: Final[dict[int, int]] = {
    **{mid: K_OTHER for mid in mavlink2.mavlink_map},
    **{c.id: k for k, c in enumerate(_KIND_CLASSES)}}
assert tuple(c.msgname for c in _KIND_CLASSES) == KINDS[:K_OTHER]

#: Where a rejection happened (rows of ``RejectCounters.detail``): each kind (message-level
#: steps 1-4), each set kind's stamp (step 5), each validated field (step 6, _ROW_* order),
#: the mag norm, and the decoder's two parser outcomes.
_FIELD_NAMES: Final = (
    ("LOCAL_POSITION_NED", "y"), ("LOCAL_POSITION_NED", "x"), ("LOCAL_POSITION_NED", "z"),
    ("LOCAL_POSITION_NED", "vy"), ("LOCAL_POSITION_NED", "vx"), ("LOCAL_POSITION_NED", "vz"),
    ("ATTITUDE", "roll"), ("ATTITUDE", "pitch"), ("ATTITUDE", "yaw"),
    ("HIGHRES_IMU", "xgyro"), ("HIGHRES_IMU", "ygyro"), ("HIGHRES_IMU", "zgyro"),
    ("HIGHRES_IMU", "xmag"), ("HIGHRES_IMU", "ymag"), ("HIGHRES_IMU", "zmag"),
    ("HIGHRES_IMU", "pressure_alt"))
WHERE: Final[tuple[str, ...]] = (
    KINDS + tuple(f"{k}.time" for k in KINDS[:_N_SET_KIND])
    + tuple(f"{m}.{f}" for m, f in _FIELD_NAMES)
    + ("HIGHRES_IMU.mag_norm", "parser_exception", "truncated"))
_W_MSG, _W_TIME, _W_FIELD = 0, _N_KIND, _N_KIND + _N_SET_KIND
_W_MAG_NORM = _W_FIELD + len(_FIELD_NAMES)
W_PARSER_EXCEPTION, W_TRUNCATED = _W_MAG_NORM + 1, _W_MAG_NORM + 2
N_WHERE: Final[int] = len(WHERE)
#: The first rows of WHERE, message-level (steps 1-5: the message is rejected).
N_MESSAGE_WHERE: Final[int] = _W_FIELD

#: Slots of ``AssemblyMemory.counts``: messages received, accepted by kind (the first six
#: kinds), rejected at steps 1-5; sets emitted, sets with no valid channel; HIGHRES_IMU
#: field groups that were not fresh (gyro axes, the mag group, pressure_alt).
COUNTS: Final[tuple[str, ...]] = (("received",) + tuple(f"accepted.{k}" for k in KINDS[:K_OTHER])
                                  + ("rejected_messages", "sets", "empty_sets", "not_updated"))
_N_RECEIVED, _N_ACCEPTED = 0, 1
_N_REJECTED, _N_SETS, _N_EMPTY, _N_NOT_UPDATED = 7, 8, 9, 10

#: How a set was closed (``out_i[:, O_CLOSED]``).
CLOSED_BY: Final[tuple[str, ...]] = ("marker", "later", "flush")
_C_MARKER, _C_LATER, _C_FLUSH = 0, 1, 2
#: Columns of the set outputs ``out_i``: stamp (us), key (ms), invalid-sensor mask, bits of
#: the message kinds accepted into the set, closed_by code.
O_T_US, O_KEY_MS, O_MASK, O_MSGS, O_CLOSED = range(5)
N_OUT: Final[int] = 5
#: Columns of a flattened message (:func:`ingest_records`): kind, sysid, compid, MAVLink
#: version, then (value kinds only) the payload values in wire order.
R_KIND, R_SYSID, R_COMPID, R_VERSION = range(4)
N_RHEAD: Final[int] = 4

#: Sensors of the invalid-sensor bit mask: bit i <=> ``SENSORS[i]`` is invalid.
SENSORS: tuple[str, ...] = sensors()

# HIGHRES_IMU.fields_updated bits (MAVLink HIGHRES_IMU_UPDATED_FLAGS).
_UPD_XGYRO, _UPD_YGYRO, _UPD_ZGYRO = 0x08, 0x10, 0x20
_UPD_MAG = 0x40 | 0x80 | 0x100
_UPD_PRESSURE_ALT = 0x800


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
    """Tunables of the assembly (times are sensor/simulation time)."""

    plant_sysid: int = 1
    plant_compid: int = 1
    home_alt_m: float | None = 0.0       # m AMSL; None: zero the barometer at start
    z_init_m: float = 0.0                # height (ENU z, m) assumed when zeroing the barometer
    earth_field_enu_g: tuple[float, float, float] = DEFAULT_EARTH_FIELD_ENU_G
    attitude_max_age_s: float = 0.05     # oldest ATTITUDE usable to tilt-compensate the mag
    sensor_timeout_s: float = 0.25       # no valid channel for this long -> sensor invalid
    max_forward_jump_s: float = 10.0     # larger jumps of the stamp are out_of_range
    respect_fields_updated: bool = True
    limits: FieldLimits = field(default_factory=FieldLimits)


def message_kind(msgid: int) -> int:
    """Kind (:data:`KINDS`) of a MAVLink 2 ``common`` message id."""
    return _KIND_OF_ID.get(msgid, K_UNKNOWN)


def payload_fields(kind: int) -> tuple[str, ...]:
    """Payload field names, wire order, of a value kind (what :func:`ingest_records` reads);
    () for the other kinds."""
    return tuple(_KIND_CLASSES[kind].ordered_fieldnames) if kind < _N_VALUE_KIND else ()


def axis_map(convert: Any) -> tuple[tuple[int, float], ...]:
    """(source index, sign) per output component of a 3-vector frame flip.

    Derived from the :mod:`design.conventions` function itself (applied to the unit
    vectors), so conventions stays the only place that defines the flip.
    """
    cols = [np.asarray(convert(np.eye(3)[j]), dtype=float) for j in range(3)]
    out = []
    for i in range(3):
        j = next(j for j in range(3) if abs(cols[j][i]) > 0.5)
        if sum(abs(cols[k][i]) > 1e-12 for k in range(3)) != 1 or abs(abs(cols[j][i]) - 1) > 1e-12:
            raise ValueError(f"{convert.__name__} is not a signed axis permutation")
        out.append((j, float(cols[j][i])))
    return tuple(out)


# --------------------------------------------------------------------------- layout
_MSG_RECORDS = (LocalPositionNed, Attitude, HighresImu)
_MSG_REC_START = (REC_LPN, REC_ATT, REC_IMU)
_WIRE = tuple(wire_index(c) for c in _KIND_CLASSES[:_N_VALUE_KIND])
_N_VAL_MAX = max(len(payload_fields(k)) for k in range(_N_VALUE_KIND))

# Rows of the field tables (itab, ftab): one per validated wire field (_FIELD_NAMES order).
_ROW_LPN = 0        # ENU output order: x, y, z, u, v, w (from NED_TO_ENU's source fields)
_ROW_ATT = 6        # roll, pitch, yaw
_ROW_GYRO = 9       # xgyro, ygyro, zgyro (FRD order)
_ROW_MAG = 12       # xmag, ymag, zmag (FRD order)
_ROW_BARO = 15      # pressure_alt
_N_ROW = 16
# Columns of itab (int64) and ftab (float64).
_T_POS, _T_CH, _T_SRC, _T_BIT = 0, 1, 2, 3
_T_LIM, _T_SIGN = 0, 1

# icfg: int64 configuration.
(_CI_US_PER_MS, _CI_MS_MAX, _CI_T_US_MAX, _CI_UPD_MAX, _CI_UPD_ALL, _CI_RESPECT_UPD,
 _CI_UPD_MAG, _CI_CH_MAG, _CI_N_SENSOR, _CI_SYSID, _CI_COMPID, _CI_POWEROFF,
 _CI_HB_STATUS, _CI_IMU_UPD) = range(14)
# ... then per kind: payload length (value kinds; 0 for the others), stamp position (set
# kinds); per sensor message: its slice of rec (start, length), its slot in ``due``, first
# row and number of rows of its plain fields.
_CI_NVAL = 14
_CI_TPOS = _CI_NVAL + _N_KIND
_CI_REC_START = _CI_TPOS + _N_SET_KIND
_CI_REC_LEN, _CI_DUE_SLOT, _CI_ROW0, _CI_NROW = (_CI_REC_START + 3 * i for i in range(1, 5))
# ... then (offset, length) of each part (_P_*) inside icfg, state or fstate.
_CI_PARTS = _CI_REC_START + 15
# Parts: per-channel and per-sensor vectors kept inside the few memory arrays (one array
# fewer is about 0.3 us less per call from Python: numba unboxes each array of the tuple).
(_P_CHAN_SENSOR, _P_PACK_POS,                 # in icfg: sensor of each channel (SENSORS
                                              # index), payload position of each rec entry
 _P_COUNTS, _P_OK, _P_VALID, _P_SEEN,         # in state: COUNTS, per-row field result of
                                              # the current message, validity of the pending
                                              # set, a channel of the sensor ever valid
 _P_HOLD, _P_Y, _P_LAST_S, _P_WIRE) = range(10)   # in fstate: last valid value of each
                                              # channel, values of the pending set, sensor
                                              # time of each sensor's last valid channel,
                                              # one message's payload (assemble_step)
_N_CI = _CI_PARTS + 2 * 10

# fcfg: float64 configuration.
(_CF_US_PER_S, _CF_Z_INIT, _CF_BETA, _CF_ATT_MAX_AGE_US, _CF_TIMEOUT_S, _CF_JUMP_MS,
 _CF_MAG_MIN_NORM, _CF_ALT_LO, _CF_ALT_HI) = range(9)
_N_CF = 9

# state: int64 run state (-1: none yet; every accepted stamp is >= 0).
(_S_PENDING_MS, _S_PENDING_T_US, _S_LAST_EMITTED_MS, _S_HAS_MAG, _S_ATT_OK, _S_LAST_ATT_T_US,
 _S_HOME_SET, _S_HAS_FIRST, _S_FINISHED, _S_PENDING_MSGS, _S_LAST_T_US) = range(11)
_N_S = _S_LAST_T_US + _N_SET_KIND              # _S_LAST_T_US: one per set kind

# fstate: float64 run state.
_F_ATT_THETA, _F_ATT_PHI, _F_MAG, _F_HOME, _F_FIRST_S = 0, 1, 2, 5, 6   # _F_MAG: 3 entries
_N_F = 7


class AssemblyMemory(NamedTuple):
    """Configuration and state of the kernels (numpy arrays only, C-contiguous).

    Build with :func:`assembly_memory`; one memory per run (it is mutated in place).
    ``set_t_us[0]`` is the stamp (us) of the last set emitted, -1 before the first.
    """

    icfg: np.ndarray          # int64 (_N_CI,): indices, bits, integer ranges, payload layout
    fcfg: np.ndarray          # float64 (_N_CF,): tunables (s, us, m, gauss, rad)
    # Field table, one row per validated wire field (_ROW_*).  itab (_N_ROW, 4) int64:
    # position in the message's payload, output channel (-1: none), row whose wire value
    # feeds this row's output, fields_updated bits needed (0: always fresh).  ftab
    # (_N_ROW, 2) float64: |value| limit (wire units; unused for the baro row), sign
    # (output = sign * value).
    itab: np.ndarray
    ftab: np.ndarray
    state: np.ndarray         # int64: time base, flags (_S_*), then parts (_P_*)
    fstate: np.ndarray        # float64: last attitude, pending mag, home, first set (_F_*),
                              #   then parts (_P_*)
    detail: np.ndarray        # int64 (N_WHERE, N_REASON): rejections by where and reason
    # Output rows (rows >= 2: a tick emits at most two sets; ingest_records takes at most
    # rows - 1 messages): y (rows, N_CHANNEL), valid (rows, N_CHANNEL), out_i (rows, N_OUT)
    # (see ingest_records), per message status (rows - 1,).
    out_y: np.ndarray
    out_valid: np.ndarray
    out_i: np.ndarray
    status: np.ndarray
    set_t_us: np.ndarray      # int64 (1,): t_us of the last emitted set (output)


def _rec_index(kind: int, name: str) -> int:
    """Index in the packed record of float field ``name`` of sensor message ``kind``."""
    return _MSG_REC_START[kind] + _MSG_RECORDS[kind]._fields[1:].index(name)


def _uint_max(cls: Any, name: str) -> int:
    """Largest value of an unsigned integer MAVLink field (``struct`` refuses more)."""
    ftype = cls.fieldtypes[cls.fieldnames.index(name)]
    bits = {"uint8_t": 8, "uint16_t": 16, "uint32_t": 32, "uint64_t": 64}[ftype]
    return (1 << bits) - 1


def _float_fields(cls: Any) -> list[str]:
    """The float32 fields of a MAVLink message, in ``fieldnames`` order."""
    return [n for n, t in zip(cls.fieldnames, cls.fieldtypes) if t == "float"]


def _check_record_layout() -> None:
    """Each record slice must be its message's float fields, in order."""
    for kind, rec_t in enumerate(_MSG_RECORDS):
        floats = _float_fields(_KIND_CLASSES[kind])
        if list(rec_t._fields[1:1 + len(floats)]) != floats:
            raise ValueError(f"{rec_t.__name__} float fields differ from {KINDS[kind]}")
    if _MSG_REC_START[K_IMU] + len(_float_fields(_KIND_CLASSES[K_IMU])) != N_REC:
        raise ValueError("shared.records N_REC does not match the record types")


_check_record_layout()


def _fill_tables(config: AssemblyConfig, itab: np.ndarray, ftab: np.ndarray) -> None:
    """The field table (one row per validated wire field; see AssemblyMemory)."""
    lim = config.limits
    ch = CHANNEL_INDEX
    itab[:, _T_CH] = -1
    itab[:, _T_SRC] = np.arange(_N_ROW)
    ftab[:, _T_SIGN] = 1.0
    pos, out, src, bit = (itab[:, c] for c in (_T_POS, _T_CH, _T_SRC, _T_BIT))
    limit, sign = ftab[:, _T_LIM], ftab[:, _T_SIGN]     # (views: written through)
    # LOCAL_POSITION_NED: row = ENU output component, its NED wire field from conventions'
    # flip (ENU component i = sign * NED component j).
    w = _WIRE[K_LPN]
    for base, names, outs, lim_v in ((_ROW_LPN, ("x", "y", "z"), ("x", "y", "z"), lim.position_m),
                                     (_ROW_LPN + 3, ("vx", "vy", "vz"), ("u", "v", "w"),
                                      lim.velocity_m_s)):
        for k, (j, s) in enumerate(axis_map(ned_to_enu)):
            r = base + k
            assert _FIELD_NAMES[r] == ("LOCAL_POSITION_NED", names[j])
            pos[r], limit[r], out[r], sign[r] = w[names[j]], lim_v, ch[outs[k]], s
    # ATTITUDE: roll -> phi, pitch -> theta (signs from conventions.attitude_ned_to_enu);
    # yaw -> psi through the wrap (_psi_from_yaw).
    w = _WIRE[K_ATT]
    theta1 = attitude_ned_to_enu(0.0, 1.0, 0.0)[1]    # theta per unit pitch
    phi1 = attitude_ned_to_enu(1.0, 0.0, 0.0)[2]      # phi per unit roll
    for r, name, lim_v, o, s in ((_ROW_ATT, "roll", lim.roll_rad, "phi", phi1),
                                 (_ROW_ATT + 1, "pitch", lim.pitch_rad, "theta", theta1),
                                 (_ROW_ATT + 2, "yaw", lim.yaw_rad, "psi", 1.0)):
        pos[r], limit[r], out[r], sign[r] = w[name], lim_v, ch[o], s
    # HIGHRES_IMU gyro: FRD row k is fresh with its bit; output channel k (p, q, r) takes
    # sign * wire value of FRD component j (conventions.rates_frd_to_flu).
    w = _WIRE[K_IMU]
    gyro_map = axis_map(lambda v: np.array(rates_frd_to_flu(*v)))
    for k, (name, o, b) in enumerate((("xgyro", "p", _UPD_XGYRO), ("ygyro", "q", _UPD_YGYRO),
                                      ("zgyro", "r", _UPD_ZGYRO))):
        r = _ROW_GYRO + k
        pos[r], limit[r], out[r], bit[r] = w[name], lim.gyro_rad_s, ch[o], b
        src[r], sign[r] = _ROW_GYRO + gyro_map[k][0], gyro_map[k][1]
    # Magnetometer: FRD rows for validation; row k's FLU output from conventions.frd_to_flu.
    for k, (name, (j, s)) in enumerate(zip(("xmag", "ymag", "zmag"), axis_map(frd_to_flu))):
        r = _ROW_MAG + k
        pos[r], limit[r], bit[r] = w[name], lim.mag_gauss, _UPD_MAG
        src[r], sign[r] = _ROW_MAG + j, s
    pos[_ROW_BARO], out[_ROW_BARO], bit[_ROW_BARO] = (
        w["pressure_alt"], ch["z_baro"], _UPD_PRESSURE_ALT)


def _place(arr_len: int, parts: list[tuple[int, int]], icfg: np.ndarray) -> int:
    """Lay ``parts`` ((part, length) each) one after the other from ``arr_len``; write each
    (offset, length) into icfg; the array's new length."""
    for part, n in parts:
        icfg[_CI_PARTS + 2 * part] = arr_len
        icfg[_CI_PARTS + 2 * part + 1] = n
        arr_len += n
    return arr_len


def part(mem: AssemblyMemory, p: int) -> np.ndarray:
    """The view of part ``p`` (_P_*) in its array (Python side; the kernels use _part)."""
    arr = (mem.icfg if p <= _P_PACK_POS else mem.state if p <= _P_SEEN else mem.fstate)
    off, n = mem.icfg[_CI_PARTS + 2 * p], mem.icfg[_CI_PARTS + 2 * p + 1]
    return arr[off:off + n]


def counts(mem: AssemblyMemory) -> np.ndarray:
    """The kernel's counts (:data:`COUNTS` order), a view."""
    return part(mem, _P_COUNTS)


def assembly_memory(config: AssemblyConfig, y_init: np.ndarray,
                    detail: np.ndarray | None = None, rows: int = 2) -> AssemblyMemory:
    """Fresh memory of the kernels for ``config``.

    ``y_init`` (14,), ENU/FLU SI: what invalid channels carry before their first valid
    value; must be finite.  ``detail``: the (N_WHERE, N_REASON) int64 array rejections
    are counted in by where (``RejectCounters.detail``); a new one if None.  ``rows``:
    output rows (>= 2; :func:`ingest_records` takes at most ``rows - 1`` messages a call).
    """
    hold = np.array(y_init, dtype=np.float64).reshape(-1)
    if hold.shape != (N_CHANNEL,) or not np.all(np.isfinite(hold)):
        raise ValueError("y_init must be a finite (14,) vector")
    if detail is None:
        detail = np.zeros((N_WHERE, N_REASON), dtype=np.int64)
    if detail.shape != (N_WHERE, N_REASON) or detail.dtype != np.int64:
        raise ValueError("detail must be an int64 (N_WHERE, N_REASON) array")
    lim = config.limits
    marker_cls, imu_cls = _KIND_CLASSES[K_MARKER], _KIND_CLASSES[K_IMU]

    if rows < 2:
        raise ValueError("rows must be at least 2")
    n_s = len(SENSORS)
    icfg = np.zeros(_N_CI + N_CHANNEL + N_REC, dtype=np.int64)
    _place(_N_CI, [(_P_CHAN_SENSOR, N_CHANNEL), (_P_PACK_POS, N_REC)], icfg)
    n_state = _place(_N_S, [(_P_COUNTS, len(COUNTS)), (_P_OK, _N_ROW), (_P_VALID, N_CHANNEL),
                            (_P_SEEN, n_s)], icfg)
    n_fstate = _place(_N_F, [(_P_HOLD, N_CHANNEL), (_P_Y, N_CHANNEL), (_P_LAST_S, n_s),
                             (_P_WIRE, _N_VAL_MAX)], icfg)
    icfg[_CI_US_PER_MS] = US_PER_S // MS_PER_S
    icfg[_CI_MS_MAX] = _uint_max(marker_cls, "time_boot_ms")
    icfg[_CI_T_US_MAX] = (icfg[_CI_MS_MAX] + 1) * icfg[_CI_US_PER_MS] - 1
    icfg[_CI_UPD_MAX] = _uint_max(imu_cls, "fields_updated")
    icfg[_CI_UPD_ALL] = 0xFFFF                   # what respect_fields_updated=False uses
    icfg[_CI_RESPECT_UPD] = int(config.respect_fields_updated)
    icfg[_CI_UPD_MAG] = _UPD_MAG
    icfg[_CI_CH_MAG] = CHANNEL_INDEX["psi_mag"]
    icfg[_CI_N_SENSOR] = len(SENSORS)
    icfg[_CI_SYSID] = config.plant_sysid
    icfg[_CI_COMPID] = config.plant_compid
    icfg[_CI_POWEROFF] = mavlink2.MAV_STATE_POWEROFF
    icfg[_CI_HB_STATUS] = _WIRE[K_HEARTBEAT]["system_status"]
    icfg[_CI_IMU_UPD] = _WIRE[K_IMU]["fields_updated"]
    for kind in range(_N_VALUE_KIND):
        icfg[_CI_NVAL + kind] = len(payload_fields(kind))
    for kind, name in ((K_LPN, "time_boot_ms"), (K_ATT, "time_boot_ms"),
                       (K_IMU, "time_usec"), (K_MARKER, "time_boot_ms")):
        icfg[_CI_TPOS + kind] = _WIRE[kind][name]
    off = icfg[_CI_PARTS + 2 * _P_PACK_POS]
    pack_pos = icfg[off:off + N_REC]                  # (a view: written through)
    for kind in range(len(_MSG_RECORDS)):
        floats = _float_fields(_KIND_CLASSES[kind])
        icfg[_CI_REC_START + kind] = _MSG_REC_START[kind]
        icfg[_CI_REC_LEN + kind] = len(floats)
        icfg[_CI_DUE_SLOT + kind] = MESSAGES.index(KINDS[kind].lower())
        for j, name in enumerate(floats):
            pack_pos[_MSG_REC_START[kind] + j] = _WIRE[kind][name]
    # Rows of the plain "validate, then sign * value" path per message (none for ATTITUDE).
    # In arrays rather than as literals at the call sites: numba would compile one copy of
    # the kernel per literal value.
    for kind, row0, n in ((K_LPN, _ROW_LPN, 6), (K_ATT, _ROW_ATT, 0), (K_IMU, _ROW_GYRO, 3)):
        icfg[_CI_ROW0 + kind] = row0
        icfg[_CI_NROW + kind] = n

    fcfg = np.zeros(_N_CF, dtype=np.float64)
    fcfg[_CF_US_PER_S] = float(US_PER_S)
    fcfg[_CF_Z_INIT] = float(config.z_init_m)
    e = config.earth_field_enu_g
    fcfg[_CF_BETA] = math.atan2(float(e[1]), float(e[0]))   # as heading_from_mag computes it
    fcfg[_CF_ATT_MAX_AGE_US] = config.attitude_max_age_s * US_PER_S
    fcfg[_CF_TIMEOUT_S] = config.sensor_timeout_s
    fcfg[_CF_JUMP_MS] = config.max_forward_jump_s * MS_PER_S
    fcfg[_CF_MAG_MIN_NORM] = lim.mag_min_norm_gauss
    fcfg[_CF_ALT_LO], fcfg[_CF_ALT_HI] = (float(v) for v in lim.pressure_alt_m)

    itab = np.zeros((_N_ROW, 4), dtype=np.int64)
    ftab = np.zeros((_N_ROW, 2))
    _fill_tables(config, itab, ftab)

    state = np.zeros(n_state, dtype=np.int64)
    state[:_N_S] = -1
    state[[_S_HAS_MAG, _S_ATT_OK, _S_HOME_SET, _S_HAS_FIRST, _S_FINISHED, _S_PENDING_MSGS]] = 0
    fstate = np.zeros(n_fstate)
    if config.home_alt_m is not None:
        state[_S_HOME_SET] = 1
        fstate[_F_HOME] = float(config.home_alt_m)
    mem = AssemblyMemory(
        icfg=icfg, fcfg=fcfg, itab=itab, ftab=ftab, state=state, fstate=fstate, detail=detail,
        out_y=np.zeros((rows, N_CHANNEL)), out_valid=np.zeros((rows, N_CHANNEL), dtype=np.bool_),
        out_i=np.zeros((rows, N_OUT), dtype=np.int64), status=np.zeros(rows - 1, dtype=np.int64),
        set_t_us=np.full(1, -1, dtype=np.int64))
    part(mem, _P_CHAN_SENSOR)[:] = [SENSORS.index(c.sensor) for c in CHANNELS]
    part(mem, _P_HOLD)[:] = hold
    return mem


# --------------------------------------------------------------------------- kernels
#: The per-message helpers: compiled functions of their own (cached, each compiled once and
#: shared by the entry points; numba's IR inlining of them made a cold compile about 1.6
#: times longer for no measurable gain per call), without reference counting like the
#: entry points (nothing here allocates or keeps a reference).
_helper = njit(cache=True, _nrt=False)
#: Wraps constants passed to a helper: numba types a bare constant argument as a literal
#: and compiles the helper once more per distinct literal (measured: ``_emit`` four times,
#: about 25 s of a cold compile); ``_int(c)`` is an int64 like every other call's.
_int = np.int64


@njit(inline="always")      # returns a view: inlined (only the caller may own it)
def _part(arr: np.ndarray, ic: np.ndarray, p: int) -> np.ndarray:
    """The view of part ``p`` (_P_*) in ``arr`` (its layout in ``ic``)."""
    off = ic[_CI_PARTS + 2 * p]
    return arr[off:off + ic[_CI_PARTS + 2 * p + 1]]


@njit(cache=True)
def _wrap_pi(a: float) -> float:
    """design.conventions.wrap_pi (scalar): [-pi, pi), Python float % semantics."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def _psi_from_yaw(yaw: float) -> float:
    """psi (ENU, rad) of a NED yaw (rad): ``wrap(pi/2 - yaw)``."""
    return _wrap_pi(math.pi / 2.0 - yaw)


@njit(cache=True)
def _heading(m0: float, m1: float, m2: float, theta: float, phi: float, beta: float) -> float:
    """psi_mag (rad, [-pi, pi)) of the FLU field ``m`` (gauss) levelled by theta, phi (rad):
    ``wrap(beta - atan2(l_y, l_x))`` (module docstring); ``beta`` = atan2(E_n, E_e)."""
    cph, sph = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    level_y = cph * m1 - sph * m2
    level_x = cth * m0 + sth * (sph * m1 + cph * m2)
    return _wrap_pi(beta - math.atan2(level_y, level_x))


@_helper
def _reject(mem: AssemblyMemory, where: int, reason: int, rejected: np.ndarray) -> None:
    """Count one rejection by reason (``rejected``) and by where (``mem.detail``)."""
    rejected[reason] += 1
    mem.detail[where, reason] += 1


@_helper
def _field_ok(mem: AssemblyMemory, row: int, v: float, rejected: np.ndarray) -> bool:
    """Step 6: finite and |v| <= the row's limit, else count non_finite / out_of_range."""
    if not math.isfinite(v):
        _reject(mem, _W_FIELD + row, _int(_R_NON_FINITE), rejected)
        return False
    if abs(v) > mem.ftab[row, _T_LIM]:
        _reject(mem, _W_FIELD + row, _int(_R_OUT_OF_RANGE), rejected)
        return False
    return True


@_helper
def _time_reason(st: np.ndarray, ic: np.ndarray, fc: np.ndarray, kind: int,
                 t_us: int) -> int:
    """Step 5 for an in-range stamp: duplicate / backwards / stale / out_of_range, or -1."""
    last = st[_S_LAST_T_US + kind]
    key = t_us // ic[_CI_US_PER_MS]
    pend, lem = st[_S_PENDING_MS], st[_S_LAST_EMITTED_MS]
    if last >= 0 and t_us == last:
        return _R_DUPLICATE
    if last >= 0 and t_us < last:
        return _R_BACKWARDS
    if (lem >= 0 and key <= lem) or (pend >= 0 and key < pend):
        return _R_STALE
    ref = pend if pend >= 0 else lem
    if ref >= 0 and (key - ref) > fc[_CF_JUMP_MS]:
        return _R_OUT_OF_RANGE
    return -1


@_helper
def _open(st: np.ndarray, vw: np.ndarray, key_ms: int, t_us: int) -> None:
    """Start the pending set (state, valid_work)."""
    st[_S_PENDING_MS] = key_ms
    st[_S_PENDING_T_US] = t_us
    st[_S_HAS_MAG] = 0
    st[_S_ATT_OK] = 0
    st[_S_PENDING_MSGS] = 0
    for i in range(vw.shape[0]):
        vw[i] = 0


@_helper
def _emit(mem: AssemblyMemory, closed_by: int, out_y: np.ndarray, out_valid: np.ndarray,
          out_i: np.ndarray, n: int) -> int:
    """Close the pending set into output row ``n`` (psi_mag, hold, sensor timeouts);
    returns the next row (rows past the last overwrite the last)."""
    st, fs, fc, ic = mem.state, mem.fstate, mem.fcfg, mem.icfg
    yw, vw = _part(fs, ic, _P_Y), _part(st, ic, _P_VALID)
    hold = _part(fs, ic, _P_HOLD)
    row = min(n, out_y.shape[0] - 1)
    t_us = st[_S_PENDING_T_US]
    t_s = t_us / fc[_CF_US_PER_S]
    if st[_S_HAS_MAG] != 0:
        last_att = st[_S_LAST_ATT_T_US]
        # The attitude of this set, or the last valid one no older than attitude_max_age_s.
        if last_att >= 0 and (st[_S_ATT_OK] != 0 or (t_us - last_att) <= fc[_CF_ATT_MAX_AGE_US]):
            im = ic[_CI_CH_MAG]
            yw[im] = _heading(fs[_F_MAG], fs[_F_MAG + 1], fs[_F_MAG + 2], fs[_F_ATT_THETA],
                              fs[_F_ATT_PHI], fc[_CF_BETA])
            vw[im] = True
    any_valid = False
    for i in range(yw.shape[0]):
        if vw[i]:
            hold[i] = yw[i]
            any_valid = True
    if st[_S_HAS_FIRST] == 0:
        st[_S_HAS_FIRST] = 1
        fs[_F_FIRST_S] = t_s
    last_s, seen = _part(fs, ic, _P_LAST_S), _part(st, ic, _P_SEEN)
    chan_sensor = _part(ic, ic, _P_CHAN_SENSOR)
    for i in range(yw.shape[0]):
        if vw[i]:
            s = chan_sensor[i]
            last_s[s] = t_s
            seen[s] = 1
    mask = 0
    for s in range(ic[_CI_N_SENSOR]):
        since = last_s[s] if seen[s] else fs[_F_FIRST_S]
        if t_s - since > fc[_CF_TIMEOUT_S]:
            mask |= 1 << s
    for i in range(yw.shape[0]):
        out_y[row, i] = hold[i]
        out_valid[row, i] = vw[i] != 0
        vw[i] = 0
    out_i[row, O_T_US] = t_us
    out_i[row, O_KEY_MS] = st[_S_PENDING_MS]
    out_i[row, O_MASK] = mask
    out_i[row, O_MSGS] = st[_S_PENDING_MSGS]
    out_i[row, O_CLOSED] = closed_by
    mem.set_t_us[0] = t_us
    cnt = _part(st, ic, _P_COUNTS)
    cnt[_N_SETS] += 1
    if not any_valid:
        cnt[_N_EMPTY] += 1
    st[_S_FINISHED] = 0
    st[_S_LAST_EMITTED_MS] = st[_S_PENDING_MS]
    st[_S_PENDING_MS] = -1
    st[_S_PENDING_T_US] = -1
    st[_S_HAS_MAG] = 0
    st[_S_ATT_OK] = 0
    st[_S_PENDING_MSGS] = 0
    return n + 1


@_helper
def _take_simple(mem: AssemblyMemory, vals: np.ndarray, base: int, row0: int, n: int,
                 upd: int, rejected: np.ndarray) -> None:
    """Rows row0..row0+n: validate each fresh field, then output channel ``_T_CH`` of row r
    (valid iff row r is) = sign * wire value of row ``_T_SRC`` (0 if that one is invalid):
    the LOCAL_POSITION_NED and gyro fields."""
    ic, it, ft = mem.icfg, mem.itab, mem.ftab
    ok, vw = _part(mem.state, ic, _P_OK), _part(mem.state, ic, _P_VALID)
    yw = _part(mem.fstate, ic, _P_Y)
    for r in range(row0, row0 + n):
        bit = it[r, _T_BIT]
        ok[r] = ((bit == 0 or (upd & bit) == bit)
                 and _field_ok(mem, r, vals[base + it[r, _T_POS]], rejected))
    for r in range(row0, row0 + n):
        if ok[r]:
            src = it[r, _T_SRC]
            v = vals[base + it[src, _T_POS]] if ok[src] else 0.0
            c = it[r, _T_CH]
            yw[c] = ft[r, _T_SIGN] * v
            vw[c] = 1


@_helper
def _take_attitude(mem: AssemblyMemory, vals: np.ndarray, base: int, t_us: int,
                   rejected: np.ndarray) -> None:
    """ATTITUDE: roll -> phi, pitch -> theta, yaw -> psi; the set's (and last) attitude."""
    ic, it, ft = mem.icfg, mem.itab, mem.ftab
    ok, vw = _part(mem.state, ic, _P_OK), _part(mem.state, ic, _P_VALID)
    yw = _part(mem.fstate, ic, _P_Y)
    for r in range(_ROW_ATT, _ROW_ATT + 3):
        ok[r] = _field_ok(mem, r, vals[base + it[r, _T_POS]], rejected)
    # roll, pitch, yaw; an invalid one enters the conversion as 0 (its output is unused).
    roll = vals[base + it[_ROW_ATT, _T_POS]] if ok[_ROW_ATT] else 0.0
    pitch = vals[base + it[_ROW_ATT + 1, _T_POS]] if ok[_ROW_ATT + 1] else 0.0
    yaw = vals[base + it[_ROW_ATT + 2, _T_POS]] if ok[_ROW_ATT + 2] else 0.0
    phi = ft[_ROW_ATT, _T_SIGN] * roll
    theta = ft[_ROW_ATT + 1, _T_SIGN] * pitch
    enu = (phi, theta, _psi_from_yaw(yaw))
    for k in range(3):
        if ok[_ROW_ATT + k]:
            c = it[_ROW_ATT + k, _T_CH]
            yw[c] = enu[k]
            vw[c] = 1
    if ok[_ROW_ATT] and ok[_ROW_ATT + 1]:
        mem.state[_S_ATT_OK] = 1
        mem.state[_S_LAST_ATT_T_US] = t_us
        mem.fstate[_F_ATT_THETA] = theta
        mem.fstate[_F_ATT_PHI] = phi


@_helper
def _take_mag_baro(mem: AssemblyMemory, vals: np.ndarray, base: int, upd: int,
                   rejected: np.ndarray) -> None:
    """HIGHRES_IMU after the gyro: the FLU mag vector (kept for the emit, where the set's
    attitude is known) and pressure_alt -> z_baro; ``upd``: fields_updated in use."""
    it, ft, ic, fc = mem.itab, mem.ftab, mem.icfg, mem.fcfg
    if (upd & ic[_CI_UPD_MAG]) == ic[_CI_UPD_MAG]:
        all_ok = True
        for r in range(_ROW_MAG, _ROW_MAG + 3):      # every field counted, no short cut
            if not _field_ok(mem, r, vals[base + it[r, _T_POS]], rejected):
                all_ok = False
        if all_ok:
            m0 = vals[base + it[_ROW_MAG, _T_POS]]
            m1 = vals[base + it[_ROW_MAG + 1, _T_POS]]
            m2 = vals[base + it[_ROW_MAG + 2, _T_POS]]
            if math.sqrt(m0 * m0 + m1 * m1 + m2 * m2) < fc[_CF_MAG_MIN_NORM]:
                _reject(mem, _int(_W_MAG_NORM), _int(_R_OUT_OF_RANGE), rejected)
            else:
                for k in range(3):                   # FLU vector (conventions.frd_to_flu)
                    r = _ROW_MAG + k
                    mem.fstate[_F_MAG + k] = ft[r, _T_SIGN] * vals[base + it[it[r, _T_SRC], _T_POS]]
                mem.state[_S_HAS_MAG] = 1
    else:
        _part(mem.state, ic, _P_COUNTS)[_N_NOT_UPDATED] += 1
    if upd & it[_ROW_BARO, _T_BIT]:
        alt = vals[base + it[_ROW_BARO, _T_POS]]
        if not math.isfinite(alt):
            _reject(mem, _int(_W_FIELD + _ROW_BARO), _int(_R_NON_FINITE), rejected)
        elif not (fc[_CF_ALT_LO] <= alt <= fc[_CF_ALT_HI]):
            _reject(mem, _int(_W_FIELD + _ROW_BARO), _int(_R_OUT_OF_RANGE), rejected)
        else:
            if mem.state[_S_HOME_SET] == 0:          # zero-at-start: first valid altitude
                mem.state[_S_HOME_SET] = 1
                mem.fstate[_F_HOME] = alt - fc[_CF_Z_INIT]
            c = it[_ROW_BARO, _T_CH]
            _part(mem.fstate, ic, _P_Y)[c] = alt - mem.fstate[_F_HOME]
            _part(mem.state, ic, _P_VALID)[c] = 1
    else:
        _part(mem.state, ic, _P_COUNTS)[_N_NOT_UPDATED] += 1


@_helper
def _message_reason(mem: AssemblyMemory, kind: int, sysid: int, compid: int,
                    version: int) -> int:
    """Steps 1-4 (module docstring): the reason a message is rejected for, or -1."""
    ic = mem.icfg
    if kind == K_UNKNOWN:
        return _R_UNKNOWN
    if version != 2:
        return _R_MAVLINK1
    if kind == K_OTHER:
        return _R_UNEXPECTED
    if sysid != ic[_CI_SYSID]:
        return _R_SYSID
    if compid != ic[_CI_COMPID]:
        return _R_COMPID
    return -1


@_helper
def _ingest_message(mem: AssemblyMemory, kind: int, sysid: int, compid: int, version: int,
                    vals: np.ndarray, base: int, out_y: np.ndarray, out_valid: np.ndarray,
                    out_i: np.ndarray, n: int, rejected: np.ndarray) -> int:
    """One message through every rule; sets it closes go to rows n, n+1 of the outputs.

    ``vals[base:]`` holds the payload values (wire order) of a value kind.  Returns the
    next free output row, or ``-1 - reason`` if the message was rejected at steps 1-5
    (no row written).
    """
    st, ic = mem.state, mem.icfg
    cnt = _part(st, ic, _P_COUNTS)
    cnt[_N_RECEIVED] += 1
    reason = _message_reason(mem, kind, sysid, compid, version)
    if reason >= 0:
        cnt[_N_REJECTED] += 1
        _reject(mem, _W_MSG + min(kind, K_UNKNOWN), reason, rejected)
        return -1 - reason
    if kind == K_HEARTBEAT or kind == K_STATUSTEXT:
        cnt[_N_ACCEPTED + kind] += 1
        if kind == K_HEARTBEAT:
            st[_S_FINISHED] = 1 if vals[base + ic[_CI_HB_STATUS]] == ic[_CI_POWEROFF] else 0
        return n
    # Step 5: the stamp.
    t = vals[base + ic[_CI_TPOS + kind]]
    if kind != K_IMU:
        t = t * ic[_CI_US_PER_MS]
    if not (0.0 <= t <= ic[_CI_T_US_MAX]):
        reason = _R_OUT_OF_RANGE
    else:
        reason = _time_reason(st, ic, mem.fcfg, kind, np.int64(t))
    if reason >= 0:
        cnt[_N_REJECTED] += 1
        _reject(mem, _W_TIME + kind, reason, rejected)
        return -1 - reason
    t_us = np.int64(t)
    st[_S_LAST_T_US + kind] = t_us
    cnt[_N_ACCEPTED + kind] += 1
    key = t_us // ic[_CI_US_PER_MS]
    if st[_S_PENDING_MS] >= 0 and key > st[_S_PENDING_MS]:
        n = _emit(mem, _int(_C_LATER), out_y, out_valid, out_i, n)
    if st[_S_PENDING_MS] < 0:
        _open(st, _part(st, ic, _P_VALID), key, t_us)
    if kind == K_MARKER:
        return _emit(mem, _int(_C_MARKER), out_y, out_valid, out_i, n)
    st[_S_PENDING_MSGS] |= 1 << kind
    upd = ic[_CI_UPD_ALL]
    if kind == K_IMU:
        st[_S_PENDING_T_US] = t_us                   # the finest stamp of the tick
        if ic[_CI_RESPECT_UPD] != 0:
            upd = np.int64(vals[base + ic[_CI_IMU_UPD]])
        for r in range(_ROW_GYRO, _ROW_GYRO + 3):    # gyro axes that are not fresh
            if (upd & mem.itab[r, _T_BIT]) == 0:
                cnt[_N_NOT_UPDATED] += 1
    _take_simple(mem, vals, base, ic[_CI_ROW0 + kind], ic[_CI_NROW + kind], upd, rejected)
    if kind == K_IMU:
        _take_mag_baro(mem, vals, base, upd, rejected)
    elif kind == K_ATT:
        _take_attitude(mem, vals, base, t_us, rejected)
    return n


# Without reference counting (numba's ``_nrt=False``): numba would incref every array of
# the memory tuple on entry and decref it on exit (atomic calls, ~25 arrays here).  The
# caller owns mem and the outputs for the whole call and nothing here allocates or keeps
# a reference (numba refuses to compile an allocation without NRT).
@njit(cache=True, _nrt=False)
def ingest_records(recs: np.ndarray, n_msgs: int, mem: AssemblyMemory,
                   rejected: np.ndarray) -> int:
    """Decoded messages, in arrival order, through every rule; returns the sets emitted.

    Parameters
    ----------
    recs : float64, ``n_msgs`` flattened messages one after another: kind
        (:func:`message_kind`), sysid, compid, MAVLink version (1 or 2), then, for value
        kinds only, the payload values in wire order (``payload_fields(kind)``).
    n_msgs : how many; at most ``len(mem.status)`` are taken (the caller splits longer
        runs), and none past the end of ``recs``.
    mem : from :func:`assembly_memory`, updated in place.  Outputs: row k < the return
        value of ``mem.out_y`` (y, CHANNEL_NAMES order, ENU/FLU SI, invalid channels
        holding their last valid value), ``mem.out_valid`` and ``mem.out_i`` (stamp us,
        key ms, invalid-sensor mask, message bits, closed_by: ``O_*`` columns) is the k-th
        set; ``mem.status[i]`` is -1 if message i was accepted, else its rejection reason.
    rejected : int64 (N_REASON,), incremented by reason.
    """
    ic = mem.icfg
    status = mem.status
    n = _int(0)
    pos = 0
    for i in range(min(n_msgs, status.shape[0])):
        if pos + N_RHEAD > recs.shape[0]:
            break
        kind = np.int64(recs[pos + R_KIND])
        k = min(max(kind, 0), K_UNKNOWN)
        n_val = ic[_CI_NVAL + k] if k < _N_VALUE_KIND else 0
        if pos + N_RHEAD + n_val > recs.shape[0]:
            break
        r = _ingest_message(mem, k, np.int64(recs[pos + R_SYSID]),
                            np.int64(recs[pos + R_COMPID]), np.int64(recs[pos + R_VERSION]),
                            recs, pos + N_RHEAD, mem.out_y, mem.out_valid, mem.out_i, n,
                            rejected)
        if r < 0:
            status[i] = -1 - r
        else:
            status[i] = -1
            n = r
        pos += N_RHEAD + n_val
    return min(n, mem.out_y.shape[0])


@njit(cache=True, _nrt=False)
def flush(mem: AssemblyMemory) -> int:
    """Close the pending set (closed_by "flush") into output row 0; 1, or 0 if none is
    pending."""
    if mem.state[_S_PENDING_MS] < 0:
        return 0
    return _emit(mem, _int(_C_FLUSH), mem.out_y, mem.out_valid, mem.out_i, _int(0))


@njit(cache=True, _nrt=False)
def reset_time_base(mem: AssemblyMemory) -> None:
    """Forget stamps, the pending set, the last attitude and the sensor clocks (after a
    link loss: accept a restarted plant); holds, home and counters are kept."""
    st = mem.state
    for k in range(_N_SET_KIND):
        st[_S_LAST_T_US + k] = -1
    st[_S_LAST_EMITTED_MS] = -1
    st[_S_PENDING_MS] = -1
    st[_S_PENDING_T_US] = -1
    st[_S_LAST_ATT_T_US] = -1
    st[_S_HAS_MAG] = 0
    st[_S_ATT_OK] = 0
    st[_S_HAS_FIRST] = 0
    st[_S_PENDING_MSGS] = 0
    seen, vw = _part(st, mem.icfg, _P_SEEN), _part(st, mem.icfg, _P_VALID)
    for i in range(seen.shape[0]):
        seen[i] = 0
    for i in range(vw.shape[0]):
        vw[i] = 0


@_helper
def _packs(rec: np.ndarray, start: int, n: int, pack_pos: np.ndarray, wire: np.ndarray) -> bool:
    """struct's float32 packing of rec[start:start+n]: False if one overflows (message
    dropped), else the decoded float64 values are written to their payload positions."""
    for i in range(start, start + n):
        f = np.float32(rec[i])
        if math.isinf(f) and not math.isinf(rec[i]):
            return False                     # PyFloat_Pack4: finite -> inf is OverflowError
        wire[pack_pos[i]] = np.float64(f)
    return True


@njit(cache=True, _nrt=False)
def assemble_step(t_us: int, rec: np.ndarray, due: np.ndarray, fields_updated: int,
                  mem: AssemblyMemory, y: np.ndarray, valid: np.ndarray,
                  rejected: np.ndarray) -> int:
    """One plant tick: the plant's records through the (emulated) wire into a set.

    Parameters
    ----------
    t_us : the tick's sensor time (us); time_boot_ms = t_us // 1000, time_usec = t_us.
    rec : float64 (N_REC,), the shared.records packed record (NED/FRD, MAVLink units,
        before float32 quantisation); only the due messages' slices are read.
    due : bool (3,), message sent this tick, shared.channels.MESSAGES order.
    fields_updated : HIGHRES_IMU.fields_updated (ignored if HIGHRES_IMU is not due).
    mem : from :func:`assembly_memory`, updated in place.
    y, valid : float64 (14,) / bool (14,), written with the emitted set.
    rejected : int64 (N_REASON,), incremented by reason.

    The messages go in the plant's wire order (LOCAL_POSITION_NED, ATTITUDE, HIGHRES_IMU,
    the SYSTEM_TIME marker), from the plant's ids.  Returns the invalid-sensor mask of the
    emitted set; its stamp is ``mem.set_t_us[0]``.  If the tick emits no set (only when its
    marker is refused) it returns -1 and leaves ``y``, ``valid`` and ``set_t_us`` alone; if
    it emits two (a pending set closed by a later stamp, then the marker's) the outputs are
    the last one's.
    """
    ic = mem.icfg
    wire = _part(mem.fstate, ic, _P_WIRE)
    ms = t_us // ic[_CI_US_PER_MS]
    ms_ok = 0 <= ms <= ic[_CI_MS_MAX]               # uint32 time_boot_ms
    n = _int(0)
    for kind in range(_N_SET_KIND):
        if kind == K_MARKER:
            if not ms_ok:
                continue                             # struct.error: marker dropped
            wire[ic[_CI_TPOS + kind]] = ms
        else:
            if not due[ic[_CI_DUE_SLOT + kind]]:
                continue
            if kind == K_IMU:
                if t_us < 0 or not 0 <= fields_updated <= ic[_CI_UPD_MAX]:
                    continue                         # struct.error: message dropped
                wire[ic[_CI_TPOS + kind]] = t_us
                wire[ic[_CI_IMU_UPD]] = fields_updated
            else:
                if not ms_ok:
                    continue
                wire[ic[_CI_TPOS + kind]] = ms
            if not _packs(rec, ic[_CI_REC_START + kind], ic[_CI_REC_LEN + kind],
                          _part(ic, ic, _P_PACK_POS), wire):
                continue                             # OverflowError: message dropped
        r = _ingest_message(mem, kind, ic[_CI_SYSID], ic[_CI_COMPID], _int(2), wire, _int(0),
                            mem.out_y, mem.out_valid, mem.out_i, n, rejected)
        if r >= 0:
            n = r
    if n == 0:
        return -1
    last = min(n, mem.out_y.shape[0]) - 1
    for i in range(y.shape[0]):
        y[i] = mem.out_y[last, i]
        valid[i] = mem.out_valid[last, i]
    return mem.out_i[last, O_MASK]


def assemble(mem: AssemblyMemory, t_us: int, rec: np.ndarray, due: np.ndarray,
             fields_updated: int) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """Python convenience around :func:`assemble_step` (allocates the outputs).

    Returns ``(y, valid, invalid_mask, rejected)``: the set's y (14,) and valid (14,), its
    invalid-sensor mask (-1: no set this tick), the rejections of this tick by reason
    (REJECT_REASONS order).  The set's t_us is ``mem.set_t_us[0]``.
    """
    y = np.zeros(N_CHANNEL)
    valid = np.zeros(N_CHANNEL, dtype=np.bool_)
    rejected = np.zeros(N_REASON, dtype=np.int64)
    mask = assemble_step(int(t_us), np.ascontiguousarray(rec, dtype=np.float64),
                         np.ascontiguousarray(due, dtype=np.bool_), int(fields_updated),
                         mem, y, valid, rejected)
    return y, valid, int(mask), rejected


def invalid_sensor_names(mask: int) -> tuple[str, ...]:
    """``MeasurementSet.invalid_sensors`` of an invalid-sensor mask (SENSORS order)."""
    return tuple(s for i, s in enumerate(SENSORS) if mask >= 0 and mask >> i & 1)


def message_names(bits: int) -> tuple[str, ...]:
    """``MeasurementSet.messages`` of the message bits of a set (KINDS order)."""
    return tuple(k for i, k in enumerate(KINDS[:K_MARKER]) if bits >> i & 1)
