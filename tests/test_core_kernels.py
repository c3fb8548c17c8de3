"""companion.core_kernels through the Core shell: known answers, invariants, determinism.

The compiled core is the one implementation (the Core only owns its memory and decodes
codes), so nothing here compares two copies of it.  Known answers: the first command is the
hover trim; a non-finite reference holds the previous command; the wire clamp keeps every
motor inside the accepted range and applies ``U = M F`` of the clamped thrusts
(``du = U - u0``); the motor lag advances the lagged thrusts by the exact first-order
response ``F' = F_c + (F - F_c) exp(-dt / tau)`` (dense numpy, 1e-12 relative).
Determinism: two cores on the same inputs give bit-identical results and memories, and a
:func:`~companion.core_kernels.core_memory` copy stepped directly (as the in-process engine
does) gives the Core's codes and motors exactly.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest

from _fixture_gains import fixture_gains  # noqa: F401  (pytest fixture)
from companion import core_kernels as ck
from companion.app import Core
from companion.control import airframe_of_gains
from companion.decision import decision_from_gains
from companion.estimation import output_matrix_from_gains

#: Dense numpy against the compiled kernels (different operation order): relative tolerance.
REL = 1e-12
X0 = np.zeros(12)
REF = np.array([0.1, -0.1, 0.2, 0.0])


@pytest.fixture(scope="module")
def decision(fixture_gains):
    return decision_from_gains(fixture_gains, seconds=8.0, seed=4)


def _inputs(g, seconds: float = 7.0, seed: int = 3):
    """(t, y, valid, invalid) per step: hover noise, a z bias from 4 s, a NaN channel now
    and then, baro invalid for 2-2.5 s."""
    C = output_matrix_from_gains(g)
    sigma = np.array([ch["noise_std"] for ch in g.channels])
    iz = [k for k, ch in enumerate(g.channels) if ch["state"] == "z"][0]
    rng = np.random.default_rng(seed)
    out = []
    for k in range(int(seconds / g.sample_time_s)):
        t = k * g.sample_time_s
        y = C @ X0 + sigma * rng.standard_normal(len(sigma))
        if t >= 4.0:
            y[iz] += 1.0
        valid = np.ones(len(y), bool)
        if k % 211 == 0:
            y[3] = np.nan
            valid[3] = False
        out.append((t, y, valid, ("baro",) if 2.0 <= t < 2.5 else ()))
    return out


_FIELDS = ("xhat_source", "xhat_nominal", "residual_norm", "statistic", "threshold", "U",
           "motors", "du", "state", "sensor", "onset_t_s", "signature", "candidates",
           "source", "saturated")


def _run(core: Core, inputs) -> list[tuple]:
    rows = []
    for t, y, valid, invalid in inputs:
        r = core.step(t, y, valid, REF, invalid)
        core.propagate(r.du)
        rows.append(tuple(getattr(r, f) for f in _FIELDS))
    return rows


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return a.shape == b.shape and bool(((a == b) | (np.isnan(a) & np.isnan(b))).all())
    return a == b


def test_two_cores_are_bit_identical(fixture_gains, decision):
    """Same-machine determinism: every field of every step and the final memories."""
    inputs = _inputs(fixture_gains)
    a = Core(fixture_gains, X0, True, decision=copy.deepcopy(decision))
    b = Core(fixture_gains, X0, True, decision=copy.deepcopy(decision))
    ra, rb = _run(a, inputs), _run(b, inputs)
    for k, (x, y) in enumerate(zip(ra, rb)):
        for f, u, v in zip(_FIELDS, x, y):
            assert _same(u, v), (k, f)
    for name, u, v in zip(ck.CoreMemory._fields, a.mem, b.mem):
        assert _same(u, v), name
    states = {row[_FIELDS.index("state")] for row in ra}
    assert {"nominal", "sensor-invalid", "isolated"} <= states


def test_step_results_are_consistent(fixture_gains, decision):
    """Invariants of each StepResult: the isolated sensor is among the candidates, the
    signature is the pattern of the candidates' columns, the fed estimate is the source's
    (outside a ramp), du = U - u0, thresholds only on the GOS rows."""
    core = Core(fixture_gains, X0, True, decision=copy.deepcopy(decision))
    gos = set(core.mem.gos.tolist())
    u0 = np.asarray(fixture_gains.trim_input, dtype=float)
    for t, y, valid, invalid in _inputs(fixture_gains):
        r = core.step(t, y, valid, REF, invalid)
        core.propagate(r.du)
        if r.state == "isolated":
            units = r.sensor.split("|")                   # a unit or a group of them
            assert set(units) <= set(r.candidates)
            if len(units) == 1 and r.sensor in core.monitored_sensors:
                assert r.signature == {s: s != r.sensor for s in core.monitored_sensors}
        if r.state == "nominal":
            assert not any(r.signature.values()) and r.onset_t_s is None
        if r.state == "sensor-invalid":
            assert r.sensor == invalid[0]
        np.testing.assert_array_equal(r.du, r.U - u0)
        assert [i for i, v in enumerate(r.threshold) if v == v] == sorted(gos)
        assert [i for i, v in enumerate(r.statistic) if v == v] == sorted(gos)


def test_core_memory_copy_runs_as_the_core(fixture_gains, decision):
    """The in-process engine's path: core_memory(core) stepped by core_step/core_propagate
    gives the Core's codes and motors exactly (the same compiled code, one memory each)."""
    core = Core(fixture_gains, X0, True, decision=copy.deepcopy(decision))
    mem = ck.core_memory(core)
    motors, xs, codes = np.empty(4), np.empty(12), np.zeros(4, dtype=np.int64)
    mask = {(): 0, ("baro",): 1 << ck.SENSOR_CODES.index("baro")}
    for t, y, valid, invalid in _inputs(fixture_gains, seconds=5.0):
        r = core.step(t, y, valid, REF, invalid)
        core.propagate(r.du)
        ck.core_step(t, y, valid, REF, mask[invalid], mem, motors, xs, codes)
        ck.core_propagate(mem)
        assert ck.STATE_CODES[codes[0]] == r.state and core.observer_names[codes[2]] == r.source
        np.testing.assert_array_equal(motors, r.motors)
        np.testing.assert_array_equal(xs, r.xhat_source)


