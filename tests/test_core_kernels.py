"""companion.core_kernels (compiled Core.step + Core.propagate) against the Python Core.

Differential tests: the inputs the in-process loop (tools.inprocess.InProcessLoop, wire mode)
passes to ``Core.step`` are recorded per tick, then fed to a fresh Python Core and to a fresh
compiled memory (companion.core_kernels.core_memory) step by step.  The discrete outcomes
must be equal at every step: state, sensor, source, wire-clamp flag (and at the end the
clamp count).  The numbers within ``REL`` = 1e-12 relative to ``max(|value|, 1)``: motors
and the estimate fed to the tracker every step, the packed memories (bank, tracker,
decision filters, motor lag) at the end.  Both sides call the same numerical kernels
(companion.kernels); the state machines are Python on one side and compiled rewrites on
the other, so this is two implementations, compared within a tolerance.  Replays are open
loop, so one recording serves several core configurations (FTC off, other decision
statistics, a saturating airframe with motor lag).
"""

from __future__ import annotations

import copy
import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from companion import core_kernels as ck
from companion.app import Core
from companion.decision import DecisionConfig, FaultDecision
from design.gains import load as load_gains
from shared.scenario import load_scenario, parse_scenario
from tools.inprocess import CoreFactory, InProcessLoop

ROOT = Path(__file__).resolve().parents[1]
#: Agreement of the Python core and the compiled one (module docstring).
REL = 1e-12
#: The paper gains of this test session (designed once by conftest's paper_gains_path; a
#: clean checkout has no gains/ folder), set by the fixture ``gains`` below.
GAINS = None


# --------------------------------------------------------------------------- recording
class _Recorder:
    """A Core stand-in for InProcessLoop: records every step's inputs, delegates."""

    def __init__(self, core: Core) -> None:
        self.core = core
        self.inputs: list[tuple] = []

    def step(self, t_s, y, valid, reference, invalid_sensors):
        self.inputs.append((float(t_s), np.array(y, dtype=float), np.array(valid, dtype=bool),
                            np.array(reference, dtype=float), tuple(invalid_sensors)))
        return self.core.step(t_s, y, valid, reference, invalid_sensors)

    def propagate(self, du):
        self.core.propagate(du)

    @property
    def wire_clamped(self) -> int:
        return self.core.wire_clamped


def _record(scenario, factory: CoreFactory, ftc: bool = True) -> list[tuple]:
    rec = _Recorder(factory(np.asarray(scenario.initial_estimate, dtype=float), ftc))
    InProcessLoop(scenario, GAINS, core=rec, record=False).run()
    return rec.inputs


def _short_scenario(name: str, duration_s: float, faults: str):
    """The paper scenario cut to ``duration_s`` with other faults (TOML ``[[fault]]`` text)."""
    text = (ROOT / "shared" / "scenarios" / "paper.toml").read_text()
    text = text[:text.index("[[fault]]")] + faults
    # only the reference points inside the run (the first two, at 0 and 5 s)
    third = text.index("[[reference]]", text.index("[[reference]]", text.index("[[reference]]") + 1) + 1)
    text = text[:third] + text[text.index("[disturbance]"):]
    text = re.sub(r"duration_s = [0-9.]+", f"duration_s = {duration_s}", text, count=1)
    text = text.replace('name = "paper"', f'name = "{name}"', 1)
    return parse_scenario(text, source=name)


