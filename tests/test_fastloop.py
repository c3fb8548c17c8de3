"""The in-process engine (tools.inprocess, one compiled loop) against known outcomes.

* the paper scenario: the y sinusoid detected at 20.092 s and isolated as y, cleared at
  about 25.16 s (27.58 s before the outlier gate: a gated run that ends restarts the
  decision, companion.kernels.bank_gate); the z bias detected at 45.048 s (z has two
  sources and is not gated) and isolated as z; no alarm before the
  first onset (the behaviour the paper run is known for, within ``DETECT_TOL_S``);
* a fault of each monitored sensor is isolated as that sensor after its onset, and never
  alarmed before it; a fault-free run raises no alarm, rejects nothing, clamps nothing;
* determinism on this machine: the same scenario and seed twice give bit-identical
  trajectories and diagnoses, another seed another trajectory;
* a run does not change the core it is given; a timed run (cycle counters) gives the same
  numbers; the CLI and its alias print the same diagnosis changes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from shared.scenario import load_scenario, parse_scenario, scenario_path
from tools import metrics
from tools.inprocess import CoreFactory, InProcessLoop, run_scenario

#: How far (s) a detection may stand from the paper run's known time (2.5 ticks).
DETECT_TOL_S = 0.01
#: How far (s) the clearing of the y fault may stand from about 25.16 s.
CLEAR_TOL_S = 0.05


@pytest.fixture(scope="module")
def factory(paper_gains_path: Path) -> tuple:
    from design.gains import load

    g = load(paper_gains_path)
    return g, CoreFactory(g)


def _scenario(faults: str, duration_s: float, seed: int = 3):
    path = scenario_path("paper-fault-free")
    return parse_scenario(path.read_text() + faults, source=str(path)).with_overrides(
        duration_s=duration_s, seed=seed)


def _fault(sensor: str, kind: str, params: str = "", start: float = 1.5,
           end: float | None = 4.0) -> str:
    return (f'\n[[fault]]\nsensor = "{sensor}"\nkind = "{kind}"\nstart_s = {start}\n'
            + (f"end_s = {end}\n" if end is not None else "") + params + "\n")


def _run(sc, factory, ftc: bool = True):
    gains, f = factory
    return InProcessLoop(sc, gains, f(np.asarray(sc.initial_estimate, dtype=float), ftc)).run()


def _changes(res):
    return metrics.changes_from_samples(res.t_s, res.state, res.sensor)


def test_paper_scenario_known_detections(factory: tuple) -> None:
    sc = load_scenario("paper")
    res = _run(sc, factory)
    assert res.ticks == sc.n_ticks and res.finite and not res.rejected
    ch = _changes(res)
    alarms = [c for c in ch if c.state != "nominal"]
    first_y = next(c for c in alarms if c.t_s < 30.0)
    assert first_y.t_s == pytest.approx(20.092, abs=DETECT_TOL_S), ch
    iso_y = [c for c in alarms if c.state == "isolated" and c.t_s < 30.0]
    assert iso_y and {c.sensor for c in iso_y} == {"y"}, ch
    cleared = next(c for c in ch if c.state == "nominal" and c.t_s > first_y.t_s)
    assert cleared.t_s == pytest.approx(25.16, abs=CLEAR_TOL_S), ch
    first_z = next(c for c in alarms if c.t_s > 30.0)
    assert first_z.t_s == pytest.approx(45.048, abs=DETECT_TOL_S), ch
    iso_z = [c for c in alarms if c.state == "isolated" and c.t_s > 30.0]
    assert iso_z and {c.sensor for c in iso_z} == {"z"}, ch
    assert all(c.t_s >= 20.0 for c in alarms), "an alarm before the first onset"
    # FTC: the tracker is fed by the observer that ignores the isolated sensor
    assert {"no_y", "no_z"} <= set(res.source)


ISOLATED = {
    "bias-y": ("y", _fault("y", "bias", "magnitude = 0.5"), 6.0),
    "drift-z": ("z", _fault("z", "drift", "rate = 0.5"), 6.0),
    "bias-x": ("x", _fault("x", "bias", "magnitude = 0.5"), 6.0),
    "bias-psi": ("psi", _fault("psi", "bias", "magnitude = 0.3"), 6.0),
}


@pytest.mark.parametrize("case", sorted(ISOLATED))
def test_a_sensor_fault_is_isolated_as_that_sensor(case: str, factory: tuple) -> None:
    sensor, faults, duration = ISOLATED[case]
    res = _run(_scenario(faults, duration), factory)
    ch = _changes(res)
    assert all(c.t_s >= 1.5 for c in ch if c.state != "nominal"), ch   # onset 1.5 s
    isolated = [c.sensor for c in ch if c.state == "isolated"]
    # the unit, possibly after its group (a psi bias looks like a mag bias until the step's
    # transient has reached no_mag's residual): never another unit
    units = [s for s in isolated if "|" not in s]
    assert units and set(units) == {sensor}, ch
    assert all(sensor in s.split("|") for s in isolated), ch
    assert res.finite


def test_fault_free_run_is_quiet(factory: tuple) -> None:
    res = _run(_scenario("", 6.0), factory)
    assert set(res.state) == {"nominal"} and set(res.source) == {"nominal"}
    assert not res.rejected and res.clamped == 0 and res.finite


def test_same_seed_twice_is_bit_identical(factory: tuple) -> None:
    sc = _scenario(_fault("y", "sinusoid", "amplitude = 0.3\nfrequency_hz = 1.0"), 4.0)
    a, b = _run(sc, factory), _run(sc, factory)
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.t_s, b.t_s)
    assert (a.state, a.sensor, a.source) == (b.state, b.sensor, b.source)
    c = _run(sc.with_overrides(seed=sc.seed + 1), factory)
    assert not np.array_equal(a.position, c.position)


def test_ftc_off_keeps_the_nominal_observer(factory: tuple) -> None:
    res = _run(_scenario(_fault("y", "bias", "magnitude = 0.5"), 5.0), factory, ftc=False)
    assert set(res.source) == {"nominal"}
    assert "isolated" in res.state


def test_a_run_does_not_change_the_core_it_was_given(factory: tuple) -> None:
    """The engine copies the core's state: two runs from one core give the same numbers."""
    gains, f = factory
    sc = _scenario(_fault("y", "bias", "magnitude = 0.5"), 4.0)
    core = f(np.asarray(sc.initial_estimate, dtype=float), True)
    a = run_scenario(sc, gains, core)
    b = run_scenario(sc, gains, core)
    np.testing.assert_array_equal(a.position, b.position)
    assert a.state == b.state


