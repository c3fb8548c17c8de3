"""Compiled plant kernels (plant_sim/kernels.py): the model, known answers, determinism.

* the numba dynamics against ``design.vehicle.dynamics`` (the model's definition, numpy) on
  random states, inputs and disturbances for every built-in airframe, within 1e-12
  relative to ``max(|x'|, 1)``;
* known answers of the RK4 tick: a held disturbance on ``x' = u + d`` integrates to
  ``x0 + dt sum d`` (to 1e-12 relative) whatever the sample rate, the tick length and where
  the generator's sample blocks run out; clipping and the paper airframe's unconstrained
  (negative) commands; the lag restarting from overwritten thrusts
  (``F = F_cmd + (F_1 - F_cmd) exp(-dt / tau)``);
* the mixer product against numpy within rounding, the ideal sensor channels against a dense
  numpy evaluation of their equations (``_dense_ideal``) within 1e-12 relative;
* bit equality where the same kernels run twice: ``Plant.apply_tick`` against
  ``set_command`` + ``advance``, and ``truth.csv`` of two runs;
* eager compilation: nothing is compiled lazily while a session runs.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from design.conventions import (
    IU,
    IX,
    pressure_from_altitude,
    rotation_world_body,
    temperature_at_altitude,
)
from design.vehicle import (
    builtin_airframes,
    dynamics,
    load_airframe,
    mixer_matrix,
    specific_force_body,
)
from plant_sim import kernels
from plant_sim.physics import DisturbanceGenerator, Plant, hover_command
from plant_sim.sensors import ideal_channels
from plant_sim.session import PlantSession
from plant_sim.testing import scenario_text
from shared.scenario import DisturbanceSpec, parse_scenario

AIRFRAMES = builtin_airframes()


# --------------------------------------------------------------------------- references
def _dense_ideal(x, U, sc):
    """The ideal channels' equations evaluated densely with numpy (RAW_NAMES order)."""
    xs = x.tolist()
    rot = rotation_world_body(xs[3], xs[4], xs[5])
    f = specific_force_body(x, U, sc.airframe).tolist()
    mag = (np.asarray(sc.earth_field_enu_gauss) @ rot).tolist()
    alt = sc.home_alt_m + xs[2]
    return [xs[0], xs[1], xs[2], xs[6], xs[7], xs[8], xs[3], xs[4], xs[5], xs[9], -xs[10],
            -xs[11], f[0], -f[1], -f[2], xs[9], -xs[10], -xs[11], mag[0], -mag[1], -mag[2],
            pressure_from_altitude(alt), temperature_at_altitude(alt)]


def _random_state(rng: np.random.Generator) -> np.ndarray:
    x = rng.normal(0.0, 2.0, 12)
    x[3] = rng.uniform(-7.0, 7.0)            # psi: unwrapped
    x[4] = rng.uniform(-1.4, 1.4)            # theta away from the pitch singularity
    x[5] = rng.uniform(-3.1, 3.1)
    return x


def _same(a, b) -> bool:
    """Bitwise equality of float sequences (NaN equal to NaN; -0.0 distinct from 0.0)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and bool(np.all(a.view(np.int64) == b.view(np.int64)))


#: Agreement with a reference: relative to max(|reference|, 1) (module docstring).
REL = 1e-12


def _close(a, b, rel: float = REL) -> bool:
    """``|a - b| <= rel max(|b|, 1)`` elementwise, same shape, NaN where the other is NaN."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape or not np.array_equal(np.isnan(a), np.isnan(b)):
        return False
    ok = ~np.isnan(b)
    return bool(np.all(np.abs(a[ok] - b[ok]) <= rel * np.maximum(np.abs(b[ok]), 1.0)))


