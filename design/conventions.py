"""The one place that owns frames, state order and units.

Internal convention (ROS REP 103): world frame ENU (x east, y north, z up), body frame FLU
(x forward, y left, z up).  Euler angles are Z-Y-X: ``R_world_body = Rz(psi) Ry(theta) Rx(phi)``,
which is the rotation the paper's translational equations (eq. 3) use.  Positive ``theta``
tilts the thrust towards +x (nose down in FLU), positive ``phi`` raises the left side.

On the wire (MAVLink) positions are NED and body quantities FRD.  The conversions are the
ones MAVROS makes::

    north = y, east = x, down = -z
    roll_frd = phi, pitch_frd = -theta, yaw_ned = pi/2 - psi   (wrapped to (-pi, pi])
    p_frd = p, q_frd = -q, r_frd = -r

Every other module imports these names; nothing else defines a state index or a frame flip.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

# --------------------------------------------------------------------------- state order
#: Paper eq. 1.  u, v, w are world-frame (ENU) velocities (x' = u); p, q, r body (FLU) rates.
STATE_NAMES: Final[tuple[str, ...]] = (
    "x", "y", "z", "psi", "theta", "phi", "u", "v", "w", "p", "q", "r",
)
STATE_UNITS: Final[tuple[str, ...]] = (
    "m", "m", "m", "rad", "rad", "rad", "m/s", "m/s", "m/s", "rad/s", "rad/s", "rad/s",
)
N_STATE: Final[int] = len(STATE_NAMES)
IX, IY, IZ, IPSI, ITHETA, IPHI, IU, IV, IW, IP, IQ, IR = range(N_STATE)
STATE_INDEX: Final[dict[str, int]] = {n: i for i, n in enumerate(STATE_NAMES)}

#: Paper eq. 2: total thrust (N), left-right thrust difference (N), back-front thrust
#: difference (N, see :mod:`design.vehicle` for the sign), yaw torque (N m).
INPUT_NAMES: Final[tuple[str, ...]] = ("U1", "U2", "U3", "U4")
INPUT_UNITS: Final[tuple[str, ...]] = ("N", "N", "N", "N m")
N_INPUT: Final[int] = len(INPUT_NAMES)

#: Tracked outputs of the integral-comparator (C_t selects these states).
TRACKED_STATES: Final[tuple[str, ...]] = ("x", "y", "z", "psi")
TRACKED_INDEX: Final[tuple[int, ...]] = tuple(STATE_INDEX[n] for n in TRACKED_STATES)

#: Indices of angle states that must be compared modulo 2 pi.
ANGLE_STATES: Final[tuple[int, ...]] = (IPSI, ITHETA, IPHI)

# --------------------------------------------------------------------------- units
GRAVITY_M_S2: Final[float] = 9.81
GAUSS_PER_TESLA: Final[float] = 1.0e4
PA_PER_HPA: Final[float] = 100.0
US_PER_S: Final[int] = 1_000_000
MS_PER_S: Final[int] = 1_000

# International Standard Atmosphere, troposphere (what PX4/ArduPilot use for pressure_alt).
ISA_P0_PA: Final[float] = 101_325.0
ISA_T0_K: Final[float] = 288.15
ISA_LAPSE_K_M: Final[float] = 0.0065
_ISA_EXP: Final[float] = 5.255876  # g M / (R L)


def wrap_pi(angle: float | np.ndarray) -> float | np.ndarray:
    """Wrap an angle (rad) to the half-open interval [-pi, pi)."""
    if isinstance(angle, np.ndarray):
        return (angle + np.pi) % (2.0 * np.pi) - np.pi
    return (float(angle) + math.pi) % (2.0 * math.pi) - math.pi


def state_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a - b`` for state vectors (shape (12,) or (..., 12)), angles wrapped to [-pi, pi)."""
    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    d[..., list(ANGLE_STATES)] = wrap_pi(d[..., list(ANGLE_STATES)])
    return d


def pressure_from_altitude(alt_m: float) -> float:
    """Static pressure (Pa) at geopotential altitude ``alt_m`` (m AMSL), ISA troposphere."""
    return ISA_P0_PA * (1.0 - ISA_LAPSE_K_M * alt_m / ISA_T0_K) ** _ISA_EXP


def altitude_from_pressure(p_pa: float) -> float:
    """Inverse of :func:`pressure_from_altitude`: altitude (m AMSL) from pressure (Pa)."""
    return ISA_T0_K / ISA_LAPSE_K_M * (1.0 - (p_pa / ISA_P0_PA) ** (1.0 / _ISA_EXP))


