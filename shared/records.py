"""The three MAVLink message records the plant sends, and the packed record of the compiled engines.

Fields are exactly the arguments of pymavlink's ``*_encode`` (wire frames NED/FRD, MAVLink
units); the packed layout (``REC_*``) is what :mod:`plant_sim.sensor_kernels` writes and
:mod:`companion.assembly_kernels` reads.
"""

from __future__ import annotations

from typing import NamedTuple

class LocalPositionNed(NamedTuple):
    """LOCAL_POSITION_NED fields (NED, m and m/s), in ``local_position_ned_encode`` order."""

    time_boot_ms: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float


class Attitude(NamedTuple):
    """ATTITUDE fields (FRD w.r.t. NED, rad and rad/s), in ``attitude_encode`` order."""

    time_boot_ms: int
    roll: float
    pitch: float
    yaw: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float


class HighresImu(NamedTuple):
    """HIGHRES_IMU fields (FRD; m/s^2, rad/s, gauss, hPa, m, degC), ``highres_imu_encode`` order."""

    time_usec: int
    xacc: float
    yacc: float
    zacc: float
    xgyro: float
    ygyro: float
    zgyro: float
    xmag: float
    ymag: float
    zmag: float
    abs_pressure: float
    diff_pressure: float
    pressure_alt: float
    temperature: float
    fields_updated: int


#: Packed record layout of the compiled engines (plant_sim.sensor_kernels writes it,
#: companion.assembly_kernels reads it): one float64 vector per tick holding the float
#: fields of the three records in their NamedTuple order (the time fields follow from
#: ``t_us``; HIGHRES_IMU.fields_updated and the per-message "sent" flags travel apart).
REC_LPN: int = 0                               # LocalPositionNed.x .. vz (6)
REC_ATT: int = REC_LPN + 6                     # Attitude.roll .. yawspeed (6)
REC_IMU: int = REC_ATT + 6                     # HighresImu.xacc .. temperature (13)
N_REC: int = REC_IMU + 13
