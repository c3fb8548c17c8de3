"""Measured channels: what the companion assembles from MAVLink, in the order the gains use.

A *channel* is one scalar measurement of one state.  A *sensor* is the unit that can fail:
the paper's four monitored sensors are ``x``, ``y``, ``z`` (the position fields of
LOCAL_POSITION_NED) and ``psi`` (the yaw of ATTITUDE).  The redundant sources that keep the
GOS observers observable when one of those is dropped are the barometer (``z_baro``, from
HIGHRES_IMU.pressure_alt) and the magnetometer heading (``psi_mag``, tilt-compensated from
HIGHRES_IMU.x/y/zmag).  x and y have no second source.  Every unit (also attitude,
velocity, gyro, baro, mag) gets its own GOS observer when the design's isolability
analysis (:mod:`design.isolability`) says it can.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from design.conventions import N_STATE, STATE_INDEX


@dataclass(frozen=True)
class Channel:
    """One scalar measurement of one state."""

    name: str
    state: str           # which state it measures (STATE_NAMES)
    sensor: str          # the failure unit it belongs to
    source: str          # MAVLink message and field(s) it comes from
    noise_std: float     # default 1-sigma noise, state units (design and thresholds)


CHANNELS: tuple[Channel, ...] = (
    Channel("x", "x", "x", "LOCAL_POSITION_NED.y (east)", 0.02),
    Channel("y", "y", "y", "LOCAL_POSITION_NED.x (north)", 0.02),
    Channel("z", "z", "z", "LOCAL_POSITION_NED.z (-down)", 0.02),
    Channel("psi", "psi", "psi", "ATTITUDE.yaw", 0.005),
    Channel("theta", "theta", "attitude", "ATTITUDE.pitch", 0.005),
    Channel("phi", "phi", "attitude", "ATTITUDE.roll", 0.005),
    Channel("u", "u", "velocity", "LOCAL_POSITION_NED.vy", 0.02),
    Channel("v", "v", "velocity", "LOCAL_POSITION_NED.vx", 0.02),
    Channel("w", "w", "velocity", "LOCAL_POSITION_NED.vz", 0.02),
    Channel("p", "p", "gyro", "HIGHRES_IMU.xgyro", 0.005),
    Channel("q", "q", "gyro", "HIGHRES_IMU.ygyro", 0.005),
    Channel("r", "r", "gyro", "HIGHRES_IMU.zgyro", 0.005),
    Channel("z_baro", "z", "baro", "HIGHRES_IMU.pressure_alt", 0.1),
    Channel("psi_mag", "psi", "mag", "HIGHRES_IMU.x/y/zmag", 0.02),
)
CHANNEL_NAMES: tuple[str, ...] = tuple(c.name for c in CHANNELS)
CHANNEL_INDEX: dict[str, int] = {c.name: i for i, c in enumerate(CHANNELS)}
N_CHANNEL: int = len(CHANNELS)

#: The paper's four monitored sensors, in the paper's numbering (sensor 1..4): the mode
#: ``python -m design --monitored x,y,z,psi``.  The design's own default
#: (``DesignOptions.monitored_sensors = None``) is every failure unit that can have a GOS
#: observer (:func:`design.isolability.analyse`).
PAPER_MONITORED_SENSORS: tuple[str, ...] = ("x", "y", "z", "psi")
#: The paper's four (kept for callers that build a bank by hand, e.g. the test fixtures);
#: the design itself monitors every unit that passes the isolability analysis.
DEFAULT_MONITORED_SENSORS: tuple[str, ...] = PAPER_MONITORED_SENSORS
#: The paper's own output set (used to show why the GOS bank needs more).
PAPER_OUTPUT_CHANNELS: tuple[str, ...] = ("x", "y", "z", "psi")


def sensors() -> tuple[str, ...]:
    """Every failure unit, in first-appearance order."""
    return tuple(dict.fromkeys(c.sensor for c in CHANNELS))


def output_matrix(channel_names: tuple[str, ...] | list[str] = CHANNEL_NAMES) -> np.ndarray:
    """C (p x 12): row k selects the state that channel ``channel_names[k]`` measures."""
    C = np.zeros((len(channel_names), N_STATE))
    for k, name in enumerate(channel_names):
        C[k, STATE_INDEX[CHANNELS[CHANNEL_INDEX[name]].state]] = 1.0
    return C


def channels_without(sensor: str | None,
                     base: tuple[str, ...] | list[str] = CHANNEL_NAMES) -> tuple[str, ...]:
    """The channels of ``base`` that do not belong to ``sensor`` (None: all of them)."""
    if sensor is not None and sensor not in sensors():
        raise ValueError(f"unknown sensor '{sensor}'; sensors are {sensors()}")
    return tuple(n for n in base if CHANNELS[CHANNEL_INDEX[n]].sensor != sensor)