def temperature_at_altitude(alt_m: float) -> float:
    """ISA temperature (deg C) at ``alt_m`` (m AMSL)."""
    return ISA_T0_K - ISA_LAPSE_K_M * alt_m - 273.15


# --------------------------------------------------------------------------- rotations
def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_world_body(psi: float, theta: float, phi: float) -> np.ndarray:
    """``R`` (3x3) mapping body FLU vectors to world ENU: ``Rz(psi) Ry(theta) Rx(phi)``."""
    cps, sps = math.cos(psi), math.sin(psi)
    cth, sth = math.cos(theta), math.sin(theta)
    cph, sph = math.cos(phi), math.sin(phi)
    return np.array([
        [cps * cth, cps * sth * sph - sps * cph, cps * sth * cph + sps * sph],
        [sps * cth, sps * sth * sph + cps * cph, sps * sth * cph - cps * sph],
        [-sth, cth * sph, cth * cph],
    ])


def euler_zyx_from_rotation(rot: np.ndarray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in rad of a Z-Y-X rotation matrix (any right-handed frame pair)."""
    pitch = -math.asin(max(-1.0, min(1.0, float(rot[2, 0]))))
    roll = math.atan2(float(rot[2, 1]), float(rot[2, 2]))
    yaw = math.atan2(float(rot[1, 0]), float(rot[0, 0]))
    return yaw, pitch, roll


#: ENU <-> NED is a swap of x/y and a flip of z (its own inverse).
T_NED_ENU: Final[np.ndarray] = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: FLU <-> FRD flips y and z (its own inverse).
T_FRD_FLU: Final[np.ndarray] = np.diag([1.0, -1.0, -1.0])


def enu_to_ned(v_enu: np.ndarray) -> np.ndarray:
    """World vector ENU (3,) -> NED (3,): (north, east, down) = (y, x, -z)."""
    v = np.asarray(v_enu, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def ned_to_enu(v_ned: np.ndarray) -> np.ndarray:
    """World vector NED (3,) -> ENU (3,): (east, north, up) = (e, n, -d)."""
    v = np.asarray(v_ned, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def flu_to_frd(v_flu: np.ndarray) -> np.ndarray:
    """Body vector FLU (3,) -> FRD (3,)."""
    v = np.asarray(v_flu, dtype=float)
    return np.array([v[0], -v[1], -v[2]])


frd_to_flu = flu_to_frd  # the flip is its own inverse; two names so call sites read right


def attitude_enu_to_ned(psi: float, theta: float, phi: float) -> tuple[float, float, float]:
    """(psi, theta, phi) ENU/FLU -> (roll, pitch, yaw) FRD w.r.t. NED, in rad, yaw wrapped."""
    return phi, -theta, float(wrap_pi(math.pi / 2.0 - psi))


def attitude_ned_to_enu(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """(roll, pitch, yaw) FRD/NED -> (psi, theta, phi) FLU/ENU, in rad, psi wrapped."""
    return float(wrap_pi(math.pi / 2.0 - yaw)), -pitch, roll


def rates_flu_to_frd(p: float, q: float, r: float) -> tuple[float, float, float]:
    """Body rates FLU -> FRD (rad/s)."""
    return p, -q, -r


rates_frd_to_flu = rates_flu_to_frd  # same flip both ways


# --------------------------------------------------------------------------- magnetometer
#: Default earth field (gauss) in ENU: 0.2 G north, 0.43 G down (mid-latitude Europe).
DEFAULT_EARTH_FIELD_ENU_G: Final[tuple[float, float, float]] = (0.0, 0.2, -0.43)


def heading_from_mag(mag_flu: np.ndarray, theta: float, phi: float,
                     earth_field_enu: np.ndarray | tuple[float, float, float]
                     = DEFAULT_EARTH_FIELD_ENU_G) -> float:
    """Tilt-compensated yaw ``psi`` (rad, ENU, wrapped) from a body-FLU magnetometer vector.

    Levels the measured field with the (measured) pitch and roll, then compares its
    horizontal direction with the horizontal direction of ``earth_field_enu``.
    """
    # level = Ry(theta) Rx(phi) m, the body vector expressed in the yaw-only frame, written
    # out in scalars (only its horizontal components are needed; called once per tick).
    m0, m1, m2 = float(mag_flu[0]), float(mag_flu[1]), float(mag_flu[2])
    cph, sph = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    level_y = cph * m1 - sph * m2
    level_x = cth * m0 + sth * (sph * m1 + cph * m2)
    beta = math.atan2(float(earth_field_enu[1]), float(earth_field_enu[0]))
    return (beta - math.atan2(level_y, level_x) + math.pi) % (2.0 * math.pi) - math.pi
