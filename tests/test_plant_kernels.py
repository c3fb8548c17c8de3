"""Compiled plant kernels (plant_sim/kernels.py) against the model and the former Python plant.

* the numba dynamics against ``design.vehicle.dynamics`` (the single source of the model) on
  random states, inputs and disturbances for every built-in airframe;
* the compiled RK4 (Plant.step, Plant.advance, Plant.apply_tick, PlantSession.apply) against
  a reference copy of the former pure-Python plant kept here (``_RefPlant``): motor lag with
  tau = 0 and tau > 0, saturation, the paper airframe's unconstrained (negative) commands,
  sample-and-hold disturbances held over several steps and across ticks, a block of samples
  running out inside a tick, Gauss-Markov samples;
* the compiled ideal sensor channels against the former numpy version (``_ref_ideal``);
* eager compilation: nothing is compiled lazily while a session runs.

The compiled plant and the references are two implementations (the references form the
mixer products with numpy, whose summation order is the BLAS build's), so they are compared
with stated tolerances: dynamics 1e-12 relative to ``max(|x'|, 1)``; states, thrusts and
inputs of whole runs ``REL`` = 1e-12 relative to ``max(|value|, 1)`` (the last-bit
differences of the mixer sums grow to about 2e-15 over these few thousand open-loop RK4
steps, measured with OpenBLAS's Haswell kernel; 0 with Sandybridge's, whose order is the
kernel's); discrete outcomes (the disturbance samples drawn, the plant time, clipping)
exactly.  Bit equality only where the same code runs twice: ``Plant.apply_tick``
against ``set_command`` + ``advance`` (the same kernels), and ``truth.csv`` of two runs.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from design.conventions import rotation_world_body
from design.vehicle import (
    builtin_airframes,
    dynamics,
    dynamics_list_fn,
    load_airframe,
    mixer_matrix,
    saturate_motors,
    specific_force_body,
)
from plant_sim import kernels
from plant_sim.physics import DisturbanceGenerator, Plant, hover_command
from shared.scenario import DisturbanceSpec, parse_scenario
from plant_sim.sensors import ideal_channels
from plant_sim.session import PlantSession
from plant_sim.testing import scenario_text

AIRFRAMES = builtin_airframes()


# --------------------------------------------------------------------------- references
class _RefPlant:
    """The former pure-Python Plant (list-based RK4, numpy mixer), for comparison only."""

    def __init__(self, af, x0, dt_s, motor_thrust0_N=None):
        self.af, self.dt_s, self.t_s = af, float(dt_s), 0.0
        self._x = np.array(x0, dtype=float).tolist()
        hover = np.full(4, af.hover_thrust_N / 4.0)
        self._F = (hover if motor_thrust0_N is None else np.array(motor_thrust0_N, float)).tolist()
        self._Fc = list(self._F)
        self.M = mixer_matrix(af)
        self._tau = af.motor_time_constant_s
        if self._tau > 0.0:
            self._a0, self._ah, self._a1 = (1.0, math.exp(-0.5 * dt_s / self._tau),
                                            math.exp(-dt_s / self._tau))
        else:
            self._a0 = self._ah = self._a1 = 0.0
        self._Uc = (self.M @ np.array(self._Fc)).tolist()
        self._U0 = (self.M @ np.array(self._F)).tolist()
        self._f = dynamics_list_fn(af)

    @property
    def x(self):
        return np.array(self._x)

    @property
    def thrust_N(self):
        return np.array(self._F)

    @property
    def U(self):
        return self.M @ np.array(self._F)

    def set_command(self, c):
        Fc = saturate_motors(np.asarray(c, dtype=float)[:4] * self.af.thrust_max_per_motor_N,
                             self.af)
        self._Fc = Fc.tolist()
        self._Uc = (self.M @ Fc).tolist()
        self._U0 = (self.M @ np.array(self._F)).tolist()
        return Fc

    def step(self, c=None, disturbance=None):
        if c is not None:
            self.set_command(c)
        dist = None if disturbance is None else [float(v) for v in disturbance]
        f, U0, Uc = self._f, self._U0, self._Uc
        if U0 is Uc:
            u0 = uh = u1 = Uc
        else:
            c0, c1, c2, c3 = Uc
            e0, e1, e2, e3 = U0[0] - c0, U0[1] - c1, U0[2] - c2, U0[3] - c3
            a = self._a0
            u0 = [c0 + e0 * a, c1 + e1 * a, c2 + e2 * a, c3 + e3 * a]
            a = self._ah
            uh = [c0 + e0 * a, c1 + e1 * a, c2 + e2 * a, c3 + e3 * a]
            a = self._a1
            u1 = [c0 + e0 * a, c1 + e1 * a, c2 + e2 * a, c3 + e3 * a]
        x, dt = self._x, self.dt_s
        h = 0.5 * dt
        k1 = f(x, u0, dist)
        k2 = f([a + h * b for a, b in zip(x, k1)], uh, dist)
        k3 = f([a + h * b for a, b in zip(x, k2)], uh, dist)
        k4 = f([a + dt * b for a, b in zip(x, k3)], u1, dist)
        c = dt / 6.0
        self._x = [a + c * (b1 + 2.0 * (b2 + b3) + b4)
                   for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)]
        if self._tau > 0.0:
            a = self._a1
            Fc, F = self._Fc, self._F
            self._F = [Fc[i] + (F[i] - Fc[i]) * a for i in range(4)]
            self._U0 = [Uc[i] + (U0[i] - Uc[i]) * a for i in range(4)]
        elif U0 is not Uc:
            self._F = list(self._Fc)
            self._U0 = Uc
        self.t_s += dt
        return self._x


def _ref_ideal(x, U, sc):
    """The former numpy ideal_channels."""
    xs = x.tolist()
    rot = rotation_world_body(xs[3], xs[4], xs[5])
    f = specific_force_body(x, U, sc.airframe).tolist()
    mag = (np.asarray(sc.earth_field_enu_gauss) @ rot).tolist()
    alt = sc.home_alt_m + xs[2]
    from design.conventions import pressure_from_altitude, temperature_at_altitude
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


#: Agreement of two implementations: relative to max(|reference|, 1) (module docstring).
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
    f_list = dynamics_list_fn(af)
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
        # And the scalar path of the same model (another transcription of it).
        assert _close(out, f_list(x.tolist(), u.tolist(),
                                  None if dist is None else dist.tolist()))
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
def _compare_steps(af, commands, disturbances, x0=None) -> None:
    x0 = x0 if x0 is not None else [0.2, 0.5, 1.0, 1.2217, 0.05, -0.03, 0.1, 0, 0, 0.2, 0, 0]
    p, r = Plant(af, x0, 1e-3), _RefPlant(af, x0, 1e-3)
    for c, d in zip(commands, disturbances):
        got = p.step(c, d)
        want = r.step(c, d)
        assert isinstance(got, list) and _close(got, want)
        assert _close(p.thrust_N, r.thrust_N) and _close(p.U, r.U)
        assert p.t_s == r.t_s
    assert _close(p.x, r.x)


def test_rk4_step_no_lag_matches_reference_paper_negative_commands() -> None:
    # Paper airframe: tau = 0 (motors jump), ignore_saturation (negative thrust allowed).
    af = load_airframe("paper")
    assert af.motor_time_constant_s == 0.0 and af.ignore_saturation
    rng = np.random.default_rng(1)
    cmds = [rng.uniform(-0.5, 1.5, 4) if k % 5 == 0 else None for k in range(400)]
    cmds[10] = [-0.2, -0.1, 0.3, -0.4]
    _compare_steps(af, cmds, [None] * 400)
    p = Plant(af, np.zeros(12), 1e-3)
    assert p.set_command([-0.2, 0.5, 1.7, 0.0])[0] == -0.2 * af.thrust_max_per_motor_N


def test_rk4_step_with_lag_and_saturation_matches_reference() -> None:
    af = load_airframe("small_quad")
    assert af.motor_time_constant_s > 0.0 and not af.ignore_saturation
    rng = np.random.default_rng(2)
    # Outside [0, 1] on purpose: Plant.set_command clips (validation is the session's job).
    cmds = [rng.uniform(-0.3, 1.3, 4) if k % 7 == 0 else None for k in range(600)]
    dists = [rng.normal(0, 0.3, 12) if k % 3 else None for k in range(600)]
    _compare_steps(af, cmds, dists)
    p = Plant(af, np.zeros(12), 1e-3)
    fc = p.set_command([-1.0, 0.5, 2.0, 1.0])
    assert list(fc) == [af.thrust_min_per_motor_N, 0.5 * af.thrust_max_per_motor_N,
                        af.thrust_max_per_motor_N, af.thrust_max_per_motor_N]


def test_thrust_and_state_setters_keep_the_reference_semantics() -> None:
    af = load_airframe("small_quad")
    p, r = Plant(af, np.zeros(12), 1e-3), _RefPlant(af, np.zeros(12), 1e-3)
    p.step([0.8, 0.8, 0.8, 0.8])
    r.step([0.8, 0.8, 0.8, 0.8])
    # Overwriting the thrusts: the lag restarts from them at the next command.
    p.thrust_N = [1.0, 2.0, 3.0, 4.0]
    r._F = [1.0, 2.0, 3.0, 4.0]
    assert _close(p.U, r.U)
    for k in range(50):
        c = [0.3, 0.4, 0.5, 0.6] if k == 0 else None
        assert _close(p.step(c), r.step(c))
    assert _close(p.thrust_N, r.thrust_N)
    p.x = np.arange(12.0)
    assert list(p.x) == list(np.arange(12.0)) and p.x is not p.x


def _uniform_spec(rate_hz: int, n_d: int = 1) -> DisturbanceSpec:
    cols = tuple(tuple(float(i == j) for i in range(12)) for j in range(n_d))
    return DisturbanceSpec(kind="uniform", amplitude=0.5, rate_hz=rate_hz, matrix=cols,
                           matrix_name="custom", correlation_time_s=0.0)


@pytest.mark.parametrize("name", AIRFRAMES)
@pytest.mark.parametrize("rate_hz,n_steps,ticks", [
    (1000, 4, 1100),    # a new sample every step; the 4096-sample block runs out at a tick edge
    (250, 4, 60),       # one sample per tick, held over its 4 steps
    (200, 4, 60),       # every 5 steps: samples held across tick boundaries
    (1000, 3, 1400),    # the block runs out inside a tick (slow path for that tick)
    (40, 4, 80),        # every 25 steps: several ticks see no new sample
])
def test_tick_matches_reference_with_held_disturbance(name: str, rate_hz: int, n_steps: int,
                                                      ticks: int) -> None:
    af = load_airframe(name)
    x0 = [0.2, 0.5, 1.0, 1.2217, 0, 0, 0, 0, 0, 0, 0, 0]
    spec = _uniform_spec(rate_hz, n_d=2)
    g_new = DisturbanceGenerator(spec, 1000, np.random.default_rng(9))
    g_ref = DisturbanceGenerator(spec, 1000, np.random.default_rng(9))
    p, r = Plant(af, x0, 1e-3), _RefPlant(af, x0, 1e-3)
    rng = np.random.default_rng(4)
    h = np.array(hover_command(af))
    step = 0
    for k in range(ticks):
        c = tuple((h + rng.normal(0, 0.02, 4)).tolist())
        d_first = p.apply_tick(c, n_steps, g_new, step)
        r.set_command(c)
        want_first = None
        for j in range(n_steps):
            r.step(None, g_ref.at_step(step + j))
            if j == 0:
                want_first = g_ref.d.copy()
        step += n_steps
        # the same samples (the same generator code, drawn in the same order): exactly
        assert _same(d_first, want_first), k
        assert _same(g_new.d, g_ref.d) and _same(g_new.Rd, g_ref.Rd)
        assert _close(p.x, r.x), k
        assert _close(p.thrust_N, r.thrust_N) and _close(p.U, r.U)


def test_apply_tick_equals_set_command_and_advance() -> None:
    # The one-call tick and Plant.set_command + Plant.advance run the same kernels (bit for
    # bit); both agree with the reference plant within REL.
    af = load_airframe("small_quad")
    spec = DisturbanceSpec(kind="gaussian", amplitude=0.3, rate_hz=500,
                           matrix=(tuple([0.0] * 6 + [1.0] + [0.0] * 5),), matrix_name="custom",
                           correlation_time_s=0.2)
    x0 = np.zeros(12)
    plants = [Plant(af, x0, 1e-3) for _ in range(2)]
    gens = [DisturbanceGenerator(spec, 1000, np.random.default_rng(5)) for _ in range(3)]
    r = _RefPlant(af, x0, 1e-3)
    rng = np.random.default_rng(6)
    for k in range(300):
        c = tuple(rng.uniform(0.2, 0.9, 4).tolist())
        plants[0].apply_tick(c, 4, gens[0], 4 * k)
        plants[1].set_command(c)
        plants[1].advance(4, gens[1], 4 * k)
        r.set_command(c)
        for j in range(4):
            r.step(None, gens[2].at_step(4 * k + j))
        a, b = plants
        assert _same(a.x, b.x) and _same(a.thrust_N, b.thrust_N) and _same(a.U, b.U), k
        assert _close(a.x, r.x) and _close(a.thrust_N, r.thrust_N), k
        assert _close(a.U, r.U)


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
_SCENARIOS = {
    "paper_uniform": ("paper", '[disturbance]\nkind = "uniform"\namplitude = 0.5\n'
                               'rate_hz = 1000\nmatrix = "paper"\n'),
    "small_gauss_markov": ("small_quad", '[disturbance]\nkind = "gaussian"\namplitude = 0.4\n'
                           'rate_hz = 100\nmatrix = [[0,0,0,0,0,0,1,0,0,0,0,0],'
                           '[0,0,0,0,0,0,0,1,0,0,0,0]]\ncorrelation_time_s = 0.5\n'),
    "small_none": ("small_quad", ""),
}


@pytest.mark.parametrize("key", sorted(_SCENARIOS))
def test_session_matches_reference_plant(key: str) -> None:
    airframe, extra = _SCENARIOS[key]
    sc = parse_scenario(scenario_text(extra=extra, duration_s=2.0, airframe=airframe))
    s = PlantSession(sc)
    r = _RefPlant(sc.airframe, sc.x0(), 1.0 / sc.rates.physics)
    g = DisturbanceGenerator(sc.disturbance, sc.rates.physics,
                             np.random.default_rng(np.random.SeedSequence(sc.seed).spawn(3)[0]))
    h = np.array(hover_command(sc.airframe))
    rng = np.random.default_rng(8)
    step = 0
    while not s.done:
        sset = s.tick()
        assert _close(sset.ideal, _ref_ideal(r.x, r.U, sc))
        c = np.clip(h + rng.normal(0, 0.03, 4), 0.0, 1.0).tolist()
        s.apply(c if s.k % 3 else None)
        r.set_command(s.last_command)
        for _ in range(s.steps_per_tick):
            r.step(None, g.at_step(step))
            step += 1
        assert _close(s.plant.x, r.x), s.k
        assert _close(s.plant.thrust_N, r.thrust_N)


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
def test_ideal_channels_kernel_matches_numpy_reference(name: str, site: str) -> None:
    sc = parse_scenario(scenario_text(airframe=name, extra=site))
    rng = np.random.default_rng(11)
    for _ in range(500):
        x = _random_state(rng)
        U = np.array([rng.uniform(0, 40), rng.normal(0, 3), rng.normal(0, 3), rng.normal(0, 0.3)])
        got = ideal_channels(x, U, sc)
        assert isinstance(got, list) and all(type(v) is float for v in got)
        assert _close(got, _ref_ideal(x, U, sc))
    # Any sequence of numbers is accepted, as before (converted once): the same numbers.
    assert _same(ideal_channels(x.tolist(), U, sc), got)
    with pytest.raises(ValueError):
        ideal_channels(x[:5], U, sc)


# --------------------------------------------------------------------------- compilation
def test_kernels_are_compiled_eagerly_and_never_lazily() -> None:
    fns = [kernels.dynamics_into, kernels.mix_into, kernels.set_command, kernels._rk4_step,
           kernels.plant_steps, kernels.plant_tick, kernels.ideal_into, kernels.sensor_values,
           kernels.hold_and_send, kernels.sensor_tick]
    before = {f.__name__: len(f.signatures) for f in fns}
    assert all(n == 1 for n in before.values()), before
    sc = parse_scenario(scenario_text(duration_s=0.2, extra=(
        '[disturbance]\nkind = "uniform"\namplitude = 0.5\nrate_hz = 1000\nmatrix = "paper"\n')))
    PlantSession(sc, record=False).run(lambda _s: hover_command(sc.airframe))
    assert {f.__name__: len(f.signatures) for f in fns} == before
    # Explicit signatures: a wrong type is refused, never compiled on the fly.
    with pytest.raises(TypeError):
        kernels.dynamics_into(np.zeros(12, np.float32), np.zeros(4), np.zeros(40), np.zeros(12),
                              False, np.zeros(12))
    assert kernels.load_time_s() > 0.0
