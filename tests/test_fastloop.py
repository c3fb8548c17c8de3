"""The compiled in-process engine gives the Python in-process loop's outcomes.

tools.fastloop runs plant, sensors, faults, wire, assembly and the companion core in one
compiled loop; tools.inprocess (wire mode) runs the Python objects both processes run.  For
the same scenario, seed and gains every tick must give the same discrete outcome -- set
time, diagnosis state, sensor and tracker source, rejection counters, clamp count -- and
the true position and reference within ``REL`` = 1e-12 relative to ``max(|value|, 1 m)``
(the numerical kernels are shared, the fault handlers, assembly and state machines are two
implementations; a closed loop could amplify a last-bit difference, the tolerance says by
how much it may).  Bit equality only for the same engine run twice.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from shared.scenario import parse_scenario, scenario_path
from tools.inprocess import CoreFactory, InProcessLoop

#: Agreement of the two engines on continuous values (module docstring).
REL = 1e-12

@pytest.fixture(scope="module")
def factory(paper_gains_path: Path) -> tuple:
    from design.gains import load

    g = load(paper_gains_path)
    return g, CoreFactory(g)


def _scenario(base: str, faults: str, duration_s: float, seed: int = 3,
              rates: dict[str, int] | None = None):
    path = scenario_path(base)
    text = path.read_text()
    for key, hz in (rates or {}).items():   # rewrite lines of the [rates] table
        head, sep, tail = text.partition("[rates]")
        tail, n = re.subn(rf"(?m)^{key} = \d+", f"{key} = {hz}", tail, count=1)
        assert sep and n == 1, key
        text = head + sep + tail
    return parse_scenario(text + faults, source=str(path)).with_overrides(
        duration_s=duration_s, seed=seed)


def _fault(sensor: str, kind: str, params: str = "", start: float = 1.5,
           end: float | None = 4.0) -> str:
    return (f'\n[[fault]]\nsensor = "{sensor}"\nkind = "{kind}"\nstart_s = {start}\n'
            + (f"end_s = {end}\n" if end is not None else "") + params + "\n")


def _both(sc, factory, ftc: bool = True):
    from tools.fastloop import run_scenario as run_fast

    gains, f = factory
    x0 = np.asarray(sc.initial_estimate, dtype=float)
    ref = InProcessLoop(sc, gains, f(x0, ftc), wire=True).run()
    fast = run_fast(sc, gains, f(x0, ftc))
    return ref, fast


def _assert_same(ref, fast) -> None:
    assert fast.ticks == ref.ticks
    np.testing.assert_array_equal(fast.t_s, ref.t_s)
    for name in ("state", "sensor", "source"):
        a, b = getattr(ref, name), getattr(fast, name)
        bad = next((k for k, (u, v) in enumerate(zip(a, b)) if u != v), None)
        assert bad is None, (f"{name} differs first at tick {bad} (t = {ref.t_s[bad]:.3f} s): "
                             f"python {a[bad]!r}, compiled {b[bad]!r}")
    for name in ("position", "reference"):
        a, b = getattr(fast, name), getattr(ref, name)
        assert a.shape == b.shape and np.isfinite(b).all(), name
        err = np.abs(a - b) / np.maximum(np.abs(b), 1.0)
        assert err.max() <= REL, (name, float(err.max()))
    assert fast.rejected == ref.rejected
    assert fast.clamped == ref.clamped
    assert fast.finite == ref.finite


CASES = {
    "fault-free": ("paper-fault-free", "", 3.0),
    "bias-y": ("paper-fault-free", _fault("y", "bias", "magnitude = 0.5"), 6.0),
    "drift-z": ("paper-fault-free", _fault("z", "drift", "rate = 0.2"), 6.0),
    "sinusoid-psi": ("paper-fault-free",
                     _fault("psi", "sinusoid", "amplitude = 0.2\nfrequency_hz = 1.0"), 6.0),
    "noise-x": ("paper-fault-free", _fault("x", "noise", "sigma = 0.3"), 5.0),
    "spikes-z": ("paper-fault-free",
                 _fault("z", "spikes", "probability = 0.05\nmagnitude = 0.5"), 5.0),
    "scale-x": ("paper-fault-free", _fault("x", "scale", "factor = 1.5"), 5.0),
    "stuck-y": ("paper-fault-free", _fault("y", "stuck"), 5.0),
    "stuck-value-psi": ("paper-fault-free", _fault("psi", "stuck", "value = 0.3"), 5.0),
    "dropout-x-long": ("paper-fault-free", _fault("x", "dropout", end=None), 4.0),
    "garbage-gyro": ("paper-fault-free", _fault("gyro_x", "garbage", end=2.0), 4.0),
    "garbage-baro": ("paper-fault-free", _fault("z_baro", "garbage", end=2.0), 4.0),
    "mag-heading-bias": ("paper-fault-free", _fault("psi_mag", "bias", "magnitude = 0.3"),
                         4.0),
    "attitude-dropout": ("paper-fault-free", _fault("attitude", "dropout", end=2.5), 4.0),
    "imu-intermittent": ("paper-fault-free",
                         _fault("highres_imu", "intermittent", "period_s = 0.2"), 4.0),
    "slow-position": ("paper-fault-free",
                      _fault("local_position_ned", "slow", "rate_hz = 25"), 4.0),
    "delayed-velocity": ("paper-fault-free", _fault("v", "delayed", "delay_s = 0.048"), 4.0),
    "two-faults": ("paper-fault-free", _fault("y", "bias", "magnitude = 0.5")
                   + _fault("y", "scale", "factor = 2.0"), 5.0),
}

#: Slower messages, magnetometer and barometer than the control rate (held channels,
#: fields_updated bits clear, the attitude-age rule of the magnetometer heading).
SLOW_RATES = {"local_position_ned": 50, "attitude": 125, "mag": 25, "baro": 25}


@pytest.mark.parametrize("case", sorted(CASES))
def test_compiled_engine_matches_the_python_loop(case: str, factory: tuple) -> None:
    base, faults, duration = CASES[case]
    ref, fast = _both(_scenario(base, faults, duration), factory)
    _assert_same(ref, fast)


@pytest.mark.parametrize("case", ["fault-free", "bias-y", "mag-heading-bias", "garbage-baro"])
def test_compiled_engine_matches_at_slower_sensor_rates(case: str, factory: tuple) -> None:
    base, faults, duration = CASES[case]
    ref, fast = _both(_scenario(base, faults, duration, rates=SLOW_RATES), factory)
    _assert_same(ref, fast)


def test_paper_scenario_matches_and_isolates(factory: tuple) -> None:
    from shared.scenario import load_scenario
    from tools import metrics

    sc = load_scenario("paper")
    ref, fast = _both(sc, factory)
    _assert_same(ref, fast)
    changes = [(c.state, c.sensor) for c in
               metrics.changes_from_samples(fast.t_s, fast.state, fast.sensor)]
    assert ("isolated", "y") in changes and ("isolated", "z") in changes


def test_ftc_off_matches(factory: tuple) -> None:
    sc = _scenario("paper-fault-free", _fault("y", "bias", "magnitude = 0.5"), 5.0)
    ref, fast = _both(sc, factory, ftc=False)
    _assert_same(ref, fast)
    assert set(fast.source) == {"nominal"}


def test_a_run_does_not_change_the_core_it_was_given(factory: tuple) -> None:
    """The engine copies the core's state: two runs from one core give the same numbers."""
    from tools.fastloop import run_scenario as run_fast

    gains, f = factory
    sc = _scenario("paper-fault-free", _fault("y", "bias", "magnitude = 0.5"), 4.0)
    core = f(np.asarray(sc.initial_estimate, dtype=float), True)
    a = run_fast(sc, gains, core)
    b = run_fast(sc, gains, core)
    np.testing.assert_array_equal(a.position, b.position)
    assert a.state == b.state


