"""Physics of the plant by known answers: RK4 order, hover, free fall, torque signs, motors,
disturbance, frames."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from design.conventions import (
    DEFAULT_EARTH_FIELD_ENU_G,
    IP,
    IQ,
    IR,
    IU,
    IV,
    IW,
    IX,
    IY,
    IZ,
    attitude_enu_to_ned,
    attitude_ned_to_enu,
    enu_to_ned,
    flu_to_frd,
    frd_to_flu,
    ned_to_enu,
    rates_flu_to_frd,
    rates_frd_to_flu,
)
from design.vehicle import load_airframe
from plant_sim.errors import CommandError
from plant_sim.physics import (
    DisturbanceGenerator,
    Plant,
    hover_command,
    validate_command,
)
from plant_sim.session import PlantSession
from plant_sim.testing import scenario_text
from shared.scenario import DisturbanceSpec, parse_scenario

PAPER = load_airframe("paper")
SMALL = load_airframe("small_quad")


def _drag_decay_error(dt: float, t_end: float = 1.0) -> float:
    """|x(t_end) - exact| of the compiled plant on ``u' = -k u``, ``x' = u`` (level hover).

    An airframe with linear drag ``k = kx / m = 2 /s`` (no lag), at hover thrust and level,
    starting with u = 1 m/s: ``u(t) = exp(-k t)``, ``x(t) = (1 - exp(-k t)) / k``.
    """
    k = 2.0
    af = dataclasses.replace(PAPER, linear_drag_N_s_m=(k * PAPER.mass_kg, 0.0, 0.0))
    x0 = np.zeros(12)
    x0[IU] = 1.0
    p = Plant(af, x0, dt)
    p.set_command(hover_command(af))
    for _ in range(round(t_end / dt)):
        p.step()
    return abs(p.x[IX] - (1.0 - math.exp(-k * t_end)) / k)


def test_rk4_global_error_is_fourth_order() -> None:
    # Halving dt divides the global error of RK4 by 2^4 = 16 (to within 10 % here).
    e = [_drag_decay_error(dt) for dt in (0.1, 0.05, 0.025)]
    assert e[0] > 1e-8      # far above rounding
    for a, b in itertools.pairwise(e):
        assert 16 * 0.9 < a / b < 16 * 1.1, e


def test_frame_conversions_round_trip() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        v = rng.normal(size=3)
        assert np.allclose(ned_to_enu(enu_to_ned(v)), v)
        assert np.allclose(frd_to_flu(flu_to_frd(v)), v)
        assert np.allclose(rates_frd_to_flu(*rates_flu_to_frd(*v)), v)
        psi, th, ph = rng.uniform(-3, 3), rng.uniform(-1.4, 1.4), rng.uniform(-3, 3)
        back = attitude_ned_to_enu(*attitude_enu_to_ned(psi, th, ph))
        assert math.isclose(math.remainder(back[0] - psi, 2 * math.pi), 0.0, abs_tol=1e-12)
        assert back[1:] == pytest.approx((th, ph))
    # east = x, north = y, down = -z
    assert list(enu_to_ned(np.array([1.0, 2.0, 3.0]))) == [2.0, 1.0, -3.0]


def test_hover_at_trim_thrust_holds_position() -> None:
    x0 = [0.2, 0.5, 1.0, 1.2217, 0, 0, 0, 0, 0, 0, 0, 0]
    for af in (PAPER, SMALL):
        p = Plant(af, x0, 1e-3)
        for _ in range(2000):       # 2 s
            p.step(hover_command(af))
        assert np.allclose(p.x, x0, atol=1e-9), af.name


def test_free_fall_accelerates_at_g() -> None:
    p = Plant(PAPER, np.zeros(12), 1e-3)
    for _ in range(1000):           # 1 s, motors off (instantly: the paper has no lag)
        p.step([0.0, 0.0, 0.0, 0.0])
    g = PAPER.gravity_m_s2
    assert p.x[IW] == pytest.approx(-g, rel=1e-9)
    assert p.x[IZ] == pytest.approx(-0.5 * g, rel=1e-6)
    assert p.x[IX] == p.x[IY] == 0.0


def _torque_session(delta: tuple[float, float, float, float]) -> tuple[np.ndarray, object]:
    sc = parse_scenario(scenario_text(noise=False, duration_s=0.2,
                                      state="[0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0]"))
    s = PlantSession(sc)
    h = np.array(hover_command(sc.airframe))
    for _ in range(10):
        s.tick()
        s.apply(h + np.array(delta))
    return s.plant.x, s.tick().attitude


def test_roll_torque_sign_flu_and_frd() -> None:
    # Motor 2 (left) up, motor 1 (right) down: U2 = F_left - F_right > 0 -> left side up.
    x, att = _torque_session((-0.05, 0.05, 0.0, 0.0))
    assert x[IP] > 0                       # FLU: positive p raises the left side
    assert att.rollspeed > 0               # FRD: rolling right (left side up) is positive
    assert att.roll > 0 and x[5] > 0
    assert abs(x[IQ]) < 1e-12 and abs(x[IR]) < 1e-12


def test_pitch_and_yaw_torque_signs() -> None:
    # Back motor up, front down: U3 = F_back - F_front > 0 -> q > 0 (nose down in FLU).
    x, att = _torque_session((0.0, 0.0, -0.05, 0.05))
    assert x[IQ] > 0 and att.pitchspeed < 0 and att.pitch < 0   # FRD: nose down is negative
    # CW motors (3, 4) up, CCW (1, 2) down: U4 > 0 -> r > 0 (yaw left, CCW from above).
    x, att = _torque_session((-0.05, -0.05, 0.05, 0.05))
    assert x[IR] > 0 and att.yawspeed < 0


def test_motor_lag_and_saturation() -> None:
    tau = SMALL.motor_time_constant_s
    p = Plant(SMALL, np.zeros(12), 1e-3)
    hover = SMALL.hover_thrust_N / 4
    n = round(tau / 1e-3)
    for _ in range(n):
        p.step([1.0, 1.0, 1.0, 1.0])
    expect = SMALL.thrust_max_per_motor_N + (hover - SMALL.thrust_max_per_motor_N) * math.exp(-1)
    assert p.thrust_N == pytest.approx([expect] * 4, rel=1e-9)
    # Limits: commands above 1 are refused for a saturating airframe, fine for the paper's.
    with pytest.raises(CommandError):
        validate_command([1.2, 0.5, 0.5, 0.5], SMALL)
    with pytest.raises(CommandError):
        validate_command([float("nan"), 0.5, 0.5, 0.5], PAPER)
    with pytest.raises(CommandError):
        validate_command([-0.1, 0.5, 0.5, 0.5], SMALL)
    # The paper airframe ignores saturation: its inputs are unconstrained, so any finite
    # command goes, even a negative "thrust" (agreed with the companion, commit 27a42d4).
    assert validate_command([1.5, -0.1, 0.5, 0.5], PAPER)[:2] == (1.5, -0.1)
    # The idle thrust floor of small_quad applies to a zero command.
    p.set_command([0.0] * 4)
    assert p.thrust_cmd_N == pytest.approx([SMALL.thrust_min_per_motor_N] * 4)


def test_paper_disturbance_enters_x_only_and_is_bounded() -> None:
    sc = parse_scenario(scenario_text(noise=False, duration_s=1.0, extra=(
        '[disturbance]\nkind = "uniform"\namplitude = 0.5\nrate_hz = 1000\nmatrix = "paper"\n')))
    s = PlantSession(sc)
    h = hover_command(sc.airframe)
    ds = []
    for _ in range(sc.n_ticks):
        s.tick()
        s.apply(h)
        ds.append(s.disturbance.d[0])
    x = s.plant.x
    assert x[IX] != pytest.approx(0.2)                  # x moved (x' = u + d)
    assert x[IY] == 0.5 and x[IU] == 0.0 and x[IV] == 0.0 and x[IW] == 0.0
    assert max(abs(d) for d in ds) <= 0.5 and np.std(ds) > 0.2


def test_gauss_markov_disturbance_statistics() -> None:
    spec = DisturbanceSpec(kind="gaussian", amplitude=0.3, rate_hz=100,
                           matrix=(tuple([0.0] * 6 + [1.0] + [0.0] * 5),), matrix_name="custom",
                           correlation_time_s=0.5)
    g = DisturbanceGenerator(spec, 1000, np.random.default_rng(1))
    d = []
    for k in range(200_000):
        rd = g.at_step(k)
        if k % 10 == 0:
            d.append(rd[IU])
    d = np.array(d)
    assert np.std(d) == pytest.approx(0.3, rel=0.15)
    lag = int(0.5 * 100)  # one correlation time: autocorrelation ~ 1/e
    rho = np.corrcoef(d[:-lag], d[lag:])[0, 1]
    assert rho == pytest.approx(math.exp(-1), abs=0.12)
    assert DEFAULT_EARTH_FIELD_ENU_G[1] > 0   # (sanity: the module constant is what we use)


def test_validate_command_edges() -> None:
    # The combined fast check must accept and refuse exactly what the per-motor rule does.
    inf, nan = float("inf"), float("nan")
    assert validate_command([0.0, 1.0, 0.5, 1.0], SMALL) == (0.0, 1.0, 0.5, 1.0)
    assert validate_command(np.array([0.1, 0.2, 0.3, 0.4, 9.0]), SMALL) == (0.1, 0.2, 0.3, 0.4)
    for bad in ([1.0000001, 0.5, 0.5, 0.5], [0.5, 0.5, 0.5, nan], [0.5, inf, 0.5, 0.5],
                [0.5, 0.5, -1e-300, 0.5]):
        with pytest.raises(CommandError, match=f"motor {next(i for i, v in enumerate(bad) if not 0 <= v <= 1) + 1}"):
            validate_command(bad, SMALL)
    assert validate_command([-3.0, 7.0, 0.0, 1e6], PAPER) == (-3.0, 7.0, 0.0, 1e6)
    for bad in ([0.5, -inf, 0.5, 0.5], [0.5, 0.5, 0.5, nan]):
        with pytest.raises(CommandError):
            validate_command(bad, PAPER)
    with pytest.raises(CommandError, match="need 4"):
        validate_command([0.5, 0.5, 0.5], PAPER)