# --------------------------------------------------------------------------- dynamics
@pytest.mark.parametrize("name", AIRFRAMES)
def test_dynamics_kernel_matches_design_vehicle(name: str) -> None:
    af = load_airframe(name)
    prm = kernels.plant_params(af, 1e-3, mixer_matrix(af))
    rng = np.random.default_rng(sum(map(ord, name)))
    out = np.empty(12)
    worst = 0.0
    for i in range(2000):
        x = _random_state(rng)
        u = np.array([rng.uniform(-5, 40), rng.normal(0, 3), rng.normal(0, 3), rng.normal(0, 0.3)])
        dist = rng.normal(0.0, 1.0, 12) if i % 2 else None
        want = dynamics(x, u, af, dist)
        kernels.dynamics_into(x, u, prm, dist if dist is not None else np.zeros(12),
                              dist is not None, out)
        scale = np.maximum(np.abs(want), 1.0)
        worst = max(worst, float(np.max(np.abs(out - want) / scale)))
    assert worst <= 1e-12, worst


def test_dynamics_kernel_hover_and_drag_signs() -> None:
    af = load_airframe("small_quad")
    prm = kernels.plant_params(af, 1e-3)
    x = np.zeros(12)
    x[6:9] = (1.0, -2.0, 0.5)
    out = np.empty(12)
    kernels.dynamics_into(x, af.trim_input(), prm, np.zeros(12), False, out)
    # At hover thrust only the linear drag acts, against the velocity.
    assert np.all(np.sign(out[6:9]) == -np.sign(x[6:9]))
    assert _close(out, dynamics(x, af.trim_input(), af))


# --------------------------------------------------------------------------- RK4 / motors
def test_commands_clip_or_pass_as_the_airframe_says() -> None:
    # Paper airframe: tau = 0 (motors jump), ignore_saturation (negative thrust allowed).
    af = load_airframe("paper")
    assert af.motor_time_constant_s == 0.0 and af.ignore_saturation
    p = Plant(af, np.zeros(12), 1e-3)
    fc = p.set_command([-0.2, 0.5, 1.7, 0.0])
    assert list(fc) == [c * af.thrust_max_per_motor_N for c in (-0.2, 0.5, 1.7, 0.0)]
    p.step()
    assert list(p.thrust_N) == list(fc)                 # no lag: the command at once
    assert _close(p.U, mixer_matrix(af) @ fc)
    af = load_airframe("small_quad")
    assert af.motor_time_constant_s > 0.0 and not af.ignore_saturation
    p = Plant(af, np.zeros(12), 1e-3)
    # Outside [0, 1] on purpose: Plant.set_command clips (validation is the session's job).
    fc = p.set_command([-1.0, 0.5, 2.0, 1.0])
    assert list(fc) == [af.thrust_min_per_motor_N, 0.5 * af.thrust_max_per_motor_N,
                        af.thrust_max_per_motor_N, af.thrust_max_per_motor_N]


def test_lag_restarts_from_overwritten_thrusts() -> None:
    af = load_airframe("small_quad")
    tau, dt = af.motor_time_constant_s, 1e-3
    p = Plant(af, np.zeros(12), dt)
    p.step([0.8, 0.8, 0.8, 0.8])
    p.thrust_N = [1.0, 2.0, 3.0, 4.0]
    assert _close(p.U, mixer_matrix(af) @ np.array([1.0, 2.0, 3.0, 4.0]))
    fc = p.set_command([0.3, 0.4, 0.5, 0.6])
    for n in range(1, 51):
        p.step()
        want = fc + (np.array([1.0, 2.0, 3.0, 4.0]) - fc) * math.exp(-dt / tau) ** n
        assert _close(p.thrust_N, want), n
    p.x = np.arange(12.0)
    assert list(p.x) == list(np.arange(12.0)) and p.x is not p.x


def _uniform_spec(rate_hz: int, n_d: int = 1) -> DisturbanceSpec:
    cols = tuple(tuple(float(i == j) for i in range(12)) for j in range(n_d))
    return DisturbanceSpec(kind="uniform", amplitude=0.5, rate_hz=rate_hz, matrix=cols,
                           matrix_name="custom", correlation_time_s=0.0)


