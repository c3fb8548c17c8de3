"""Each fault changes exactly its channel(s), exactly inside its window, never the truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from design.conventions import altitude_from_pressure, heading_from_mag
from shared.channels import MESSAGES, RAW_INDEX, RAW_NAMES, TARGETS
from plant_sim.physics import hover_command
from shared.scenario import parse_scenario
from plant_sim.session import PlantSession
from plant_sim.testing import scenario_text

START, END, DURATION = 0.2, 0.4, 0.6
STATE = "[0.3, -0.4, 2.0, 0.7, 0.05, -0.04, 0.2, -0.1, 0.1, 0.02, -0.03, 0.04]"


def _run(fault: str | None, rates: str = "") -> list:
    extra = rates + ("" if fault is None else f"[[fault]]\n{fault}\n")
    sc = parse_scenario(scenario_text(duration_s=DURATION, state=STATE, extra=extra))
    s = PlantSession(sc)
    h = hover_command(sc.airframe)
    out = []
    while not s.done:
        sset = s.tick()
        out.append((sset, s.plant.x))
        s.apply(h)
    return out


def _fault(sensor: str, kind: str, params: str, end: bool = True) -> str:
    return (f'sensor = "{sensor}"\nkind = "{kind}"\nstart_s = {START}\n'
            + (f"end_s = {END}\n" if end else "") + params)


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def _diff(base: list, faulty: list) -> tuple[set[int], set[int], list[tuple[int, bool, bool]]]:
    """Raw channels that differ, ticks where they differ, per-tick (message presence) changes."""
    chans, ticks, msgs = set(), set(), []
    for k, ((b, xb), (f, xf)) in enumerate(zip(base, faulty)):
        assert np.array_equal(xb, xf), "a fault touched the true state"
        assert b.ideal == f.ideal
        for i, (vb, vf) in enumerate(zip(b.sent, f.sent)):
            if not _same(vb, vf):
                chans.add(i)
                ticks.add(k)
        for j, m in enumerate(MESSAGES):
            pb, pf = getattr(b, m) is not None, getattr(f, m) is not None
            if pb != pf:
                ticks.add(k)
                msgs.append((k, pb, pf))
        if b.highres_imu is not None and f.highres_imu is not None and \
                b.highres_imu.fields_updated != f.highres_imu.fields_updated:
            ticks.add(k)
    return chans, ticks, msgs


TICK = 0.004
WINDOW = set(range(round(START / TICK), round(END / TICK)))

CASES = [
    ("y", "bias", "magnitude = 0.5\n"),
    ("x", "drift", "rate = 2.0\n"),
    ("y", "sinusoid", "amplitude = 0.5\nfrequency_hz = 1.0\n"),
    ("z", "stuck", ""),
    ("psi", "stuck", "value = 0.3\n"),
    ("u", "noise", "sigma = 0.3\n"),
    ("theta", "scale", "factor = 2.0\n"),
    ("accel_z", "spikes", "probability = 0.5\nmagnitude = 5.0\n"),
    ("gyro_x", "garbage", ""),
    ("mag_y", "garbage", "low = -0.5\nhigh = 0.5\n"),
    ("x", "dropout", ""),
    ("mag_x", "dropout", ""),
    ("w", "slow", "rate_hz = 25\n"),
    ("pressure", "slow", "rate_hz = 10\n"),
    ("v", "delayed", "delay_s = 0.02\n"),
    ("temperature", "intermittent", "period_s = 0.08\nduty = 0.5\n"),
    ("rollspeed", "bias", "magnitude = 0.1\n"),
    ("p", "bias", "magnitude = 0.1\n"),
    ("q", "bias", "magnitude = 0.1\n"),
    ("r", "drift", "rate = 0.5\n"),
    ("z_baro", "bias", "magnitude = 1.0\n"),
    ("psi_mag", "bias", "magnitude = 0.3\n"),
    ("mag", "scale", "factor = 1.5\n"),
    ("position", "noise", "sigma = 0.2\n"),
]


@pytest.mark.parametrize("sensor,kind,params", CASES, ids=[f"{c[0]}-{c[1]}" for c in CASES])
def test_fault_changes_exactly_its_channel_inside_its_window(sensor: str, kind: str,
                                                             params: str) -> None:
    base = _run(None)
    faulty = _run(_fault(sensor, kind, params))
    chans, ticks, msgs = _diff(base, faulty)
    assert not msgs, "a field-level fault must not suppress whole messages"
    allowed = set(TARGETS[sensor].channels)
    assert chans and chans <= allowed, (sorted(RAW_NAMES[i] for i in chans))
    assert ticks and ticks <= WINDOW, sorted(set(ticks) - WINDOW)
    if kind not in ("spikes", "slow", "intermittent"):
        # Continuous faults act on every tick of the window (sent values); a ramp, a
        # sinusoid (phase 0) and a frozen value equal the healthy value at the onset itself.
        onset_is_zero = kind in ("drift", "sinusoid") or (kind == "stuck" and "value" not in params)
        assert ticks == (WINDOW - {min(WINDOW)} if onset_is_zero else WINDOW)


def test_fault_magnitudes_and_frames() -> None:
    base = _run(None)
    k = int(START / TICK) + 3

    def sent(run: list, name: str) -> float:
        return run[k][0].sent[RAW_INDEX[name]]

    # x acts in ENU before the conversion: LOCAL_POSITION_NED.y (east) moves by +0.5.
    f = _run(_fault("x", "bias", "magnitude = 0.5\n"))
    assert f[k][0].local_position_ned.y - base[k][0].local_position_ned.y == pytest.approx(0.5)
    # z bias +0.5 m (up): NED z (down) moves by -0.5.
    f = _run(_fault("z", "bias", "magnitude = 0.5\n"))
    assert f[k][0].local_position_ned.z - base[k][0].local_position_ned.z == pytest.approx(-0.5)
    # q (FLU) +0.1 -> ygyro (FRD) -0.1; p -> xgyro +0.1
    f = _run(_fault("q", "bias", "magnitude = 0.1\n"))
    assert sent(f, "gyro_y") - sent(base, "gyro_y") == pytest.approx(-0.1)
    f = _run(_fault("p", "bias", "magnitude = 0.1\n"))
    assert sent(f, "gyro_x") - sent(base, "gyro_x") == pytest.approx(0.1)
    # z_baro +1 m: pressure_alt +1 m, abs_pressure consistent with it
    f = _run(_fault("z_baro", "bias", "magnitude = 1.0\n"))
    ib, if_ = base[k][0].highres_imu, f[k][0].highres_imu
    assert if_.pressure_alt - ib.pressure_alt == pytest.approx(1.0, abs=1e-6)
    assert altitude_from_pressure(if_.abs_pressure * 100) == pytest.approx(if_.pressure_alt)
    # psi_mag +0.3 rad: tilt-compensated heading of the sent field moves by 0.3
    f = _run(_fault("psi_mag", "bias", "magnitude = 0.3\n"))
    th, ph = base[k][1][4], base[k][1][5]

    def heading(run: list) -> float:
        i = run[k][0].highres_imu
        return heading_from_mag(np.array([i.xmag, -i.ymag, -i.zmag]), th, ph)

    assert math.remainder(heading(f) - heading(base) - 0.3, 2 * math.pi) == pytest.approx(0, abs=1e-9)
    # sinusoid: amplitude sin(2 pi f (t - start))
    f = _run(_fault("y", "sinusoid", "amplitude = 0.5\nfrequency_hz = 1.0\n"))
    tau = k * TICK - START
    assert sent(f, "y") - sent(base, "y") == pytest.approx(0.5 * math.sin(2 * math.pi * tau))
    # stuck: the value at onset, for the whole window
    f = _run(_fault("z", "stuck", ""))
    k0 = round(START / TICK)
    assert all(f[j][0].sent[RAW_INDEX["z"]] == base[k0][0].sent[RAW_INDEX["z"]]
               for j in range(k0, round(END / TICK)))
    # dropout in LOCAL_POSITION_NED: NaN; in HIGHRES_IMU: last value held, bits clear
    f = _run(_fault("x", "dropout", ""))
    assert math.isnan(f[k][0].local_position_ned.y)
    f = _run(_fault("mag_x", "dropout", ""))
    assert f[k][0].highres_imu.fields_updated & 64 == 0
    assert f[k][0].highres_imu.xmag == base[k0 - 1][0].highres_imu.xmag
    assert f[k][0].highres_imu.fields_updated & 128   # mag_y unaffected
    # delayed by 5 ticks
    f = _run(_fault("v", "delayed", "delay_s = 0.02\n"))
    assert sent(f, "v") == base[k - 5][0].sent[RAW_INDEX["v"]]


MESSAGE_CASES = [
    ("highres_imu", "dropout", ""),
    ("attitude", "slow", "rate_hz = 25\n"),
    ("local_position_ned", "intermittent", "period_s = 0.04\nduty = 0.2\n"),
]


@pytest.mark.parametrize("sensor,kind,params", MESSAGE_CASES, ids=[c[0] + "-" + c[1] for c in MESSAGE_CASES])
def test_message_faults_suppress_only_their_message_inside_the_window(
        sensor: str, kind: str, params: str) -> None:
    base = _run(None)
    faulty = _run(_fault(sensor, kind, params))
    for k, ((b, _), (f, _)) in enumerate(zip(base, faulty)):
        for m in MESSAGES:
            if m != sensor or k not in WINDOW:
                assert (getattr(f, m) is None) == (getattr(b, m) is None), (k, m)
                if m != sensor and getattr(b, m) is not None:
                    assert getattr(f, m) == getattr(b, m)
    dropped = [k for k, (f, _) in enumerate(faulty) if getattr(f, sensor) is None]
    assert dropped and set(dropped) <= WINDOW
    if kind == "slow":
        assert len(dropped) == len(WINDOW) * 9 // 10     # 250 Hz -> 25 Hz
    if kind == "intermittent":
        assert len(dropped) == len(WINDOW) // 5          # off 20 % of each period


def test_message_delayed_delays_payload_not_stamp() -> None:
    base = _run(None)
    f = _run(_fault("attitude", "delayed", "delay_s = 0.012\n"))
    k = int(START / TICK) + 4
    assert f[k][0].attitude.time_boot_ms == base[k][0].attitude.time_boot_ms
    assert f[k][0].attitude[1:] == base[k - 3][0].attitude[1:]


def test_fault_without_end_lasts_to_the_end_and_is_logged() -> None:
    faulty = _run(_fault("z", "bias", "magnitude = 0.5\n", end=False))
    k0 = round(START / TICK)
    assert [f.faults_active[0] for f, _ in faulty] == [0] * k0 + [1] * (len(faulty) - k0)


def test_faults_apply_in_file_order() -> None:
    two = _run(_fault("y", "bias", "magnitude = 1.0\n") + "\n[[fault]]\n"
               + _fault("y", "scale", "factor = 2.0\n"))
    base = _run(None)
    k = int(START / TICK) + 1
    i = RAW_INDEX["y"]
    assert two[k][0].sent[i] == pytest.approx((base[k][0].sent[i] + 1.0) * 2.0)
