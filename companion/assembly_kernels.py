"""Compiled (numba) plant record -> wire -> :class:`companion.assembly.Assembler` path.

One call of :func:`assemble_step` does for one control tick what the in-process loop
(:mod:`tools.inprocess`, wire mode) does between the plant's sensor records and the
companion's :class:`companion.assembly.MeasurementSet`:

1. *Plant side* (:func:`plant_sim.link.set_frames` + :meth:`shared.mavlink_wire.FixedFrame.pack`):
   the due messages LOCAL_POSITION_NED, ATTITUDE, HIGHRES_IMU, then the SYSTEM_TIME marker.
   Float fields go to the wire as float32; a message with a finite float64 field past the
   float32 range (``struct`` raises OverflowError) or an integer field outside its MAVLink
   type (``struct.error``: a time stamp < 0 or past uint32 ms, fields_updated past uint16)
   is dropped, as :func:`tools.inprocess.tick_packets` drops it.  NaN and +-inf pack.
2. *Companion side* (:class:`companion.link.Decoder`): float32 -> float64.
3. :meth:`companion.assembly.Assembler.ingest` for each message, in wire order: time checks
   (duplicate, backwards, stale, out_of_range), field limits, fields_updated bits, mag
   norm, pressure range, barometer home (incl. zero-at-start), NED/FRD -> ENU/FLU, psi_mag
   with the attitude-age rule, hold of invalid channels, sensor timeouts, emission of a set
   (by the marker, or by a later stamp).

The result is bit-identical to the reference path (``tests/test_assembly_kernels.py``):
``y`` (float64 bits), ``valid``, ``invalid_sensors`` (as a bit mask) and the rejection
counts by reason.  Not reproduced: the per-detail counters, ``Assembler.stats`` /
``accepted`` and the HEARTBEAT/STATUSTEXT path (the plant's heartbeat carries nothing the
assembly keeps), ``flush`` and ``reset_time_base``.

Everything configurable or owned elsewhere (channel indices, frame flips, field limits,
record layout, fields_updated bits, reason order) is read into the :class:`AssemblyMemory`
arrays by :func:`assembly_memory` at build time, so the compiled code freezes no constant
of another module (numba's cache would not notice if one changed).  The positions inside
those arrays are this module's own layout (the ``_CI_*``, ``_CF_*``, ``_S_*``, ``_F_*``,
``_ROW_*`` and ``_T_*`` names).

Known limit: the magnetometer norm test computes ``x*x + y*y + z*z`` where the reference
uses ``x ** 2`` (libm ``pow``); both round the square to nearest except in rare
half-way cases, which could only matter for a norm within one ulp of
``FieldLimits.mag_min_norm_gauss``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numba import njit
from pymavlink.dialects.v20 import common as mavlink2

from companion.assembly import (
    _UPD_MAG,
    _UPD_PRESSURE_ALT,
    _UPD_XGYRO,
    _UPD_YGYRO,
    _UPD_ZGYRO,
    FRD_TO_FLU_MAP,
    NED_TO_ENU_MAP,
    REJECT_REASONS,
    AssemblyConfig,
    _axis_map,
)
from design.conventions import MS_PER_S, US_PER_S, attitude_ned_to_enu, rates_frd_to_flu
from design.measurements import CHANNEL_INDEX, CHANNELS, N_CHANNEL, sensors
from shared.channels import MESSAGES
from shared.records import (
    N_REC,
    REC_ATT,
    REC_IMU,
    REC_LPN,
    Attitude,
    HighresImu,
    LocalPositionNed,
)

#: Sensors of the invalid-sensor bit mask: bit i <=> ``SENSORS[i]`` is invalid.
SENSORS: tuple[str, ...] = sensors()

# --------------------------------------------------------------------------- layout
# Message kinds (this module's numbering, also the wire order of set_frames) and the
# pymavlink classes that define their field types.
_M_LPN, _M_ATT, _M_IMU, _M_MARKER = 0, 1, 2, 3
_N_MSG = 4
_MSG_CLASSES = (mavlink2.MAVLink_local_position_ned_message, mavlink2.MAVLink_attitude_message,
                mavlink2.MAVLink_highres_imu_message, mavlink2.MAVLink_system_time_message)
_MSG_RECORDS = (LocalPositionNed, Attitude, HighresImu)
_MSG_REC_START = (REC_LPN, REC_ATT, REC_IMU)
_MSG_NAMES = tuple(c.msgname for c in _MSG_CLASSES)

# Rows of the field tables (itab, ftab): one per validated wire field.
_ROW_LPN = 0        # x, y, z, vx, vy, vz (in ENU-output order, see assembly_memory)
_ROW_ATT = 6        # roll, pitch, yaw
_ROW_GYRO = 9       # xgyro, ygyro, zgyro (FRD order)
_ROW_MAG = 12       # xmag, ymag, zmag (FRD order)
_ROW_BARO = 15      # pressure_alt
_N_ROW = 16
# Columns of itab (int64) and ftab (float64).
_T_REC, _T_CH, _T_SRC, _T_BIT = 0, 1, 2, 3
_T_LIM, _T_SIGN = 0, 1

# icfg: int64 configuration.
(_CI_US_PER_MS, _CI_MS_MAX, _CI_UPD_MAX, _CI_UPD_ALL, _CI_RESPECT_UPD, _CI_UPD_MAG,
 _CI_CH_MAG, _CI_N_SENSOR,
 _CI_R_NON_FINITE, _CI_R_OUT_OF_RANGE, _CI_R_BACKWARDS, _CI_R_DUPLICATE, _CI_R_STALE) = range(13)
# ... then per message kind (LPN, ATT, IMU; 3 entries each): start and length of its slice
# of rec, its slot in ``due``, first row and number of rows of its plain fields.
_CI_REC_START, _CI_REC_LEN, _CI_DUE_SLOT, _CI_ROW0, _CI_NROW = range(13, 28, 3)
_N_CI = 28

# fcfg: float64 configuration.
(_CF_US_PER_S, _CF_Z_INIT, _CF_BETA, _CF_ATT_MAX_AGE_US, _CF_TIMEOUT_S, _CF_JUMP_MS,
 _CF_MAG_MIN_NORM, _CF_ALT_LO, _CF_ALT_HI) = range(9)
_N_CF = 9

# state: int64 run state (-1 stands for the reference's None: every accepted stamp is >= 0,
# since a negative one cannot be packed).
(_S_PENDING_MS, _S_PENDING_T_US, _S_LAST_EMITTED_MS, _S_HAS_MAG, _S_ATT_OK, _S_LAST_ATT_T_US,
 _S_HOME_SET, _S_HAS_FIRST, _S_LAST_T_US) = range(9)           # last: _N_MSG entries
_N_S = _S_LAST_T_US + _N_MSG

# fstate: float64 run state.
_F_ATT_THETA, _F_ATT_PHI, _F_MAG, _F_HOME, _F_FIRST_S = 0, 1, 2, 5, 6   # _F_MAG: 3 entries
_N_F = 7


class AssemblyMemory(NamedTuple):
    """Configuration and state of :func:`assemble_step` (numpy arrays only, C-contiguous).

    Build with :func:`assembly_memory`; one memory per run (it is mutated in place).
    ``set_t_us[0]`` is the output time stamp: the sensor time (us) of the last set
    :func:`assemble_step` emitted (the HIGHRES_IMU ``time_usec`` if that message was
    accepted into the set, else the marker's ``time_boot_ms * 1000``), -1 before the first.
    """

    icfg: np.ndarray          # int64 (_N_CI,): indices, bits, integer ranges
    fcfg: np.ndarray          # float64 (_N_CF,): tunables (s, us, m, gauss, rad)
    # Field table, one row per validated wire field (_ROW_*).  itab (_N_ROW, 4) int64:
    # index into rec, output channel (-1: none), row whose wire value feeds this row's
    # output, fields_updated bits needed (0: always fresh).  ftab (_N_ROW, 2) float64:
    # |value| limit (wire units; unused for the baro row), sign (output = sign * value).
    itab: np.ndarray
    ftab: np.ndarray
    chan_sensor: np.ndarray   # int64 (N_CHANNEL,): index into SENSORS of each channel
    state: np.ndarray         # int64 (_N_S,): time base, flags (see _S_*)
    fstate: np.ndarray        # float64 (_N_F,): last attitude, pending mag, home, first set
    hold: np.ndarray          # float64 (N_CHANNEL,): last valid value of each channel
    y_work: np.ndarray        # float64 (N_CHANNEL,): values of the pending set
    valid_work: np.ndarray    # bool (N_CHANNEL,): validity of the pending set
    ok_work: np.ndarray       # bool (_N_ROW,): per-field result of the current message
    sensor_last_s: np.ndarray  # float64 (n_sensor,): sensor time of the last valid channel
    sensor_seen: np.ndarray   # bool (n_sensor,): a channel of the sensor was ever valid
    wire: np.ndarray          # float64 (N_REC,): rec after the float32 round trip
    set_t_us: np.ndarray      # int64 (1,): t_us of the last emitted set (output)


def _rec_index(kind: int, name: str) -> int:
    """Index in the packed record of float field ``name`` of message ``kind``."""
    return _MSG_REC_START[kind] + _MSG_RECORDS[kind]._fields[1:].index(name)


def _uint_max(cls: Any, name: str) -> int:
    """Largest value of an unsigned integer MAVLink field (``struct`` refuses more)."""
    ftype = cls.fieldtypes[cls.fieldnames.index(name)]
    bits = {"uint8_t": 8, "uint16_t": 16, "uint32_t": 32, "uint64_t": 64}[ftype]
    return (1 << bits) - 1


def _n_float(cls: Any) -> int:
    """Number of float32 fields of a MAVLink message (its slice of the packed record)."""
    return sum(t == "float" for t in cls.fieldtypes)


def _check_record_layout() -> None:
    """Each record slice must be its message's float fields, in order (else no identity)."""
    for kind, rec_t in enumerate(_MSG_RECORDS):
        cls = _MSG_CLASSES[kind]
        floats = [n for n, t in zip(cls.fieldnames, cls.fieldtypes) if t == "float"]
        if list(rec_t._fields[1:1 + len(floats)]) != floats:
            raise ValueError(f"{rec_t.__name__} float fields differ from {cls.msgname}")
    if _MSG_REC_START[_M_IMU] + _n_float(_MSG_CLASSES[_M_IMU]) != N_REC:
        raise ValueError("plant_sim.sensors N_REC does not match the record types")


_check_record_layout()


def assembly_memory(config: AssemblyConfig, y_init: np.ndarray) -> AssemblyMemory:
    """Fresh memory of :func:`assemble_step` for ``config`` (as ``Assembler(config, ...)``).

    ``y_init`` (14,), ENU/FLU SI: what invalid channels carry before their first valid
    value (``Assembler``'s ``y_init``); must be finite.
    """
    hold = np.array(y_init, dtype=np.float64).reshape(-1)
    if hold.shape != (N_CHANNEL,) or not np.all(np.isfinite(hold)):
        raise ValueError("y_init must be a finite (14,) vector")
    lim = config.limits
    ch = CHANNEL_INDEX

    icfg = np.zeros(_N_CI, dtype=np.int64)
    icfg[_CI_US_PER_MS] = US_PER_S // MS_PER_S
    icfg[_CI_MS_MAX] = _uint_max(_MSG_CLASSES[_M_MARKER], "time_boot_ms")
    icfg[_CI_UPD_MAX] = _uint_max(_MSG_CLASSES[_M_IMU], "fields_updated")
    icfg[_CI_UPD_ALL] = 0xFFFF                   # what respect_fields_updated=False uses
    icfg[_CI_RESPECT_UPD] = int(config.respect_fields_updated)
    icfg[_CI_UPD_MAG] = _UPD_MAG
    icfg[_CI_CH_MAG] = ch["psi_mag"]
    icfg[_CI_N_SENSOR] = len(SENSORS)
    for slot, reason in ((_CI_R_NON_FINITE, "non_finite"), (_CI_R_OUT_OF_RANGE, "out_of_range"),
                         (_CI_R_BACKWARDS, "backwards"), (_CI_R_DUPLICATE, "duplicate"),
                         (_CI_R_STALE, "stale")):
        icfg[slot] = REJECT_REASONS.index(reason)
    for kind in range(len(_MSG_RECORDS)):
        icfg[_CI_REC_START + kind] = _MSG_REC_START[kind]
        icfg[_CI_REC_LEN + kind] = _n_float(_MSG_CLASSES[kind])
        icfg[_CI_DUE_SLOT + kind] = MESSAGES.index(_MSG_NAMES[kind].lower())
    # Rows of the plain "validate, then sign * value" path per message (none for ATTITUDE).
    # In arrays rather than as literals at the call sites: numba would compile one copy of
    # the kernel per literal value.
    for kind, row0, n in ((_M_LPN, _ROW_LPN, 6), (_M_ATT, _ROW_ATT, 0), (_M_IMU, _ROW_GYRO, 3)):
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
    itab[:, _T_CH] = -1
    itab[:, _T_SRC] = np.arange(_N_ROW)
    ftab[:, _T_SIGN] = 1.0
    fld_rec, fld_ch, fld_src, fld_bit = (itab[:, c] for c in (_T_REC, _T_CH, _T_SRC, _T_BIT))
    fld_lim, fld_sign = ftab[:, _T_LIM], ftab[:, _T_SIGN]     # (views: written through)
    # LOCAL_POSITION_NED: row = ENU output component (x, y, z, then u, v, w), its wire
    # field from conventions' flip (NED_TO_ENU_MAP), as Assembler._take_local_position.
    for base, names, outs, limit in ((_ROW_LPN, ("x", "y", "z"), ("x", "y", "z"), lim.position_m),
                                     (_ROW_LPN + 3, ("vx", "vy", "vz"), ("u", "v", "w"),
                                      lim.velocity_m_s)):
        for k, (j, sign) in enumerate(NED_TO_ENU_MAP):
            r = base + k
            fld_rec[r] = _rec_index(_M_LPN, names[j])
            fld_lim[r] = limit
            fld_ch[r] = ch[outs[k]]
            fld_sign[r] = sign
    # ATTITUDE: roll -> phi, pitch -> theta (signs from conventions.attitude_ned_to_enu);
    # yaw -> psi through the wrap (the kernel's _psi_from_yaw).
    theta1 = attitude_ned_to_enu(0.0, 1.0, 0.0)[1]    # theta per unit pitch
    phi1 = attitude_ned_to_enu(1.0, 0.0, 0.0)[2]      # phi per unit roll
    for r, name, limit, out, sign in ((_ROW_ATT, "roll", lim.roll_rad, "phi", phi1),
                                      (_ROW_ATT + 1, "pitch", lim.pitch_rad, "theta", theta1),
                                      (_ROW_ATT + 2, "yaw", lim.yaw_rad, "psi", 1.0)):
        fld_rec[r] = _rec_index(_M_ATT, name)
        fld_lim[r] = limit
        fld_ch[r] = ch[out]
        fld_sign[r] = sign
    # HIGHRES_IMU gyro: FRD row k is fresh with its bit; output channel k (p, q, r) takes
    # sign * wire value of FRD component j (conventions.rates_frd_to_flu).
    gyro_map = _axis_map(lambda v: np.array(rates_frd_to_flu(*v)))
    for k, (name, out, bit) in enumerate((("xgyro", "p", _UPD_XGYRO), ("ygyro", "q", _UPD_YGYRO),
                                          ("zgyro", "r", _UPD_ZGYRO))):
        r = _ROW_GYRO + k
        fld_rec[r] = _rec_index(_M_IMU, name)
        fld_lim[r] = lim.gyro_rad_s
        fld_ch[r] = ch[out]
        fld_bit[r] = bit
        fld_src[r] = _ROW_GYRO + gyro_map[k][0]
        fld_sign[r] = gyro_map[k][1]
    # Magnetometer: FRD rows for validation; row k's FLU output from FRD_TO_FLU_MAP.
    for k, name in enumerate(("xmag", "ymag", "zmag")):
        r = _ROW_MAG + k
        fld_rec[r] = _rec_index(_M_IMU, name)
        fld_lim[r] = lim.mag_gauss
        fld_bit[r] = _UPD_MAG
        fld_src[r] = _ROW_MAG + FRD_TO_FLU_MAP[k][0]
        fld_sign[r] = FRD_TO_FLU_MAP[k][1]
    fld_rec[_ROW_BARO] = _rec_index(_M_IMU, "pressure_alt")
    fld_ch[_ROW_BARO] = ch["z_baro"]
    fld_bit[_ROW_BARO] = _UPD_PRESSURE_ALT

    state = np.full(_N_S, -1, dtype=np.int64)
    state[[_S_HAS_MAG, _S_ATT_OK, _S_HOME_SET, _S_HAS_FIRST]] = 0
    fstate = np.zeros(_N_F)
    if config.home_alt_m is not None:
        state[_S_HOME_SET] = 1
        fstate[_F_HOME] = float(config.home_alt_m)
    n_s = len(SENSORS)
    return AssemblyMemory(
        icfg=icfg, fcfg=fcfg, itab=itab, ftab=ftab,
        chan_sensor=np.array([SENSORS.index(c.sensor) for c in CHANNELS], dtype=np.int64),
        state=state, fstate=fstate, hold=hold, y_work=np.zeros(N_CHANNEL),
        valid_work=np.zeros(N_CHANNEL, dtype=np.bool_), ok_work=np.zeros(_N_ROW, dtype=np.bool_),
        sensor_last_s=np.zeros(n_s), sensor_seen=np.zeros(n_s, dtype=np.bool_),
        wire=np.zeros(N_REC), set_t_us=np.full(1, -1, dtype=np.int64))


# --------------------------------------------------------------------------- kernels
#: The per-tick helpers are inlined into assemble_step (numba IR inlining): a compiled call
#: per helper passing the whole AssemblyMemory costs about 3 us a tick in reference
#: counting and argument packing; inlined, a tick takes about half the time, and the
#: single body compiles no slower.
_inline = njit(inline="always")


@njit(cache=True)
def _wrap_pi(a: float) -> float:
    """design.conventions.wrap_pi (scalar): [-pi, pi), Python float % semantics."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def _psi_from_yaw(yaw: float) -> float:
    """psi (ENU, rad) of a NED yaw (rad): design.conventions.attitude_ned_to_enu's psi."""
    return _wrap_pi(math.pi / 2.0 - yaw)


@njit(cache=True)
def _heading(m0: float, m1: float, m2: float, theta: float, phi: float, beta: float) -> float:
    """design.conventions.heading_from_mag of FLU ``m`` (gauss), same operation order.

    ``beta`` = atan2 of the earth field's ENU north/east components (precomputed).
    """
    cph, sph = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    level_y = cph * m1 - sph * m2
    level_x = cth * m0 + sth * (sph * m1 + cph * m2)
    return (beta - math.atan2(level_y, level_x) + math.pi) % (2.0 * math.pi) - math.pi


@_inline
def _field_ok(v: float, limit: float, ic: np.ndarray, rejected: np.ndarray) -> bool:
    """Assembler._field_ok: finite and |v| <= limit, else count non_finite / out_of_range."""
    if not math.isfinite(v):
        rejected[ic[_CI_R_NON_FINITE]] += 1
        return False
    if abs(v) > limit:
        rejected[ic[_CI_R_OUT_OF_RANGE]] += 1
        return False
    return True


@_inline
def _packs(rec: np.ndarray, start: int, n: int, wire: np.ndarray) -> bool:
    """struct's float32 packing of rec[start:start+n]: False if one overflows (message
    dropped), else the decoded float64 values are written to ``wire``."""
    for i in range(start, start + n):
        f = np.float32(rec[i])
        if math.isinf(f) and not math.isinf(rec[i]):
            return False                     # PyFloat_Pack4: finite -> inf is OverflowError
        wire[i] = np.float64(f)
    return True


@_inline
def _time_ok(st: np.ndarray, ic: np.ndarray, fc: np.ndarray, kind: int, t_us: int,
             rejected: np.ndarray) -> bool:
    """Assembler._check_time: duplicate / backwards / stale / out_of_range, else accept."""
    last = st[_S_LAST_T_US + kind]
    key = t_us // ic[_CI_US_PER_MS]
    pend, lem = st[_S_PENDING_MS], st[_S_LAST_EMITTED_MS]
    reason = -1
    if last >= 0 and t_us == last:
        reason = ic[_CI_R_DUPLICATE]
    elif last >= 0 and t_us < last:
        reason = ic[_CI_R_BACKWARDS]
    elif (lem >= 0 and key <= lem) or (pend >= 0 and key < pend):
        reason = ic[_CI_R_STALE]
    else:
        ref = pend if pend >= 0 else lem
        if ref >= 0 and (key - ref) > fc[_CF_JUMP_MS]:
            reason = ic[_CI_R_OUT_OF_RANGE]
    if reason >= 0:
        rejected[reason] += 1
        return False
    st[_S_LAST_T_US + kind] = t_us
    return True


@_inline
def _open(st: np.ndarray, vw: np.ndarray, key_ms: int, t_us: int) -> None:
    """Assembler._open: start the pending set (state, valid_work)."""
    st[_S_PENDING_MS] = key_ms
    st[_S_PENDING_T_US] = t_us
    st[_S_HAS_MAG] = 0
    st[_S_ATT_OK] = 0
    for i in range(vw.shape[0]):
        vw[i] = False


@_inline
def _emit(mem: AssemblyMemory, y: np.ndarray, valid: np.ndarray) -> int:
    """Assembler._emit: psi_mag, hold, sensor timeouts; write the set; return its mask."""
    st, fs, fc, ic = mem.state, mem.fstate, mem.fcfg, mem.icfg
    yw, vw, hold = mem.y_work, mem.valid_work, mem.hold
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
    for i in range(yw.shape[0]):
        if vw[i]:
            hold[i] = yw[i]
    if st[_S_HAS_FIRST] == 0:
        st[_S_HAS_FIRST] = 1
        fs[_F_FIRST_S] = t_s
    last_s, seen = mem.sensor_last_s, mem.sensor_seen
    for i in range(yw.shape[0]):
        if vw[i]:
            s = mem.chan_sensor[i]
            last_s[s] = t_s
            seen[s] = True
    mask = 0
    for s in range(ic[_CI_N_SENSOR]):
        since = last_s[s] if seen[s] else fs[_F_FIRST_S]
        if t_s - since > fc[_CF_TIMEOUT_S]:
            mask |= 1 << s
    for i in range(yw.shape[0]):
        y[i] = hold[i]
        valid[i] = vw[i]
        vw[i] = False
    mem.set_t_us[0] = t_us
    st[_S_LAST_EMITTED_MS] = st[_S_PENDING_MS]
    st[_S_PENDING_MS] = -1
    st[_S_PENDING_T_US] = -1
    st[_S_HAS_MAG] = 0
    st[_S_ATT_OK] = 0
    return mask


@_inline
def _take_simple(mem: AssemblyMemory, row0: int, n: int, upd: int,
                 rejected: np.ndarray) -> None:
    """Rows row0..row0+n: validate each fresh field, then output channel ``_T_CH`` of row r
    (valid iff row r is) = sign * wire value of row ``_T_SRC`` (0 if that one is invalid):
    the LOCAL_POSITION_NED and gyro paths of Assembler."""
    ok, it, ft, w, ic = mem.ok_work, mem.itab, mem.ftab, mem.wire, mem.icfg
    for r in range(row0, row0 + n):
        bit = it[r, _T_BIT]
        ok[r] = ((bit == 0 or (upd & bit) == bit)
                 and _field_ok(w[it[r, _T_REC]], ft[r, _T_LIM], ic, rejected))
    for r in range(row0, row0 + n):
        if ok[r]:
            src = it[r, _T_SRC]
            v = w[it[src, _T_REC]] if ok[src] else 0.0
            c = it[r, _T_CH]
            mem.y_work[c] = ft[r, _T_SIGN] * v
            mem.valid_work[c] = True


@_inline
def _take_attitude(mem: AssemblyMemory, t_us: int, rejected: np.ndarray) -> None:
    """Assembler._take_attitude: roll -> phi, pitch -> theta, yaw -> psi; last attitude."""
    ok, it, ft, w, ic = mem.ok_work, mem.itab, mem.ftab, mem.wire, mem.icfg
    for r in range(_ROW_ATT, _ROW_ATT + 3):
        ok[r] = _field_ok(w[it[r, _T_REC]], ft[r, _T_LIM], ic, rejected)
    # roll, pitch, yaw; an invalid one enters the conversion as 0 (its output is unused).
    roll = w[it[_ROW_ATT, _T_REC]] if ok[_ROW_ATT] else 0.0
    pitch = w[it[_ROW_ATT + 1, _T_REC]] if ok[_ROW_ATT + 1] else 0.0
    yaw = w[it[_ROW_ATT + 2, _T_REC]] if ok[_ROW_ATT + 2] else 0.0
    phi = ft[_ROW_ATT, _T_SIGN] * roll
    theta = ft[_ROW_ATT + 1, _T_SIGN] * pitch
    vals = (phi, theta, _psi_from_yaw(yaw))
    for k in range(3):
        if ok[_ROW_ATT + k]:
            c = it[_ROW_ATT + k, _T_CH]
            mem.y_work[c] = vals[k]
            mem.valid_work[c] = True
    if ok[_ROW_ATT] and ok[_ROW_ATT + 1]:
        mem.state[_S_ATT_OK] = 1
        mem.state[_S_LAST_ATT_T_US] = t_us
        mem.fstate[_F_ATT_THETA] = theta
        mem.fstate[_F_ATT_PHI] = phi


@_inline
def _take_mag_baro(mem: AssemblyMemory, upd: int, rejected: np.ndarray) -> None:
    """The rest of Assembler._take_imu (after the gyro): mag (kept for the emit, where the
    set's attitude is known) and pressure_alt -> z_baro; ``upd``: fields_updated in use."""
    it, ft, w, ic, fc = mem.itab, mem.ftab, mem.wire, mem.icfg, mem.fcfg
    if (upd & ic[_CI_UPD_MAG]) == ic[_CI_UPD_MAG]:
        all_ok = True
        for r in range(_ROW_MAG, _ROW_MAG + 3):      # every field counted, no short cut
            if not _field_ok(w[it[r, _T_REC]], ft[r, _T_LIM], ic, rejected):
                all_ok = False
        if all_ok:
            m0 = w[it[_ROW_MAG, _T_REC]]
            m1 = w[it[_ROW_MAG + 1, _T_REC]]
            m2 = w[it[_ROW_MAG + 2, _T_REC]]
            if math.sqrt(m0 * m0 + m1 * m1 + m2 * m2) < fc[_CF_MAG_MIN_NORM]:
                rejected[ic[_CI_R_OUT_OF_RANGE]] += 1
            else:
                for k in range(3):                   # FLU vector (FRD_TO_FLU_MAP)
                    r = _ROW_MAG + k
                    mem.fstate[_F_MAG + k] = ft[r, _T_SIGN] * w[it[it[r, _T_SRC], _T_REC]]
                mem.state[_S_HAS_MAG] = 1
    if upd & it[_ROW_BARO, _T_BIT]:
        alt = w[it[_ROW_BARO, _T_REC]]
        if not math.isfinite(alt):
            rejected[ic[_CI_R_NON_FINITE]] += 1
        elif not (fc[_CF_ALT_LO] <= alt <= fc[_CF_ALT_HI]):
            rejected[ic[_CI_R_OUT_OF_RANGE]] += 1
        else:
            if mem.state[_S_HOME_SET] == 0:          # zero-at-start: first valid altitude
                mem.state[_S_HOME_SET] = 1
                mem.fstate[_F_HOME] = alt - fc[_CF_Z_INIT]
            c = it[_ROW_BARO, _T_CH]
            mem.y_work[c] = alt - mem.fstate[_F_HOME]
            mem.valid_work[c] = True


@_inline
def _ingest(mem: AssemblyMemory, kind: int, t_us: int, fields_updated: int,
            y: np.ndarray, valid: np.ndarray, rejected: np.ndarray) -> int:
    """Assembler._ingest_set_message for one decoded message; returns the mask of the last
    set it emitted (0, 1 or 2 sets), -1 if none."""
    if not _time_ok(mem.state, mem.icfg, mem.fcfg, kind, t_us, rejected):
        return -1
    st = mem.state
    key = t_us // mem.icfg[_CI_US_PER_MS]
    mask = -1
    if st[_S_PENDING_MS] >= 0 and key > st[_S_PENDING_MS]:
        mask = _emit(mem, y, valid)                  # closed by a later stamp
    if st[_S_PENDING_MS] < 0:
        _open(st, mem.valid_work, key, t_us)
    if kind == _M_MARKER:
        return _emit(mem, y, valid)
    ic = mem.icfg
    upd = fields_updated if ic[_CI_RESPECT_UPD] != 0 else ic[_CI_UPD_ALL]
    if kind == _M_IMU:
        st[_S_PENDING_T_US] = t_us                   # the finest stamp of the tick
    _take_simple(mem, ic[_CI_ROW0 + kind], ic[_CI_NROW + kind], upd, rejected)
    if kind == _M_IMU:
        _take_mag_baro(mem, upd, rejected)
    elif kind == _M_ATT:
        _take_attitude(mem, t_us, rejected)
    return mask


# Without reference counting (numba's ``_nrt=False``): numba increfs every array of a tuple
# argument on entry and decrefs it on exit (atomic NRT_incref / NRT_decref calls), 21 arrays
# here.  The caller owns mem and the outputs for the whole call and nothing here allocates
# or keeps a reference (numba refuses to compile an allocation without NRT).
@njit(cache=True, _nrt=False)
def assemble_step(t_us: int, rec: np.ndarray, due: np.ndarray, fields_updated: int,
                  mem: AssemblyMemory, y: np.ndarray, valid: np.ndarray,
                  rejected: np.ndarray) -> int:
    """One tick: the plant's records through the wire into a measurement set.

    Parameters
    ----------
    t_us : the tick's sensor time (us); time_boot_ms = t_us // 1000, time_usec = t_us.
    rec : float64 (N_REC,), the plant_sim.sensors packed record (NED/FRD, MAVLink units,
        before float32 quantisation); only the due messages' slices are read.
    due : bool (3,), message sent this tick, shared.channels.MESSAGES order.
    fields_updated : HIGHRES_IMU.fields_updated (ignored if HIGHRES_IMU is not due).
    mem : from :func:`assembly_memory`, updated in place.
    y, valid : float64 (14,) / bool (14,), written with the emitted set (ENU/FLU, SI;
        CHANNEL_NAMES order; invalid channels hold their last valid value).
    rejected : int64 (len(REJECT_REASONS),), incremented by reason.

    Returns the invalid-sensor mask of the emitted set (bit i <=> ``SENSORS[i]`` in
    ``MeasurementSet.invalid_sensors``); the set's time stamp is ``mem.set_t_us[0]``.  If
    the tick emits no set (only when its marker is refused: stamps not increasing by at
    least 1 ms, or a time stamp that cannot be packed) it returns -1 and leaves ``y``,
    ``valid`` and ``set_t_us`` alone; if it emits two (a pending set closed by a later
    stamp, then the marker's) the outputs are the last one's.
    """
    ic = mem.icfg
    ms = t_us // ic[_CI_US_PER_MS]
    ms_ok = 0 <= ms <= ic[_CI_MS_MAX]               # uint32 time_boot_ms
    mask = -1
    # Wire order of plant_sim.link.set_frames; the marker (kind _M_MARKER) is always sent.
    for kind in range(_N_MSG):
        if kind == _M_MARKER:
            t_msg = ms * ic[_CI_US_PER_MS]
            if not ms_ok:
                continue                             # struct.error: marker dropped
        else:
            if not due[ic[_CI_DUE_SLOT + kind]]:
                continue
            if kind == _M_IMU:
                t_msg = t_us
                if t_us < 0 or not 0 <= fields_updated <= ic[_CI_UPD_MAX]:
                    continue                         # struct.error: message dropped
            else:
                t_msg = ms * ic[_CI_US_PER_MS]
                if not ms_ok:
                    continue
            if not _packs(rec, ic[_CI_REC_START + kind], ic[_CI_REC_LEN + kind], mem.wire):
                continue                             # OverflowError: message dropped
        m = _ingest(mem, kind, t_msg, fields_updated, y, valid, rejected)
        if m >= 0:
            mask = m
    return mask


def assemble(mem: AssemblyMemory, t_us: int, rec: np.ndarray, due: np.ndarray,
             fields_updated: int) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """Python convenience around :func:`assemble_step` (allocates the outputs).

    Returns ``(y, valid, invalid_mask, rejected)``: the set's y (14,) and valid (14,), its
    invalid-sensor mask (-1: no set this tick), the rejections of this tick by reason
    (REJECT_REASONS order).  The set's t_us is ``mem.set_t_us[0]``.
    """
    y = np.zeros(N_CHANNEL)
    valid = np.zeros(N_CHANNEL, dtype=np.bool_)
    rejected = np.zeros(len(REJECT_REASONS), dtype=np.int64)
    mask = assemble_step(int(t_us), np.ascontiguousarray(rec, dtype=np.float64),
                         np.ascontiguousarray(due, dtype=np.bool_), int(fields_updated),
                         mem, y, valid, rejected)
    return y, valid, int(mask), rejected


def invalid_sensor_names(mask: int) -> tuple[str, ...]:
    """``MeasurementSet.invalid_sensors`` of an invalid-sensor mask (SENSORS order)."""
    return tuple(s for i, s in enumerate(SENSORS) if mask >= 0 and mask >> i & 1)