@pytest.mark.parametrize("rate_hz,n_steps,ticks", [
    (1000, 4, 1100),    # a new sample every step; the 4096-sample block runs out at a tick edge
    (250, 4, 60),       # one sample per tick, held over its 4 steps
    (200, 4, 60),       # every 5 steps: samples held across tick boundaries
    (1000, 3, 1400),    # the block runs out inside a tick (slow path for that tick)
    (40, 4, 80),        # every 25 steps: several ticks see no new sample
])
def test_held_disturbance_integrates_exactly(rate_hz: int, n_steps: int, ticks: int) -> None:
    """``x' = u + d_x`` with ``u = 0`` (level hover: no horizontal force, no drag at rest).

    Every RK4 stage sees the same held ``d``, so each step adds ``dt d`` to x: after the
    run ``x = x0 + dt sum_s d(s)``, with ``d(s)`` the sample held over physics step ``s``
    (read step by step from a second generator on the same seed).  To 1e-12 relative.
    """
    af = load_airframe("paper")
    x0 = [0.2, 0.5, 1.0, 1.2217, 0, 0, 0, 0, 0, 0, 0, 0]
    spec = _uniform_spec(rate_hz, n_d=1)
    g, g_ref = (DisturbanceGenerator(spec, 1000, np.random.default_rng(9)) for _ in range(2))
    p = Plant(af, x0, 1e-3)
    h = hover_command(af)
    step, total = 0, 0.0
    for k in range(ticks):
        d_first = p.apply_tick(h, n_steps, g, step)
        for j in range(n_steps):
            total += g_ref.at_step(step + j)[0]
            if j == 0:
                assert _same(d_first, g_ref.d), k       # the d in effect at the tick
        step += n_steps
        assert p.x[IU] == 0.0 and _close(p.x[IX], x0[IX] + 1e-3 * total), k
    assert _same(g.d, g_ref.d) and _same(g.Rd, g_ref.Rd)


def test_apply_tick_equals_set_command_and_advance() -> None:
    # The one-call tick and Plant.set_command + Plant.advance run the same kernels: bit for bit.
    af = load_airframe("small_quad")
    spec = DisturbanceSpec(kind="gaussian", amplitude=0.3, rate_hz=500,
                           matrix=(tuple([0.0] * 6 + [1.0] + [0.0] * 5),), matrix_name="custom",
                           correlation_time_s=0.2)
    x0 = np.zeros(12)
    plants = [Plant(af, x0, 1e-3) for _ in range(2)]
    gens = [DisturbanceGenerator(spec, 1000, np.random.default_rng(5)) for _ in range(2)]
    rng = np.random.default_rng(6)
    for k in range(300):
        c = tuple(rng.uniform(0.2, 0.9, 4).tolist())
        plants[0].apply_tick(c, 4, gens[0], 4 * k)
        plants[1].set_command(c)
        plants[1].advance(4, gens[1], 4 * k)
        a, b = plants
        assert _same(a.x, b.x) and _same(a.thrust_N, b.thrust_N) and _same(a.U, b.U), k
    assert np.abs(plants[0].x).max() > 0.01          # it went somewhere


def test_mixer_product_against_numpy() -> None:
    """kernels.mix_into is U = M F (sums in column order): numpy's product within rounding."""
    rng = np.random.default_rng(12)
    for name in AIRFRAMES:
        af = load_airframe(name)
        M = mixer_matrix(af)
        prm = kernels.plant_params(af, 1e-3, M)
        out = np.empty(4)
        for _ in range(2000):
            F = rng.uniform(-5.0, 15.0, 4) * rng.choice([1.0, 1e3])
            kernels.mix_into(prm, F, 0, out, 0)
            # both sums are within 3 eps |M| |F| of the exact one, whatever their order
            bound = 6 * np.finfo(float).eps * (np.abs(M) @ np.abs(F))
            assert np.all(np.abs(out - M @ F) <= bound), (name, F)
        # Offsets into one state vector, as the plant uses it; the same call twice: bit-equal.
        st = np.arange(34.0)
        kernels.mix_into(prm, st, kernels.S_F, st, kernels.S_UNOW)
        again = st.copy()
        kernels.mix_into(prm, again, kernels.S_F, again, kernels.S_UNOW)
        assert _close(st[kernels.S_UNOW:kernels.S_UNOW + 4], M @ np.arange(12.0, 16.0))
        assert _same(st, again)
        # Plant.U is this product of the current thrusts.
        p = Plant(af, np.zeros(12), 1e-3, motor_thrust0_N=[1.0, 2.0, 3.0, 4.0])
        kernels.mix_into(prm, np.array([1.0, 2.0, 3.0, 4.0]), 0, out, 0)
        assert _same(p.U, out)