def test_timed_run_gives_the_same_numbers_and_fills_the_cycle_table(factory: tuple) -> None:
    """tools.bench_kernels times the real loop: timing must not change a result."""
    from tools import loop_kernel
    from tools.fastloop import FastLoop

    gains, f = factory
    sc = _scenario("paper-fault-free", _fault("y", "bias", "magnitude = 0.5"), 3.0)
    x0 = np.asarray(sc.initial_estimate, dtype=float)
    plain = FastLoop(sc, gains, f(x0, True)).run()
    tm = np.zeros(loop_kernel.N_PARTS + 2)
    timed = FastLoop(sc, gains, f(x0, True)).run(cycles=tm)
    np.testing.assert_array_equal(timed.position, plain.position)
    assert timed.state == plain.state and timed.source == plain.source
    assert tm[loop_kernel.N_PARTS + 1] == plain.ticks        # one core step per tick
    assert np.all(tm[:loop_kernel.N_PARTS] > 0)
    assert tm[loop_kernel.N_PARTS] >= tm[:loop_kernel.N_PARTS].sum()


def test_cli_engines_print_the_same_diagnoses(capsys: pytest.CaptureFixture,
                                              paper_gains_path: Path) -> None:
    """python -m tools.inprocess --engine python|compiled (and tools.fastloop) agree."""
    from tools import fastloop, inprocess

    common = ["--gains", str(paper_gains_path), "--scenario", "paper", "--duration-s", "22", "--json"]
    outs = []
    for run in (lambda: inprocess.main(common + ["--engine", "python"]),
                lambda: inprocess.main(common + ["--engine", "compiled", "--repeat", "2"]),
                lambda: fastloop.main(common)):
        assert run() == 0
        outs.append(json.loads(capsys.readouterr().out))
    py, comp, fast = outs
    assert py["engine"] == "python" and comp["engine"] == fast["engine"] == "compiled"
    assert py["changes"] == comp["changes"] == fast["changes"]
    assert ["isolated", "y"] in [c[1:] for c in py["changes"]]
    assert len(comp["wall_s"]) == 2 and comp["compute_median_us"] is None
    assert py["compute_median_us"] > 0
