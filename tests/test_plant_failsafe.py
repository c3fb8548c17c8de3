"""The plant's failsafe controller and ground plane: known answers, in process (no sockets).

plant_sim/failsafe.py flies the vehicle from its true state (attitude PD, altitude hold,
controlled descent, motors at minimum after touchdown); plant_sim/kernels.py's ground plane
stops it at the ground.  Driven here through :class:`plant_sim.session.PlantSession` tick by
tick, as :func:`plant_sim.link.run_realtime` drives them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_sim import failsafe as fsm
from plant_sim import kernels
from plant_sim.link import FailsafeConfig
from plant_sim.physics import Plant, hover_command
from plant_sim.session import PlantSession
from shared.errors import ScenarioError
from shared.scenario import load_scenario, parse_scenario, scenario_path

SCENARIOS = {"paper": "paper-fault-free", "small_quad": "realistic"}


def _session(airframe: str, ground_z: float | None, seconds: float = 30.0) -> PlantSession:
    s = PlantSession(load_scenario(SCENARIOS[airframe]).with_overrides(seconds), record=False)
    s.plant.set_ground(ground_z)
    return s


def _fly(s: PlantSession, cfg: FailsafeConfig, seconds: float, x0: dict[int, float] | None = None
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Failsafe from t = 0 for ``seconds``: (t (n,), states (n, 12) after each tick, phases)."""
    if x0:
        x = s.plant.x
        for i, v in x0.items():
            x[i] = v
        s.plant.x = x
    fs = cfg.controller(s)
    dt = s.tick_us * 1e-6
    n = round(seconds / dt)
    ts, xs, ph = np.empty(n), np.empty((n, 12)), np.empty(n, dtype=int)
    for k in range(n):
        s.tick()
        cmd, phase = fs.step_plant(s.plant, k * dt)
        s.apply(cmd, 2 + phase)
        ts[k], xs[k], ph[k] = (k + 1) * dt, s.plant.x, phase
    return ts, xs, ph


@pytest.mark.parametrize("airframe", ["paper", "small_quad"])
def test_attitude_error_decays_and_altitude_is_held(airframe: str) -> None:
    s = _session(airframe, -10.0)
    # Entry tilted and turning: phi 0.2, theta -0.15 rad, rates 0.1 rad/s, sinking 0.3 m/s.
    t, x, ph = _fly(s, FailsafeConfig(hold_s=6.0), 6.0,
                    {5: 0.2, 4: -0.15, 9: 0.1, 10: -0.1, 11: 0.05, 8: -0.3})
    tilt = np.maximum(np.abs(x[:, 4]), np.abs(x[:, 5]))
    assert (ph == fsm.PHASE_HOLD).all()
    # Critically damped PD (+ the velocity damping's small tilt references): no overshoot
    # past the entry tilt, then only the small tilt (< 0.06 rad) that brakes the horizontal
    # velocity the entry tilt gave (and, small_quad, leans into the realistic scenario's wind).
    assert tilt.max() <= 0.2 + 0.02
    assert tilt[t > 4.0].max() < 0.06
    # psi held at its entry value (1.2217 rad): the entry yaw rate (0.05 rad/s) turns it by
    # at most 0.08 rad (paper's yaw loop: 0.47 rad/s, its yaw authority is tiny), then back.
    assert np.abs(x[:, 3] - 1.2217).max() < 0.08
    assert abs(x[-1, 3] - 1.2217) < 0.04
    # Altitude hold: the 0.3 m/s sink is caught (second-order loop, damping 0.71) and z
    # returns to its entry value (0 m).
    assert x[:, 2].min() > -0.3
    assert abs(x[-1, 2]) < 0.05 and abs(x[-1, 8]) < 0.05