# --------------------------------------------------------------------------- replay
def _close(a, b, where: str = "") -> None:
    """``|a - b| <= REL max(|b|, 1)`` elementwise; NaN/inf exactly where the other has them."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape, where
    fin = np.isfinite(b)
    np.testing.assert_array_equal(a[~fin], b[~fin], err_msg=where)
    err = np.abs(a[fin] - b[fin]) / np.maximum(np.abs(b[fin]), 1.0)
    assert err.size == 0 or err.max() <= REL, (where, float(err.max()))


def _replay(core: Core, inputs: list[tuple], link_lost: range = range(0)) -> dict[str, list]:
    """Feed ``inputs`` to ``core`` and to a compiled memory of it; assert they agree.

    ``link_lost``: the steps before which the link is declared lost (and after which it
    is up again), ``Core.set_link_lost`` and the memory's flag alike.
    """
    mem = ck.core_memory(core)
    seen: dict[str, list] = {"state": [], "sensor": [], "source": [], "clamped": 0}
    for k, (t, y, valid, ref, inv) in enumerate(inputs):
        if link_lost and k in (link_lost.start, link_lost.stop):
            lost = k == link_lost.start
            core.set_link_lost(lost)
            mem.ints[ck.I_LINK_LOST] = int(lost)
        clamped_before = core.wire_clamped
        r = core.step(t, y, valid, ref, inv)
        core.propagate(r.du)
        state, sensor, source, motors, xs, clamped = ck.step(mem, t, y, valid, ref, inv)
        where = f"step {k} (t = {t:.3f} s)"
        assert (state, sensor, source) == (r.state, r.sensor, r.source), where
        assert clamped == (core.wire_clamped != clamped_before), where
        _close(motors, r.motors, where)
        _close(xs, r.xhat_source, where)
        seen["state"].append(state)
        seen["sensor"].append(sensor)
        seen["source"].append(source)
        seen["clamped"] += clamped
    # the whole persistent state, not only what the step returns
    _close(mem.bank_f, core.bank._fmem, "bank memory")
    _close(mem.trk_f, core.tracker._fmem, "tracker memory")
    _close(mem.dec_res, core.decision._res, "decision filters")
    _close(mem.dec_chan, core.decision._chan, "decision channel filters")
    _close(mem.F_lag, core._F_lag, "motor lag")
    assert mem.ints[ck.I_WIRE_CLAMPED] == core.wire_clamped
    assert ck.source_names(core) == core.observer_names
    return seen


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module", autouse=True)
def gains(paper_gains_path):
    global GAINS
    GAINS = load_gains(paper_gains_path)
    return GAINS


@pytest.fixture(scope="module")
def factory(gains) -> CoreFactory:
    return CoreFactory(gains)


@pytest.fixture(scope="module")
def paper_inputs(factory) -> list[tuple]:
    return _record(load_scenario("paper"), factory)


# Two simultaneous faults (z and psi bias, 5-8 s): every residual fires, which no incidence
# column matches (ambiguous), then the residuals clear one after the other.
_AMBIGUOUS = """
[[fault]]
sensor = "z"
kind = "bias"
start_s = 5.0
end_s = 8.0
magnitude = 0.5

[[fault]]
sensor = "psi"
kind = "bias"
start_s = 5.0
end_s = 8.0
magnitude = 0.2
"""

# Whole messages missing for longer than the assembly's sensor timeout (0.25 s): position
# (x, y, z, velocity) from 4 s, attitude (psi, attitude) from 4.5 s; position back at 5 s,
# so the first-marked sensor still invalid changes from x to psi.
_DROPOUT = """
[[fault]]
sensor = "local_position_ned"
kind = "dropout"
start_s = 4.0
end_s = 5.0

