"""Sensor models: what goes on the wire (encoded and decoded with pymavlink) vs the truth."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2

from design.conventions import (
    GRAVITY_M_S2,
    altitude_from_pressure,
    heading_from_mag,
    pressure_from_altitude,
    rotation_world_body,
    temperature_at_altitude,
)
from plant_sim.link import encode_set
from plant_sim.physics import hover_command
from plant_sim.session import PlantSession
from plant_sim.testing import scenario_text
from shared.scenario import parse_scenario

K = 5.0  # tolerance in sigmas


class _Sink:
    def write(self, b: bytes) -> None:
        pass


def _wire(sset) -> dict[str, object]:
    """Encode a sensor set with the plant's encoder, decode it with a separate pymavlink parser."""
    tx = mavlink2.MAVLink(_Sink(), 1, 1)
    rx = mavlink2.MAVLink(_Sink(), 255, 0)
    data = b"".join(m.pack(tx) for m in encode_set(tx, sset))
    msgs = rx.parse_buffer(data)
    assert [m.get_type() for m in msgs] == ["LOCAL_POSITION_NED", "ATTITUDE", "HIGHRES_IMU",
                                            "SYSTEM_TIME"]
    return {m.get_type(): m for m in msgs}


STATE = [1.0, -2.0, 3.0, 2.5, 0.1, -0.2, 0.3, -0.4, 0.5, 0.05, -0.06, 0.07]


@pytest.mark.parametrize("home_alt", [0.0, 350.0])
def test_decoded_mavlink_matches_truth_field_by_field(home_alt: float) -> None:
    sc = parse_scenario(scenario_text(state=str(STATE), duration_s=0.1,
                                      extra=f"[site]\nhome_alt_m = {home_alt}\n"))
    s = PlantSession(sc)
    sset = s.tick()
    m = _wire(sset)
    x, y, z, psi, th, ph, u, v, w, p, q, r = STATE
    n = sc.noise
    lpn, att, imu, st = m["LOCAL_POSITION_NED"], m["ATTITUDE"], m["HIGHRES_IMU"], m["SYSTEM_TIME"]
    # Times: simulation time
    assert lpn.time_boot_ms == att.time_boot_ms == st.time_boot_ms == 0 and imu.time_usec == 0
    # LOCAL_POSITION_NED: north = y, east = x, down = -z
    tol = K * n["position"]
    assert lpn.x == pytest.approx(y, abs=tol) and lpn.y == pytest.approx(x, abs=tol)
    assert lpn.z == pytest.approx(-z, abs=tol)
    tol = K * n["velocity"]
    assert lpn.vx == pytest.approx(v, abs=tol) and lpn.vy == pytest.approx(u, abs=tol)
    assert lpn.vz == pytest.approx(-w, abs=tol)
    # ATTITUDE: roll = phi, pitch = -theta, yaw = pi/2 - psi (wrapped); rates FRD
    tol = K * n["attitude"]
    assert att.roll == pytest.approx(ph, abs=tol) and att.pitch == pytest.approx(-th, abs=tol)
    assert math.remainder(att.yaw - (math.pi / 2 - psi), 2 * math.pi) == pytest.approx(0, abs=tol)
    assert -math.pi <= att.yaw < math.pi
    tol = K * n["attitude_rates"]
    assert (att.rollspeed, att.pitchspeed, att.yawspeed) == pytest.approx((p, -q, -r), abs=tol)
    # HIGHRES_IMU gyro FRD
    tol = K * n["gyro"]
    assert (imu.xgyro, imu.ygyro, imu.zgyro) == pytest.approx((p, -q, -r), abs=tol)
    # Accelerometer: specific force in FRD; at this instant U = hover thrust (paper, no drag)
    f_flu = np.array([0.0, 0.0, GRAVITY_M_S2 * 1.0])     # U1 / m = g
    tol = K * n["accel"]
    assert (imu.xacc, imu.yacc, imu.zacc) == pytest.approx((f_flu[0], -f_flu[1], -f_flu[2]), abs=tol)
    # Magnetometer: earth field rotated into the body, FRD, gauss
    b_flu = rotation_world_body(psi, th, ph).T @ np.array(sc.earth_field_enu_gauss)
    tol = K * n["mag"]
    assert (imu.xmag, imu.ymag, imu.zmag) == pytest.approx((b_flu[0], -b_flu[1], -b_flu[2]), abs=tol)
    m_flu = np.array([imu.xmag, -imu.ymag, -imu.zmag])
    assert math.remainder(heading_from_mag(m_flu, th, ph) - psi, 2 * math.pi) == pytest.approx(0, abs=0.05)
    # Barometer: hPa, and pressure_alt = home_alt + z (m AMSL)
    p_pa = pressure_from_altitude(home_alt + z)
    assert imu.abs_pressure == pytest.approx(p_pa / 100.0, abs=K * n["baro_pressure"] / 100.0)
    assert imu.pressure_alt == pytest.approx(home_alt + z, abs=0.5)
    assert imu.pressure_alt == pytest.approx(altitude_from_pressure(imu.abs_pressure * 100), abs=0.02)
    assert imu.temperature == pytest.approx(temperature_at_altitude(home_alt + z), abs=K * n["temperature"])
    assert imu.diff_pressure == 0.0
    # Every field but diff_pressure was refreshed
    assert imu.fields_updated == 0x1FFF & ~1024