@pytest.mark.parametrize("airframe", ["paper", "small_quad"])
def test_descent_rate_is_held_then_touchdown_rests_at_the_ground(airframe: str) -> None:
    ground = -6.0
    s = _session(airframe, ground)
    cfg = FailsafeConfig(hold_s=1.0, descend_rate_m_s=0.7, land_rate_m_s=0.3, slow_height_m=1.0)
    t, x, ph = _fly(s, cfg, 16.0)
    z, w = x[:, 2], x[:, 8]
    desc = ph == fsm.PHASE_DESCEND
    assert desc.any() and (ph[t < 1.0] == fsm.PHASE_HOLD).all()
    # Far from the ground (> 1.5 m) and 2 s (4 time constants) into the descent: at the stated 0.7 m/s.
    steady = desc & (z - ground > 1.5) & (t > 3.0)
    assert steady.sum() > 250
    assert np.abs(w[steady] + 0.7).max() < 0.03
    # Slower near the ground: touchdown at about the land rate, not at 0.7 m/s.
    landed = np.flatnonzero(ph == fsm.PHASE_LANDED)
    assert landed.size
    k = landed[0]                     # the first tick flown landed; k - 1 touched down
    assert -0.5 < w[k - 2] < -0.2
    # Rest: exactly at the ground from then on, not moving, motors at their minimum.
    assert (z[k:] == ground).all() and (w[k:] == 0.0).all()
    assert (x[k:, 6:8] == 0.0).all() and (x[k:, 9:12] == 0.0).all()
    assert s.plant.on_ground and s.plant.touchdowns == 1
    assert z.min() == ground                             # never below it
    af = s.scenario.airframe
    assert np.allclose(s.plant.thrust_cmd_N, af.thrust_min_per_motor_N)


def test_descent_time_limit_cuts_without_a_ground() -> None:
    s = _session("paper", None)
    t, x, ph = _fly(s, FailsafeConfig(hold_s=0.5, descend_s=1.0), 2.0)
    assert (ph[t <= 1.5 - 1e-9] != fsm.PHASE_LANDED).all()
    assert (ph[t > 1.51] == fsm.PHASE_LANDED).all()
    assert s.plant.touchdowns == 0 and not s.plant.on_ground


def test_allocation_known_answers() -> None:
    from design.vehicle import load_airframe

    af = load_airframe("small_quad")
    prm = fsm.failsafe_params(af, 1.0, 10.0, 0.7, 0.3, 1.0, None)
    out = np.zeros(4)
    fsm.allocate(af.hover_thrust_N, 0.0, 0.0, 0.0, prm, out)
    assert np.allclose(out, hover_command(af), rtol=0, atol=1e-15)
    # +U2 (roll torque, left side up): motor 2 (left) up, motor 1 (right) down by U2 / 2.
    fsm.allocate(af.hover_thrust_N, 1.0, 0.0, 0.0, prm, out)
    h = af.hover_thrust_N / 4
    assert np.allclose(out * af.thrust_max_per_motor_N, [h - 0.5, h + 0.5, h, h])
    # A torque beyond the motors' range is scaled, not clipped motor by motor: the
    # collective is kept and every motor is within [min, max].
    fsm.allocate(af.hover_thrust_N, 100.0, 0.0, 5.0, prm, out)
    F = out * af.thrust_max_per_motor_N
    assert math.isclose(F.sum(), af.hover_thrust_N, rel_tol=1e-12)
    assert F.min() >= af.thrust_min_per_motor_N - 1e-12 and F.max() <= af.thrust_max_per_motor_N
    assert math.isclose(F[2], F[3], rel_tol=1e-12)      # no pitch torque appeared


def test_descent_rate_profile() -> None:
    assert fsm.descent_rate(5.0, 0.7, 0.3, 1.0) == 0.7
    assert math.isclose(fsm.descent_rate(0.5, 0.7, 0.3, 1.0), 0.5)
    assert fsm.descent_rate(0.0, 0.7, 0.3, 1.0) == 0.3
    assert fsm.descent_rate(-1.0, 0.7, 0.3, 1.0) == 0.3