[[fault]]
sensor = "attitude"
kind = "dropout"
start_s = 4.5
end_s = 5.6
"""


@pytest.fixture(scope="module")
def ambiguous_inputs(factory) -> list[tuple]:
    return _record(_short_scenario("ambiguous", 11.0, _AMBIGUOUS), factory)


@pytest.fixture(scope="module")
def dropout_inputs(factory) -> list[tuple]:
    return _record(_short_scenario("dropout", 7.0, _DROPOUT), factory)


def _fresh(factory: CoreFactory, ftc: bool = True, x0=None, **decision_changes) -> Core:
    """A fresh Core of the paper gains (x0 default: the paper's initial estimate)."""
    x0 = np.asarray(load_scenario("paper").initial_estimate, dtype=float) if x0 is None else x0
    core = factory(None if isinstance(x0, str) else x0, ftc)
    if decision_changes:
        cfg = dataclasses.replace(core.decision.config, **decision_changes)
        core = Core(GAINS, core.bank._x0, ftc, decision=FaultDecision(GAINS.monitored_sensors,
                                                                      cfg))
    return core


def _changes(values: list) -> list:
    """The sequence without repeats (what a run went through)."""
    return [v for i, v in enumerate(values) if i == 0 or v != values[i - 1]]


# --------------------------------------------------------------------------- tests
def test_paper_ftc_on(factory, paper_inputs):
    seen = _replay(_fresh(factory), paper_inputs)
    # isolations of y then z, FTC switches (no_y re-anchored) and the clear in between
    assert ("isolated", "y") in zip(seen["state"], seen["sensor"])
    assert ("isolated", "z") in zip(seen["state"], seen["sensor"])
    assert {"no_y", "no_z", "nominal"} <= set(seen["source"])
    assert "nominal" in _changes(seen["state"])[2:]


def test_paper_ftc_off(factory, paper_inputs):
    seen = _replay(_fresh(factory, ftc=False), paper_inputs)
    assert set(seen["source"]) == {"nominal"}
    assert "isolated" in seen["state"]


def test_ambiguous_and_clear(factory, ambiguous_inputs):
    seen = _replay(_fresh(factory), ambiguous_inputs)
    assert "ambiguous" in seen["state"]
    assert seen["state"][-1] == "nominal"


def test_sensor_invalid_order(factory, dropout_inputs):
    # the link declared lost for a while after the dropouts: it wins over everything
    seen = _replay(_fresh(factory), dropout_inputs, link_lost=range(1500, 1600))
    assert set(seen["state"][1500:1600]) == {"link-lost"}
    assert "link-lost" not in (seen["state"][1499], seen["state"][1600])
    invalid = _changes([s for st, s in zip(seen["state"], seen["sensor"])
                        if st == "sensor-invalid"])
    assert invalid[:2] == ["x", "psi"]
    assert "no_psi" in seen["source"]           # a monitored invalid sensor switches FTC


@pytest.mark.parametrize("changes", [
    {"statistic": "rms"},                                        # moving RMS of the norms
    {"rms_channels": None},                                      # mean part, norm RMS
    {"mean_weights": None, "mean_thresholds": None, "rms_channels": None},  # max, no mean
    {"latch": True, "median_window": 5, "stable_samples": 3},
], ids=["rms", "max-norms", "max-no-mean", "latch-median5"])
def test_decision_configurations(factory, ambiguous_inputs, changes):
    seen = _replay(_fresh(factory, **changes), ambiguous_inputs)
    assert set(seen["state"]) - {"nominal"}      # the faults are seen in every configuration


def test_no_initial_estimate(factory, dropout_inputs):
    """x0 None: the bank starts from the first measurement set."""
    seen = _replay(_fresh(factory, x0="from-y"), dropout_inputs)
    assert "sensor-invalid" in seen["state"]


def test_saturating_airframe_with_motor_lag(factory, ambiguous_inputs):
    """Thrust limits (tracker clipping, anti-windup) and the motor-lag propagation."""
    af = dict(GAINS.airframe, ignore_saturation=False, motor_time_constant_s=0.02,
              thrust_max_per_motor_N=2.0)
    gains = dataclasses.replace(GAINS, airframe=af)
    core = Core(gains, np.asarray(load_scenario("paper").initial_estimate, dtype=float), True,
                decision=_fresh(factory).decision)
    assert core._lag_a is not None
    _replay(core, ambiguous_inputs)
    assert core.tracker.last is not None


def test_wire_clamp_and_non_finite_inputs(factory, ambiguous_inputs):
    """Inputs no plant sends: a huge x (the demand overflows the float32 wire range, so
    desaturate acts), non-finite y (held channels) and a non-finite reference (the
    tracker holds its previous command; hover before the first)."""
    inputs = [tuple(copy.deepcopy(list(s))) for s in ambiguous_inputs[:1500]]
    for k in range(3):                       # NaN reference first: the hover command
        inputs[k][3][:] = np.nan
    for k in range(900, 905):
        inputs[k][1][0] = 1e40
    for k in range(1000, 1003):
        inputs[k][1][2] = np.nan
        inputs[k][1][9] = np.inf
    for k in range(1100, 1102):
        inputs[k][3][1] = np.nan
    seen = _replay(_fresh(factory), inputs)
    assert seen["clamped"] > 0


def test_core_memory_refuses_a_stepped_core(factory, dropout_inputs):
    core = _fresh(factory)
    t, y, valid, ref, inv = dropout_inputs[0]
    core.step(t, y, valid, ref, inv)
    with pytest.raises(ValueError, match="freshly built"):
        ck.core_memory(core)