def test_timed_run_gives_the_same_numbers_and_fills_the_cycle_table(factory: tuple) -> None:
    """tools.bench_kernels times the real loop: timing must not change a result."""
    from tools import loop_kernel

    gains, f = factory
    sc = _scenario(_fault("y", "bias", "magnitude = 0.5"), 3.0)
    x0 = np.asarray(sc.initial_estimate, dtype=float)
    plain = InProcessLoop(sc, gains, f(x0, True)).run()
    tm = np.zeros(loop_kernel.N_PARTS + 2)
    timed = InProcessLoop(sc, gains, f(x0, True)).run(cycles=tm)
    np.testing.assert_array_equal(timed.position, plain.position)
    assert timed.state == plain.state and timed.source == plain.source
    assert tm[loop_kernel.N_PARTS + 1] == plain.ticks        # one core step per tick
    assert np.all(tm[:loop_kernel.N_PARTS] > 0)
    assert tm[loop_kernel.N_PARTS] >= tm[:loop_kernel.N_PARTS].sum()


def test_cli_and_its_alias_print_the_same_diagnoses(capsys: pytest.CaptureFixture,
                                                    paper_gains_path: Path) -> None:
    """python -m tools.inprocess and python -m tools.fastloop (the alias) agree."""
    from tools import fastloop, inprocess

    common = ["--gains", str(paper_gains_path), "--scenario", "paper", "--duration-s", "22",
              "--json"]
    assert inprocess.main(common + ["--repeat", "2"]) == 0
    one = json.loads(capsys.readouterr().out)
    assert fastloop.main(common) == 0
    alias = json.loads(capsys.readouterr().out)
    assert one["changes"] == alias["changes"]
    assert ["isolated", "y"] in [c[1:] for c in one["changes"]]
    assert len(one["wall_s"]) == 2 and one["ticks"] == 22 * 250
