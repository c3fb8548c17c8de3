"""Issue 14, FDI beyond the paper, through the compiled in-process engine (tools.inprocess):
a stuck magnetometer while the yaw turns is isolated as ``mag`` (not ``psi``) and the
vehicle keeps flying, a barometer drift as ``baro`` (not ``z``), the paper scenario still
isolates y and z; with FTC off the stuck magnetometer throws the vehicle and the companion
diagnoses ``loss-of-control``.  And the FTC selector's consistency fall-back, scripted.

Gains: the default design (every unit the isolability analysis admits).  Scenarios:
tests/scenarios/stuck-mag.toml and baro-drift.toml (paper airframe, disturbance and noise;
the yaw reference turns from 22 s in three 1 rad steps 2 s apart, then one back; the fault
from 22 s).

Stated bounds (measured on seeds 1-4 when written, in brackets):

* the first verdict after the onset that names one unit is the faulty one, within
  ISOLATE_MAX_S of the onset (stuck mag 0.84-0.90 s, baro drift 1.29-1.68 s; before that
  the decision reports the group ``psi|mag`` from 0.55-0.65 s / ``z|baro`` from 0.82-0.98 s,
  and FTC flies on the group's safe observer); never the wrong unit of the pair;
* the true tilt stays below MAX_TILT_DEG (9.9-10.3 deg) and no loss of control;
* paper: y detected within PAPER_DETECT_S of 20 s (0.088-0.092 s) and isolated y, z
  detected within PAPER_DETECT_S of 45 s (0.044-0.048 s) and isolated z;
* FTC off on the stuck magnetometer: ``loss-of-control`` (tilt 177 deg, diagnosed at
  27.7-30.2 s, seeds 1-2).

These figures are for the tracker committed with this test (alpha 2, yaw responds within
about a second).  A stuck magnetometer is visible only while the heading changes (the gyro
contradicts it); on a slower yaw loop no_psi's residual stays below its threshold and the
verdict stays the group ``psi|mag`` (honest, and FTC still flies on ``no_psi|mag``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion import core_kernels as ck
from companion.decision import DecisionConfig, FaultDecision
from design.gains import load
from shared.scenario import load_scenario
from tools import metrics
from tools.inprocess import CoreFactory, InProcessLoop

HERE = Path(__file__).resolve().parent
STUCK_MAG = HERE / "scenarios" / "stuck-mag.toml"
BARO_DRIFT = HERE / "scenarios" / "baro-drift.toml"
STUCK_MAG_REALISTIC = HERE / "scenarios" / "stuck-mag-realistic.toml"
SEEDS = (1, 2, 3)
ONSET_S = 22.0
ISOLATE_MAX_S = 3.0
MAX_TILT_DEG = 30.0
PAPER_DETECT_S = 0.3


@pytest.fixture(scope="module")
def factory(paper_gains_path) -> CoreFactory:
    return CoreFactory(load(paper_gains_path))


def _run(factory: CoreFactory, scenario, seed: int, ftc: bool = True):
    sc = load_scenario(scenario).with_overrides(seed=seed)
    core = factory(np.asarray(sc.initial_estimate, dtype=float), ftc)
    r = InProcessLoop(sc, factory.gains, core).run()
    return r, metrics.changes_from_samples(r.t_s, r.state, r.sensor)


def _first_unit(changes, t0: float):
    """(time, unit) of the first isolated verdict after t0 that names one unit."""
    return next(((c.t_s, c.sensor) for c in changes
                 if c.t_s >= t0 and c.state == "isolated" and c.sensor and "|" not in c.sensor),
                (None, None))


@pytest.mark.parametrize("scenario,unit,other,source", [
    (STUCK_MAG, "mag", "psi", "no_mag"), (BARO_DRIFT, "baro", "z", "no_baro")])
@pytest.mark.parametrize("seed", SEEDS)
def test_redundant_source_fault_is_isolated_on_its_unit(factory, scenario, unit, other,
                                                        source, seed):
    r, changes = _run(factory, scenario, seed)
    assert all(c.state == "nominal" for c in changes if 5.0 <= c.t_s < ONSET_S)
    t, got = _first_unit(changes, ONSET_S)
    assert got == unit and t - ONSET_S <= ISOLATE_MAX_S, changes
    assert not any(c.sensor == other for c in changes), changes
    assert r.state[-1] == "isolated" and r.sensor[-1] == unit
    assert r.source[-1] == source
    assert r.max_tilt_deg < MAX_TILT_DEG
    assert r.loss_of_control_s is None and r.finite


@pytest.mark.parametrize("seed", (1, 2))
def test_realistic_stuck_magnetometer_is_mag(tmp_path_factory, seed):
    """small_quad, GPS-like noise, 50 Hz magnetometer, wind (the realistic scenario's
    sensors; gains designed for them, as tools.sitl does): the same verdict (measured seeds
    1-4: mag 0.61-0.81 s after onset, tilt 8.8-24.9 deg)."""
    from tools.sitl import ensure_gains

    sc = load_scenario(STUCK_MAG_REALISTIC)
    d = tmp_path_factory.mktemp("realistic")
    g = load(ensure_gains(sc, d / "run", None, cache_dir=HERE.parent / "runs" / ".gains-cache"))
    fac = CoreFactory(g)
    r, changes = _run(fac, STUCK_MAG_REALISTIC, seed)
    t, got = _first_unit(changes, ONSET_S)
    assert got == "mag" and t - ONSET_S <= ISOLATE_MAX_S, changes
    assert not any(c.sensor == "psi" for c in changes), changes
    assert r.max_tilt_deg < MAX_TILT_DEG and r.loss_of_control_s is None


@pytest.mark.parametrize("seed", (1, 2))
def test_paper_scenario_still_isolates_y_and_z(factory, seed):
    r, changes = _run(factory, "paper", seed)
    for onset, unit in ((20.0, "y"), (45.0, "z")):
        det = next(c.t_s for c in changes if c.t_s >= onset and c.state != "nominal")
        assert det - onset <= PAPER_DETECT_S
        t, got = _first_unit(changes, onset)
        assert got == unit and t - onset <= 0.5, changes
    assert r.loss_of_control_s is None


def test_ftc_off_stuck_mag_is_a_loss_of_control(factory):
    r, changes = _run(factory, STUCK_MAG, 1, ftc=False)
    assert r.loss_of_control_s is not None and r.loss_of_control_s > ONSET_S
    assert r.state[-1] == "loss-of-control"
    assert r.max_tilt_deg > ck.LOC_TILT_DEG
    out = metrics.control_outcome(r.t_s, r.tilt, r.position, r.reference, changes)
    assert out["lost"] and out["diagnosed_s"] == pytest.approx(r.loss_of_control_s, abs=0.01)


# --------------------------------------------------------------------------- the selector
SENSORS = ("x", "y", "z", "psi")


def _selector_memory():
    """A fresh core memory on the scaffolding gains (thresholds 1), the state codes, the
    code of x and a function naming the current source."""
    from _fixture_gains import cached_fixture_gains

    g = cached_fixture_gains()
    dec = FaultDecision(SENSORS, DecisionConfig(thresholds=(1.0,) * 4))
    mem = ck.build_memory(g, None, True, dec)
    names = [o.name for o in g.observers]
    return (mem, {n: i for i, n in enumerate(ck.STATE_CODES)}, ck.SENSOR_CODES.index("x"),
            lambda: names[mem.ints[ck.I_SOURCE]])


def test_selector_falls_back_when_the_selected_observers_own_residual_fires():
    """Isolated x -> no_x; no_x's own residual (GOS residual 0) fires -> back to nominal,
    counted, and held there for the episode; a new episode may switch again.  Before the
    switch: a target whose own residual is above its threshold is not taken."""
    mem, S, X, src = _selector_memory()
    stats = mem.dec_res[mem.ints[ck.I_STAT_ROW]]
    stats[0] = 2.0                              # no_x's own statistic above its threshold
    ck.select(0.0, S["isolated"], X, mem)
    assert src() == "nominal"                   # not yet
    stats[0] = 0.1
    ck.select(0.004, S["isolated"], X, mem)
    assert src() == "no_x" and mem.ints[ck.I_FALLBACKS] == 0
    mem.ints[ck.I_FIRED_MASK] |= 1              # residual of no_x fires: inconsistent
    ck.select(0.008, S["ambiguous"], -1, mem)
    assert src() == "nominal" and mem.ints[ck.I_FALLBACKS] == 1
    assert mem.fs[ck.F_FALLBACK_T] == pytest.approx(0.008)
    mem.ints[ck.I_FIRED_MASK] = 0
    ck.select(0.012, S["isolated"], X, mem)
    assert src() == "nominal"                   # held for the episode
    ck.select(0.016, S["nominal"], -1, mem)
    ck.select(0.020, S["isolated"], X, mem)
    assert src() == "no_x"                      # a new episode


def test_selector_holds_when_every_residual_fires():
    """Isolated x -> no_x; then every residual fires (no_x's among them): nothing points
    at no_x in particular, and the nominal observer still reads x, so no_x is held (no
    fall-back).  Measured: realistic, x sinusoid 1 m at 1 Hz, seed 2 -- the fall-back to
    the nominal observer chased the sinusoid to a loss of control (tilt 172 deg); held,
    the tilt stays under 35 deg."""
    mem, S, X, src = _selector_memory()
    ck.select(0.0, S["isolated"], X, mem)
    assert src() == "no_x"
    mem.ints[ck.I_FIRED_MASK] = (1 << len(SENSORS)) - 1               # every residual
    ck.select(0.004, S["ambiguous"], -1, mem)
    assert src() == "no_x" and mem.ints[ck.I_FALLBACKS] == 0
    mem.ints[ck.I_FIRED_MASK] = 0b0011                                # no_x's and one more
    ck.select(0.008, S["ambiguous"], -1, mem)
    assert src() == "nominal" and mem.ints[ck.I_FALLBACKS] == 1


def test_group_verdict_selects_the_groups_safe_observer(paper_gains_path):
    """The design makes one observer per group (every channel but the group's); FTC flies
    on it while the group is the verdict."""
    g = load(paper_gains_path)
    names = [o.name for o in g.observers]
    assert {"no_z|baro", "no_psi|mag"} <= set(names)
    safe = g.isolability["safe_observers"]
    assert safe["z|baro"] == "no_z|baro" and safe["psi|mag"] == "no_psi|mag"
    # the two units without an observer (attitude: LMIs infeasible; velocity: left out)
    # fire every residual alike; nothing leaves both out and stays observable
    assert safe["attitude|velocity"] is None
    assert g.observer("no_psi|mag").dead_reckoned_states == ("psi",)
    dec = FaultDecision(g.monitored_sensors, DecisionConfig(thresholds=(1.0,) * len(
        g.monitored_sensors)))
    mem = ck.build_memory(g, None, True, dec)
    groups = ck.verdict_codes(g)[2]
    code = len(ck.SENSOR_CODES) + groups.index("psi|mag")
    ck.select(0.0, ck.STATE_CODES.index("isolated"), code, mem)
    assert names[mem.ints[ck.I_SOURCE]] == "no_psi|mag"
