"""Raw sensor channels of the plant and the fault targets built on them.

A *raw channel* is one scalar the plant sends, held in the frame and unit where faults are
defined before it is converted for the wire:

* LOCAL_POSITION_NED channels ``x y z u v w`` are **ENU** world position (m) and velocity
  (m/s), as in the state vector; the wire conversion to NED happens after the faults.
* ATTITUDE channels ``psi theta phi`` are the ENU/FLU Euler angles (rad) of the state;
  ``rollspeed pitchspeed yawspeed`` are the body rates **FRD** (rad/s), the MAVLink fields.
* HIGHRES_IMU channels are body **FRD**: ``accel_*`` specific force (m/s^2), ``gyro_*``
  (rad/s), ``mag_*`` (gauss); ``pressure`` is static pressure in **Pa** (sent as hPa, and as
  ``pressure_alt`` m AMSL through the ISA); ``temperature`` deg C.

A *fault target* (scenario ``sensor = ...``) is a raw channel, an alias of one in another
frame (``p q r`` = FLU gyro), a derived view (``z_baro``, ``psi_mag``), a group of channels,
or a whole message.  Value faults act on the target's own scalar(s); availability faults
(dropout, slow, intermittent) on a message target stop the message, on any other target
they stop the fields.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Final

LOCAL_POSITION_NED: Final[str] = "local_position_ned"
ATTITUDE: Final[str] = "attitude"
HIGHRES_IMU: Final[str] = "highres_imu"
#: Sensor messages in the order they are sent each tick (the SYSTEM_TIME marker follows).
MESSAGES: Final[tuple[str, ...]] = (LOCAL_POSITION_NED, ATTITUDE, HIGHRES_IMU)
MSG_INDEX: Final[dict[str, int]] = {m: i for i, m in enumerate(MESSAGES)}

# HIGHRES_IMU.fields_updated bits (MAVLink HIGHRES_IMU_UPDATED_FLAGS).
IMU_BIT_ABS_PRESSURE: Final[int] = 512
IMU_BIT_DIFF_PRESSURE: Final[int] = 1024
IMU_BIT_PRESSURE_ALT: Final[int] = 2048
IMU_BIT_TEMPERATURE: Final[int] = 4096


@dataclass(frozen=True)
class RawChannel:
    """One scalar the plant sends (internal frame/unit before the wire conversion)."""

    name: str
    message: str
    unit: str
    frame: str
    noise_key: str            # key of the scenario [noise] table giving its 1-sigma
    rate_key: str             # key of the scenario [rates] table giving its refresh rate
    imu_bits: int             # HIGHRES_IMU.fields_updated bits it owns (0 elsewhere)
    garbage_range: tuple[float, float]   # default range of the 'garbage' fault, unit above
    wire: str                 # MAVLink field it ends up in


RAW_CHANNELS: Final[tuple[RawChannel, ...]] = (
    RawChannel("x", LOCAL_POSITION_NED, "m", "ENU", "position", LOCAL_POSITION_NED, 0, (-100.0, 100.0), "LOCAL_POSITION_NED.y (east)"),
    RawChannel("y", LOCAL_POSITION_NED, "m", "ENU", "position", LOCAL_POSITION_NED, 0, (-100.0, 100.0), "LOCAL_POSITION_NED.x (north)"),
    RawChannel("z", LOCAL_POSITION_NED, "m", "ENU", "position", LOCAL_POSITION_NED, 0, (-100.0, 100.0), "LOCAL_POSITION_NED.z (= -z)"),
    RawChannel("u", LOCAL_POSITION_NED, "m/s", "ENU", "velocity", LOCAL_POSITION_NED, 0, (-20.0, 20.0), "LOCAL_POSITION_NED.vy"),
    RawChannel("v", LOCAL_POSITION_NED, "m/s", "ENU", "velocity", LOCAL_POSITION_NED, 0, (-20.0, 20.0), "LOCAL_POSITION_NED.vx"),
    RawChannel("w", LOCAL_POSITION_NED, "m/s", "ENU", "velocity", LOCAL_POSITION_NED, 0, (-20.0, 20.0), "LOCAL_POSITION_NED.vz (= -w)"),
    RawChannel("psi", ATTITUDE, "rad", "ENU", "attitude", ATTITUDE, 0, (-math.pi, math.pi), "ATTITUDE.yaw (= pi/2 - psi, wrapped)"),
    RawChannel("theta", ATTITUDE, "rad", "FLU", "attitude", ATTITUDE, 0, (-math.pi / 2, math.pi / 2), "ATTITUDE.pitch (= -theta)"),
    RawChannel("phi", ATTITUDE, "rad", "FLU", "attitude", ATTITUDE, 0, (-math.pi, math.pi), "ATTITUDE.roll (= phi)"),
    RawChannel("rollspeed", ATTITUDE, "rad/s", "FRD", "attitude_rates", ATTITUDE, 0, (-10.0, 10.0), "ATTITUDE.rollspeed (= p)"),
    RawChannel("pitchspeed", ATTITUDE, "rad/s", "FRD", "attitude_rates", ATTITUDE, 0, (-10.0, 10.0), "ATTITUDE.pitchspeed (= -q)"),
    RawChannel("yawspeed", ATTITUDE, "rad/s", "FRD", "attitude_rates", ATTITUDE, 0, (-10.0, 10.0), "ATTITUDE.yawspeed (= -r)"),
    RawChannel("accel_x", HIGHRES_IMU, "m/s^2", "FRD", "accel", HIGHRES_IMU, 1, (-50.0, 50.0), "HIGHRES_IMU.xacc"),
    RawChannel("accel_y", HIGHRES_IMU, "m/s^2", "FRD", "accel", HIGHRES_IMU, 2, (-50.0, 50.0), "HIGHRES_IMU.yacc"),
    RawChannel("accel_z", HIGHRES_IMU, "m/s^2", "FRD", "accel", HIGHRES_IMU, 4, (-50.0, 50.0), "HIGHRES_IMU.zacc"),
    RawChannel("gyro_x", HIGHRES_IMU, "rad/s", "FRD", "gyro", HIGHRES_IMU, 8, (-10.0, 10.0), "HIGHRES_IMU.xgyro"),
    RawChannel("gyro_y", HIGHRES_IMU, "rad/s", "FRD", "gyro", HIGHRES_IMU, 16, (-10.0, 10.0), "HIGHRES_IMU.ygyro"),
    RawChannel("gyro_z", HIGHRES_IMU, "rad/s", "FRD", "gyro", HIGHRES_IMU, 32, (-10.0, 10.0), "HIGHRES_IMU.zgyro"),
    RawChannel("mag_x", HIGHRES_IMU, "gauss", "FRD", "mag", "mag", 64, (-1.0, 1.0), "HIGHRES_IMU.xmag"),
    RawChannel("mag_y", HIGHRES_IMU, "gauss", "FRD", "mag", "mag", 128, (-1.0, 1.0), "HIGHRES_IMU.ymag"),
    RawChannel("mag_z", HIGHRES_IMU, "gauss", "FRD", "mag", "mag", 256, (-1.0, 1.0), "HIGHRES_IMU.zmag"),
    RawChannel("pressure", HIGHRES_IMU, "Pa", "-", "baro_pressure", "baro",
               IMU_BIT_ABS_PRESSURE | IMU_BIT_PRESSURE_ALT, (80_000.0, 110_000.0),
               "HIGHRES_IMU.abs_pressure (hPa) and .pressure_alt (m AMSL)"),
    RawChannel("temperature", HIGHRES_IMU, "degC", "-", "temperature", "baro", IMU_BIT_TEMPERATURE,
               (-40.0, 85.0), "HIGHRES_IMU.temperature"),
)
RAW_NAMES: Final[tuple[str, ...]] = tuple(c.name for c in RAW_CHANNELS)
RAW_INDEX: Final[dict[str, int]] = {c.name: i for i, c in enumerate(RAW_CHANNELS)}
N_RAW: Final[int] = len(RAW_CHANNELS)
(RX, RY, RZ, RU, RV, RW, RPSI, RTHETA, RPHI, RROLLSPEED, RPITCHSPEED, RYAWSPEED,
 RACC_X, RACC_Y, RACC_Z, RGYRO_X, RGYRO_Y, RGYRO_Z, RMAG_X, RMAG_Y, RMAG_Z,
 RPRESSURE, RTEMPERATURE) = range(N_RAW)
MESSAGE_CHANNELS: Final[dict[str, tuple[int, ...]]] = {
    m: tuple(i for i, c in enumerate(RAW_CHANNELS) if c.message == m) for m in MESSAGES}

# --------------------------------------------------------------------------- targets
#: Target kinds: how a target's scalar(s) map onto raw channels.
RAW, ALIAS, BARO_ALT, MAG_HEADING, GROUP, MESSAGE = (
    "raw", "alias", "baro_alt", "mag_heading", "group", "message")


@dataclass(frozen=True)
class Target:
    """A fault target: the scalar view(s) a fault acts on and the raw channels behind them.

    ``views`` lists, per scalar, ``(kind, raw_index, sign)``: ``raw`` is the channel itself,
    ``alias`` is ``sign * channel``, ``baro_alt`` is the barometric altitude above home
    (m, from ``pressure``), ``mag_heading`` the tilt-compensated magnetometer yaw psi (rad,
    ENU, from ``mag_x/y/z``; raw_index is mag_x).
    """

    name: str
    kind: str
    views: tuple[tuple[str, int, float], ...]
    channels: tuple[int, ...]          # raw channels it touches (availability, delay, stuck)
    message: str | None                # set for message targets only
    unit: str
    description: str


def _raw_target(c: RawChannel, i: int) -> Target:
    return Target(c.name, RAW, ((RAW, i, 1.0),), (i,), None, c.unit,
                  f"{c.message} channel, {c.frame} {c.unit} -> {c.wire}")


def _group(name: str, members: tuple[str, ...], description: str) -> Target:
    idx = tuple(RAW_INDEX[m] for m in members)
    return Target(name, GROUP, tuple((RAW, i, 1.0) for i in idx), idx, None,
                  RAW_CHANNELS[idx[0]].unit, description)


def _build_targets() -> dict[str, Target]:
    t: dict[str, Target] = {c.name: _raw_target(c, i) for i, c in enumerate(RAW_CHANNELS)}
    for name, raw, sign in (("p", "gyro_x", 1.0), ("q", "gyro_y", -1.0), ("r", "gyro_z", -1.0)):
        i = RAW_INDEX[raw]
        t[name] = Target(name, ALIAS, ((ALIAS, i, sign),), (i,), None, "rad/s",
                         f"gyro rate {name} in FLU (= {'' if sign > 0 else '-'}{raw})")
    t["z_baro"] = Target("z_baro", BARO_ALT, ((BARO_ALT, RPRESSURE, 1.0),), (RPRESSURE,), None,
                         "m", "barometric altitude above home (m, up); acts on pressure "
                         "through the ISA, so abs_pressure and pressure_alt stay consistent")
    t["psi_mag"] = Target("psi_mag", MAG_HEADING, ((MAG_HEADING, RMAG_X, 1.0),),
                          (RMAG_X, RMAG_Y, RMAG_Z), None, "rad",
                          "magnetometer heading psi (ENU, rad); a fault rotates the measured "
                          "field about the vertical so the tilt-compensated heading changes by it")
    for name, members, desc in (
            ("position", ("x", "y", "z"), "x, y, z (ENU m), each"),
            ("velocity", ("u", "v", "w"), "u, v, w (ENU m/s), each"),
            ("euler", ("psi", "theta", "phi"), "psi, theta, phi (rad), each"),
            ("attitude_rates", ("rollspeed", "pitchspeed", "yawspeed"), "ATTITUDE rates (FRD rad/s), each"),
            ("accel", ("accel_x", "accel_y", "accel_z"), "accelerometer (FRD m/s^2), each axis"),
            ("gyro", ("gyro_x", "gyro_y", "gyro_z"), "gyro (FRD rad/s), each axis"),
            ("mag", ("mag_x", "mag_y", "mag_z"), "magnetometer (FRD gauss), each axis"),
            ("baro", ("pressure", "temperature"), "pressure (Pa) and temperature (degC)")):
        t[name] = _group(name, members, desc)
    t["baro"] = dataclasses.replace(t["baro"], unit="-")   # mixed units (Pa, degC)
    for m in MESSAGES:
        idx = MESSAGE_CHANNELS[m]
        t[m] = Target(m, MESSAGE, tuple((RAW, i, 1.0) for i in idx), idx, m, "-",
                      f"whole {m.upper()} message: dropout/slow/intermittent stop the message, "
                      f"value faults act on each of its channels")
    return t


TARGETS: Final[dict[str, Target]] = _build_targets()

#: Measurement channels of design.measurements, mapped onto their fault target (same name).
DESIGN_CHANNEL_TARGETS: Final[tuple[str, ...]] = (
    "x", "y", "z", "psi", "theta", "phi", "u", "v", "w", "p", "q", "r", "z_baro", "psi_mag")


def target_table() -> list[tuple[str, str, str, str]]:
    """(name, kind, unit, description) of every fault target, for ``--list-fault-targets``."""
    return [(t.name, t.kind, t.unit, t.description) for t in TARGETS.values()]