# --------------------------------------------------------------------------- sessions
def test_truth_csv_is_deterministic(tmp_path) -> None:
    sc = parse_scenario(scenario_text(duration_s=1.0, extra=(
        '[disturbance]\nkind = "uniform"\namplitude = 0.5\nrate_hz = 1000\nmatrix = "paper"\n'
        '[[fault]]\nsensor = "y"\nkind = "sinusoid"\nstart_s = 0.3\nend_s = 0.6\n'
        'amplitude = 0.5\nfrequency_hz = 1.0\n')))
    blobs = []
    for i in range(2):
        s = PlantSession(sc)
        h = hover_command(sc.airframe)
        while not s.done:
            s.tick()
            s.apply(h)
        blobs.append((s.write_logs(tmp_path / str(i)) / "truth.csv").read_bytes())
    assert blobs[0] == blobs[1]


# --------------------------------------------------------------------------- sensors
@pytest.mark.parametrize("name", AIRFRAMES)
@pytest.mark.parametrize("site", ["", "[site]\nhome_alt_m = 350.0\nearth_field_enu_gauss = [0.05, 0.21, -0.4]\n"])
def test_ideal_channels_kernel_matches_dense_numpy(name: str, site: str) -> None:
    sc = parse_scenario(scenario_text(airframe=name, extra=site))
    rng = np.random.default_rng(11)
    for _ in range(500):
        x = _random_state(rng)
        U = np.array([rng.uniform(0, 40), rng.normal(0, 3), rng.normal(0, 3), rng.normal(0, 0.3)])
        got = ideal_channels(x, U, sc)
        assert isinstance(got, list) and all(type(v) is float for v in got)
        assert _close(got, _dense_ideal(x, U, sc))
    # Any sequence of numbers is accepted, as before (converted once): the same numbers.
    assert _same(ideal_channels(x.tolist(), U, sc), got)
    with pytest.raises(ValueError):
        ideal_channels(x[:5], U, sc)


# --------------------------------------------------------------------------- compilation
def test_kernels_are_compiled_eagerly_and_never_lazily() -> None:
    # The entry points called from Python (the helpers are compiled into them).
    fns = [kernels.mix_into, kernels.command_into, kernels.plant_steps, kernels.plant_tick,
           kernels.ideal_into]
    before = {f.__name__: len(f.signatures) for f in fns}
    assert all(n == 1 for n in before.values()), before
    sc = parse_scenario(scenario_text(duration_s=0.2, extra=(
        '[disturbance]\nkind = "uniform"\namplitude = 0.5\nrate_hz = 1000\nmatrix = "paper"\n')))
    PlantSession(sc, record=False).run(lambda _s: hover_command(sc.airframe))
    assert {f.__name__: len(f.signatures) for f in fns} == before
    # Explicit signatures: a wrong type is refused, never compiled on the fly.
    with pytest.raises(TypeError):
        kernels.plant_steps(np.zeros(kernels.N_PLANT_STATE, np.float32),
                            np.zeros(kernels.N_PLANT_PARAMS), np.zeros((1, 12)), False, 1, 0, 0, 1)
    assert kernels.load_time_s() > 0.0