def test_core_memory_refuses_a_stepped_core(fixture_gains, decision):
    core = Core(fixture_gains, X0, True, decision=decision)
    t, y, valid, _ = _inputs(fixture_gains, seconds=0.01)[0]
    core.step(t, y, valid, REF, ())
    with pytest.raises(ValueError, match="stepped"):
        ck.core_memory(core)
    core.reset(X0)
    assert ck.fresh(ck.core_memory(core))


def test_first_command_is_hover_and_nonfinite_reference_holds(fixture_gains, decision):
    g = fixture_gains
    core = Core(g, X0, True, decision=decision)
    af = airframe_of_gains(g)
    from design.vehicle import allocation_matrix

    hover = allocation_matrix(af) @ np.asarray(g.trim_input) / af.thrust_max_per_motor_N
    inputs = _inputs(g, seconds=0.1)
    t, y, valid, _ = inputs[0]
    r = core.step(t, y, valid, np.zeros(4), ())         # at the reference: the trim
    np.testing.assert_allclose(r.motors, hover, rtol=REL, atol=1e-14)
    core.propagate(r.du)
    t, y, valid, _ = inputs[1]
    last = core.step(t, y, valid, REF, ())
    core.propagate(last.du)
    t, y, valid, _ = inputs[2]
    r = core.step(t, y, valid, np.array([np.nan, 0.0, 0.0, 0.0]), ())
    np.testing.assert_array_equal(r.motors, last.motors)


def test_wire_clamp_keeps_motors_in_range(fixture_gains, decision):
    """A narrow accepted range (0.24 of full thrust): every motor sent is inside it, the
    applied input is the mixer of the clamped thrusts, the clamps are counted."""
    g = fixture_gains
    core = Core(g, X0, True, decision=decision)
    for m in (core.mem, *core._templates.values()):
        m.fs[ck.F_WIRE_HI] = 0.24
    af = airframe_of_gains(g)
    from design.vehicle import mixer_matrix

    M, f_max = mixer_matrix(af), af.thrust_max_per_motor_N
    clamped = 0
    for t, y, valid, invalid in _inputs(g, seconds=2.0):
        r = core.step(t, y, valid, REF, invalid)
        core.propagate(r.du)
        assert ((r.motors >= 0.0) & (r.motors <= 0.24)).all()
        if core.wire_clamped > clamped:
            clamped = core.wire_clamped
            assert r.saturated
            np.testing.assert_allclose(r.U, M @ (r.motors * f_max), rtol=REL, atol=1e-12)
    assert clamped > 0


def test_motor_lag_is_the_exact_first_order_response(fixture_gains, decision):
    """With a 20 ms motor lag, core_propagate advances the lagged thrusts by
    ``F' = F_c + (F - F_c) a``, ``a = exp(-dt / tau)``, ``F_c = A (du + u0)``."""
    g = fixture_gains
    af = dataclasses.replace(airframe_of_gains(g), motor_time_constant_s=0.02)
    core = Core(g, X0, True, decision=decision, airframe=af)
    from design.vehicle import allocation_matrix

    A = allocation_matrix(af)
    a = math.exp(-g.sample_time_s / 0.02)
    u0 = np.asarray(g.trim_input, dtype=float)
    for t, y, valid, invalid in _inputs(g, seconds=0.5):
        r = core.step(t, y, valid, REF, invalid)
        F0 = core.mem.F_lag.copy()
        core.propagate(r.du)
        Fc = A @ (r.du + u0)
        np.testing.assert_allclose(core.mem.F_lag, Fc + (F0 - Fc) * a, rtol=REL, atol=1e-12)