def _plants(ground: float | None, steps: int, commands: list[tuple[float, ...]]) -> Plant:
    sc = load_scenario("paper")
    p = Plant(sc.airframe, sc.x0(), 1e-3, ground_z_m=ground)
    rng = np.random.default_rng(5)
    rd = np.ascontiguousarray(rng.uniform(-0.5, 0.5, (steps, 12)))
    st, prm, ctl = p.kernel_memory()
    ctl[kernels.C_HAS_DIST], ctl[kernels.C_EVERY], ctl[kernels.C_N_STEPS] = 1, 1, 4
    for k, c in enumerate(commands):
        ctl[kernels.C_STEP0], ctl[kernels.C_NEXT_ROW] = 4 * k, 4 * k
        kernels.plant_tick(st, prm, rd, ctl, *c)
    return p


def test_no_ground_contact_is_bit_identical() -> None:
    sc = load_scenario("paper")
    h = hover_command(sc.airframe)[0]
    rng = np.random.default_rng(2)
    cmds = [tuple(h + 0.02 * rng.standard_normal(4)) for _ in range(500)]
    a = _plants(None, 2000, cmds)
    b = _plants(-50.0, 2000, cmds)
    sa, sb = a.kernel_memory()[0], b.kernel_memory()[0]
    assert sa[:kernels.S_CONTACT].tobytes() == sb[:kernels.S_CONTACT].tobytes()
    assert b.touchdowns == 0 and not b.on_ground


def test_free_fall_lands_rests_and_lifts_off() -> None:
    sc = load_scenario("paper")
    p = Plant(sc.airframe, sc.x0(), 1e-3, ground_z_m=-1.0)
    zeros = (0.0, 0.0, 0.0, 0.0)
    for _ in range(2000):                     # 2 s with the motors off: falls 1 m, lands
        p.step(zeros)
    x = p.x
    assert x[2] == -1.0 and x[8] == 0.0 and p.on_ground and p.touchdowns == 1
    for _ in range(1000):                     # rests: no sinking, no bounce
        p.step(zeros)
        assert p.x[2] == -1.0
    c = 1.2 * hover_command(sc.airframe)[0]
    for _ in range(500):                      # more thrust than weight: lifts off
        p.step((c, c, c, c))
    assert p.x[2] > -1.0 + kernels.GROUND_CLEAR_M and p.x[8] > 0 and not p.on_ground
    assert p.touchdowns == 1


def test_scenario_ground_key() -> None:
    text = scenario_path("paper-fault-free").read_text()
    assert load_scenario("paper-fault-free").ground_z_m == -10.0          # the default
    assert parse_scenario(text + "\n[ground]\nz_m = -2.5\n").ground_z_m == -2.5
    with pytest.raises(ScenarioError, match="z_m"):
        parse_scenario(text + "\n[ground]\nz_m = 0.5\n")                  # above the start
    with pytest.raises(ScenarioError, match="unknown field"):
        parse_scenario(text + "\n[ground]\nheight = 1\n")


def test_paper_stops_a_fast_entry_rate() -> None:
    # Killed mid reference step (measured: pitch rate -0.8 rad/s, tilt 0.07 rad at entry):
    # the critically damped loop (2.04 rad/s, unconstrained inputs of the paper airframe)
    # peaks rate / (omega e) = 0.14 rad past the entry tilt, and the velocity stays small.
    s = _session("paper", -10.0)
    t, x, ph = _fly(s, FailsafeConfig(hold_s=4.0), 4.0, {4: -0.07, 10: -0.8, 6: 0.6, 7: 0.5})
    assert np.abs(x[:, 4]).max() < 0.07 + 0.16
    assert np.hypot(x[:, 6], x[:, 7]).max() < 2.0          # from 0.78 m/s (6 m/s if clipped)
    assert np.abs(x[t > 3.0, 4]).max() < 0.06