def test_hover_accelerometer_reads_minus_g_in_frd() -> None:
    sc = parse_scenario(scenario_text(noise=False, duration_s=0.1))
    s = PlantSession(sc)
    imu = s.tick().highres_imu
    assert imu.zacc == pytest.approx(-GRAVITY_M_S2) and imu.xacc == imu.yacc == 0.0


def test_times_advance_with_simulation() -> None:
    sc = parse_scenario(scenario_text(noise=False, duration_s=0.1))
    s = PlantSession(sc)
    h = hover_command(sc.airframe)
    stamps = []
    while not s.done:
        sset = s.tick()
        stamps.append((sset.t_us, sset.highres_imu.time_usec, sset.attitude.time_boot_ms,
                       sset.local_position_ned.time_boot_ms))
        s.apply(h)
    assert len(stamps) == 25
    for k, (t, tu, ta, tl) in enumerate(stamps):
        assert t == tu == 4000 * k and ta == tl == 4 * k


def test_fields_updated_is_honest_for_slower_mag_and_baro() -> None:
    sc = parse_scenario(scenario_text(duration_s=0.1, extra=(
        "[rates]\nmag = 50\nbaro = 125\nattitude = 125\n")))
    s = PlantSession(sc)
    h = hover_command(sc.airframe)
    seen = []
    while not s.done:
        sset = s.tick()
        seen.append((sset.highres_imu, sset.attitude))
        s.apply(h)
    imu_only = 1 | 2 | 4 | 8 | 16 | 32
    mag_bits, baro_bits = 64 | 128 | 256, 512 | 2048 | 4096
    for k, (imu, att) in enumerate(seen):
        want = imu_only | (mag_bits if k % 5 == 0 else 0) | (baro_bits if k % 2 == 0 else 0)
        assert imu.fields_updated == want, k
        assert (att is not None) == (k % 2 == 0)
    # Between refreshes the mag fields repeat the last value (bits clear).
    assert seen[1][0].xmag == seen[0][0].xmag and seen[5][0].xmag != seen[4][0].xmag


def test_noise_streams_do_not_depend_on_the_faults() -> None:
    # The same seed with and without a fault: outside its window, and on other channels
    # inside it, everything sent is bit-identical (the noise and the faults draw from
    # independent streams), and the faulty channel differs inside the window.
    fault = ('[[fault]]\nsensor = "x"\nkind = "delayed"\nstart_s = 0.2\nend_s = 0.3\n'
             'delay_s = 0.008\n')
    runs = []
    for extra in ("", fault):
        sc = parse_scenario(scenario_text(duration_s=0.5, extra=extra))
        s = PlantSession(sc)
        h = hover_command(sc.airframe)
        sets = []
        while not s.done:
            sets.append(s.tick())
            s.apply(h)
        runs.append(sets)
    for a, b in zip(*runs):
        assert a.ideal == b.ideal
        inside = 200_000 <= a.t_us < 300_000
        same = [i for i in range(len(a.sent)) if not (inside and i == 0)]
        assert [a.sent[i] for i in same] == [b.sent[i] for i in same], a.tick
        assert a.highres_imu == b.highres_imu and a.attitude == b.attitude
    assert any(a.sent[0] != b.sent[0] for a, b in zip(*runs))
