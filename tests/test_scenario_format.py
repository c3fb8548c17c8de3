"""The scenario format of issue 14: moving references, random loss, slow at any rate, delay.

* ``[[reference]]`` ``ramp`` and ``psi_rate_rad_s``: parsing and validation (file, line and
  field of each problem); the one compiled evaluation (:func:`shared.reference.reference_at`)
  against a dense numpy formula of the documented semantics (held, ramp midpoint, yaw rate at
  a given time, the last entry held) and against the old piecewise-constant rule on the
  built-ins (old files mean what they meant); the companion's ``ReferenceSchedule.at``
  (built as the companion builds it) and a short in-process run follow the same values;
* ``loss`` (on a channel, a group, a message, a raw field): the fraction of samples lost
  over a long window within 5 binomial sigmas of the stated probability (``|k - N p| <= 5
  sqrt(N p (1 - p))``; seeded, so the test is deterministic, and the bound says it is not a
  tuned number); reproducible per seed;
* ``slow`` at rates that do not divide the nominal one: the refreshed ticks are exactly the
  first nominal refresh at or after each ``n / rate_hz`` (integer arithmetic here);
* ``delayed``: a known ramp signal, sent ``delay_s`` late to the tick.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from plant_sim.sensors import SensorSet, SensorSuite
from plant_sim.session import seed_streams
from plant_sim.testing import scenario_text
from shared.channels import RAW_CHANNELS, RAW_INDEX
from shared.errors import ScenarioError
from shared.reference import reference_table, reference_values
from shared.scenario import Scenario, load_scenario, parse_scenario

TICK = 0.004                      # s, control tick of scenario_text (250 Hz)


# --------------------------------------------------------------------------- helpers
def _ref(t: float, x: float, y: float, z: float, psi: float, extra: str = "") -> str:
    return (f"[[reference]]\nt_s = {t}\nx_m = {x}\ny_m = {y}\nz_m = {z}\npsi_rad = {psi}\n"
            f"{extra}\n")


#: A schedule with every kind of entry: held, ramp, yaw rate, ramp + yaw rate, held last.
MOVING = (_ref(0.0, 0.0, 0.0, 0.0, 0.5)
          + _ref(1.0, 0.0, 0.0, 0.0, 0.5, "ramp = true")
          + _ref(3.0, 2.0, -1.0, 1.0, 1.5, "psi_rate_rad_s = 0.4")
          + _ref(5.0, 2.0, -1.0, 1.0, 2.3, "ramp = true\npsi_rate_rad_s = -0.2")
          + _ref(7.0, 1.0, 1.0, 0.0, 1.9, "psi_rate_rad_s = 0.0"))


def _err(text: str) -> ScenarioError:
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(text, source="t.toml")
    return ei.value


def _issue(e: ScenarioError, field: str):
    hit = [i for i in e.issues if i.field == field]
    assert hit, [str(i) for i in e.issues]
    return hit[0]


def _dense_reference(entries: list[dict], t: np.ndarray) -> np.ndarray:
    """The documented semantics, vectorised in numpy, entry by entry (independent code)."""
    out = np.empty((len(t), 4))
    ts = np.array([e["t_s"] for e in entries])
    for j, e in enumerate(entries):
        hi = ts[j + 1] if j + 1 < len(entries) else np.inf
        m = (t >= ts[j]) & (t < hi) if j else (t < hi)      # before t_0: the first entry
        tau = np.maximum(t[m] - ts[j], 0.0)
        w0 = np.array([e["x_m"], e["y_m"], e["z_m"], e["psi_rad"]])
        if e.get("ramp"):
            n = entries[j + 1]
            w1 = np.array([n["x_m"], n["y_m"], n["z_m"], n["psi_rad"]])
            out[m] = w0 + (tau / (hi - ts[j]))[:, None] * (w1 - w0)
        else:
            out[m] = w0
        if e.get("psi_rate_rad_s", 0.0):
            out[m, 3] = e["psi_rad"] + e["psi_rate_rad_s"] * tau
    return out


def _moving_scenario(duration: float = 9.0) -> Scenario:
    return parse_scenario(scenario_text(extra=MOVING, duration_s=duration))


def _suite_run(sc: Scenario, states: np.ndarray | None = None) -> list[SensorSet]:
    """Sensor sets of every tick; the true state constant, or ``states[k]`` at tick k."""
    _, noise_seed, fault_seed = seed_streams(sc.seed)
    suite = SensorSuite(sc, noise_seed, fault_seed)
    x = np.array(sc.initial_state, dtype=float)
    U = np.array([sc.airframe.hover_thrust_N, 0.0, 0.0, 0.0])
    out = []
    for k in range(sc.n_ticks):
        xk = x if states is None else np.ascontiguousarray(states[k])
        out.append(suite.measure(k, k * sc.rates.tick_us, xk, U))
    return out


def _fault(sensor: str, kind: str, params: str, start: float, end: float | None) -> str:
    return (f'[[fault]]\nsensor = "{sensor}"\nkind = "{kind}"\nstart_s = {start}\n'
            + ("" if end is None else f"end_s = {end}\n") + params + "\n")


def _fresh_bits(sets: list[SensorSet], name: str) -> np.ndarray:
    bit = RAW_CHANNELS[RAW_INDEX[name]].imu_bits
    return np.array([s.highres_imu is not None and bool(s.highres_imu.fields_updated & bit)
                     for s in sets])


# --------------------------------------------------------------------------- parsing
def test_moving_reference_parses_with_its_fields() -> None:
    sc = _moving_scenario()
    assert [p.ramp for p in sc.reference] == [False, True, False, True, False]
    assert [p.psi_rate_rad_s for p in sc.reference] == [0.0, 0.0, 0.4, -0.2, 0.0]
    d = sc.to_dict()["reference"]
    assert d[3]["ramp"] is True and d[3]["psi_rate_rad_s"] == -0.2
    # An old file: the new fields default to a held entry.
    paper = load_scenario("paper")
    assert all(not p.ramp and p.psi_rate_rad_s == 0.0 for p in paper.reference)


@pytest.mark.parametrize("extra,field,words", [
    (_ref(0, 0, 0, 0, 0, 'ramp = "yes"') + _ref(1, 1, 1, 1, 0), "reference[1].ramp",
     "true or false"),
    (_ref(0, 0, 0, 0, 0) + _ref(1, 1, 1, 1, 0, "ramp = true"), "reference[2].ramp",
     "last entry cannot ramp"),
    (_ref(0, 0, 0, 0, 0, "psi_rate_rad_s = 30.0"), "reference[1].psi_rate_rad_s",
     "not degrees"),
    (_ref(0, 0, 0, 0, 0, 'psi_rate_rad_s = "fast"'), "reference[1].psi_rate_rad_s",
     "finite number"),
    (_ref(0, 0, 0, 0, 0, "rampe = true"), "reference[1].rampe", "unknown field"),
    (_fault("x", "loss", "probability = 1.5", 0.1, None), "fault[1].probability", "[0, 1]"),
    (_fault("x", "loss", "", 0.1, None), "fault[1].probability", "missing"),
    (_fault("w", "slow", "rate_hz = 0", 0.1, None), "fault[1].rate_hz", "positive"),
    (_fault("w", "slow", "rate_hz = 250", 0.1, None), "fault[1].rate_hz", "below"),
])
def test_bad_entries_name_file_line_and_field(extra: str, field: str, words: str) -> None:
    text = scenario_text(extra=extra)
    issue = _issue(_err(text), field)
    assert issue.file == "t.toml" and words in issue.message, str(issue)
    key = field.split(".")[-1]
    line = text.splitlines()[issue.line - 1]
    assert (line.startswith("[") if words == "missing" else line.startswith(key)), line


def test_slow_accepts_any_rate_below_the_target_rate() -> None:
    # 7 Hz and 33.3 Hz do not divide 250 Hz; a message target's nominal rate is its message's
    # (HIGHRES_IMU at 250 Hz, although its mag fields refresh at 50 Hz).
    extra = ("[rates]\nmag = 50\n" + _fault("w", "slow", "rate_hz = 7", 0.1, None)
             + _fault("mag_x", "slow", "rate_hz = 33.3", 0.1, None)
             + _fault("highres_imu", "slow", "rate_hz = 100", 0.1, None))
    sc = parse_scenario(scenario_text(extra=extra))
    assert [f.params["rate_hz"] for f in sc.faults] == [7.0, 33.3, 100.0]
    e = _err(scenario_text(extra="[rates]\nmag = 50\n"
                           + _fault("mag_x", "slow", "rate_hz = 60", 0.1, None)))
    assert "(50 Hz)" in _issue(e, "fault[1].rate_hz").message


# --------------------------------------------------------------------------- the kernel
def test_reference_kernel_known_answers() -> None:
    rows = [(0.0, 1.0, 2.0, 3.0, 0.5),                        # held
            (2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0),              # ramp to the next entry
            (4.0, 4.0, -2.0, 1.0, 1.0, 0.5, 0.0),             # yaw rate
            (6.0, 5.0, 5.0, 5.0, -1.0)]                        # last: held to the end
    tb = reference_table(rows)
    assert reference_values(tb, 1.999).tolist() == [1.0, 2.0, 3.0, 0.5]
    assert reference_values(tb, -1.0).tolist() == [1.0, 2.0, 3.0, 0.5]     # before t_0
    assert np.allclose(reference_values(tb, 3.0), [2.0, -1.0, 0.5, 0.5], atol=1e-15, rtol=0)
    assert reference_values(tb, 4.0).tolist() == [4.0, -2.0, 1.0, 1.0]
    assert np.allclose(reference_values(tb, 5.5), [4.0, -2.0, 1.0, 1.75], atol=1e-15, rtol=0)
    assert reference_values(tb, 6.0).tolist() == [5.0, 5.0, 5.0, -1.0]
    assert reference_values(tb, 1e6).tolist() == [5.0, 5.0, 5.0, -1.0]
    # Unsorted input is sorted; a ramp on the last entry and duplicate times are refused.
    assert np.array_equal(reference_table(rows[::-1]), tb)
    with pytest.raises(ValueError, match="last reference entry"):
        reference_table([(0, 0, 0, 0, 0, 0, 1)])
    with pytest.raises(ValueError, match="distinct"):
        reference_table([(0, 0, 0, 0, 0), (0, 1, 1, 1, 1)])
    with pytest.raises(ValueError, match="at least one"):
        reference_table([])


def test_reference_kernel_matches_the_dense_formula_and_old_files() -> None:
    sc = _moving_scenario()
    t = np.linspace(-0.5, 9.0, 4001)
    entries = sc.to_dict()["reference"]
    np.testing.assert_allclose(sc.reference_at(t), _dense_reference(entries, t),
                               rtol=0, atol=1e-12)
    # The run analysis reads run_meta.json's entries (dicts): the same values.
    from tools.setpoints import reference_at as analysis_reference_at
    assert np.array_equal(analysis_reference_at(entries, t), sc.reference_at(t))
    # psi is not wrapped: the yaw-rate entry takes psi past pi (1.5 + 0.4 * 2 = 2.3 at 5 s,
    # then further by the ramp); continuity where the file states the continuing value.
    assert abs(sc.reference_at(4.999999)[3] - 2.3) < 1e-6
    # The built-ins (held entries): exactly the old rule, the entry in force.
    for name in ("paper", "realistic"):
        ref = load_scenario(name).reference
        ts = np.array([p.t_s for p in ref])
        vals = np.array([p.as_array() for p in ref])
        tt = np.concatenate([ts, ts - 1e-9, np.linspace(0, 60, 1201)])
        old = vals[np.clip(np.searchsorted(ts, tt, side="right") - 1, 0, len(ts) - 1)]
        assert np.array_equal(load_scenario(name).reference_at(tt), old)


def test_companion_schedule_follows_the_kernel(tmp_path: Path) -> None:
    from companion.app import ReferenceSchedule, scenario_inputs

    path = tmp_path / "moving.toml"
    path.write_text(scenario_text(extra=MOVING, duration_s=9.0))
    sc = load_scenario(path)
    sched = ReferenceSchedule(scenario_inputs(str(path)).reference)   # as build_app does
    t = np.arange(0, 9.0, TICK)
    got = np.array([sched.at(float(tk)) for tk in t])
    assert np.array_equal(got, sc.reference_at(t))
    np.testing.assert_allclose(got, _dense_reference(sc.to_dict()["reference"], t),
                               rtol=0, atol=1e-12)
    assert sched.at(1.0) is not sched.at(1.0)       # a fresh array: nothing shared


def test_inprocess_engine_logs_the_moving_reference(paper_gains_path: Path) -> None:
    from design.gains import load
    from shared.scenario import scenario_path
    from tools.inprocess import CoreFactory, InProcessLoop

    g = load(paper_gains_path)
    base = scenario_path("paper-fault-free")
    text = base.read_text().split("[[reference]]")[0]
    rest = "[disturbance]" + base.read_text().split("[disturbance]", 1)[1]
    moving = (_ref(0.0, 0.2, 0.5, 0.0, 1.2217, "ramp = true")
              + _ref(1.0, 0.4, 0.6, 0.2, 1.2217, "psi_rate_rad_s = 0.3")
              + _ref(2.0, 0.4, 0.6, 0.2, 1.5217))
    sc = parse_scenario(text + moving + rest, source=str(base)).with_overrides(duration_s=3.0)
    res = InProcessLoop(sc, g, CoreFactory(g)(sc.xhat0(), True)).run()
    assert np.array_equal(res.reference, sc.reference_at(res.t_s))
    mid = np.argmin(np.abs(res.t_s - 0.5))
    assert np.allclose(res.reference[mid], [0.3, 0.55, 0.1, 1.2217], atol=1e-12, rtol=0)
    assert res.finite


# --------------------------------------------------------------------------- loss
@pytest.mark.parametrize("sensor,p", [("x", 0.3), ("velocity", 0.2), ("attitude", 0.05),
                                      ("gyro_x", 0.5)])
def test_random_loss_fraction_is_binomial(sensor: str, p: float) -> None:
    start, end, dur = 2.0, 38.0, 40.0
    sc = parse_scenario(scenario_text(extra=_fault(sensor, "loss", f"probability = {p}",
                                                   start, end), duration_s=dur))
    k = np.arange(sc.n_ticks)
    inside = (k >= round(start / TICK)) & (k < round(end / TICK))
    lost = _lost(_suite_run(sc), sensor)
    assert not lost[~inside].any()
    n = int(inside.sum())
    bound = 5.0 * math.sqrt(n * p * (1 - p))
    assert abs(int(lost[inside].sum()) - n * p) <= bound, (lost[inside].sum(), n * p, bound)
    # Independent ticks, not a period: the pattern changes often, but not every tick.
    changes = np.count_nonzero(np.diff(lost[inside].astype(int)))
    assert 0 < changes < n - 1
    # Reproducible per seed, another seed another pattern.
    assert np.array_equal(_lost(_suite_run(sc), sensor), lost)
    assert not np.array_equal(_lost(_suite_run(sc.with_overrides(seed=sc.seed + 1)), sensor),
                              lost)


def _lost(sets: list[SensorSet], sensor: str) -> np.ndarray:
    """Per tick: the target's sample was lost (how each message says so)."""
    if sensor in ("x", "velocity"):   # LOCAL_POSITION_NED has no bitmask: lost fields are NaN
        assert all(s.local_position_ned is not None for s in sets)
        names = ("x",) if sensor == "x" else ("u", "v", "w")
        nan = np.array([[math.isnan(s.sent[RAW_INDEX[c]]) for c in names] for s in sets])
        assert np.all(nan == nan[:, :1])     # a group's fields are lost together
        return nan[:, 0]
    if sensor == "attitude":   # the whole message
        return np.array([s.attitude is None for s in sets])
    return ~_fresh_bits(sets, sensor)     # HIGHRES_IMU: the field's bit clear


# --------------------------------------------------------------------------- slow
def test_slow_at_a_non_divisor_rate_refreshes_at_the_first_tick_after_each_instant() -> None:
    # w at 250 Hz slowed to 30 Hz: grid instants n/30 s, ticks of 1/250 s: the refresh of
    # instant n is tick ceil(250 n / 30) = ceil(25 n / 3).  mag_x at 50 Hz (every 5th
    # tick) slowed to 20 Hz: instant n at tick 12.5 n, refreshed at the next multiple of 5,
    # 5 ceil(5 n / 2): gaps of 15 and 10 ticks, 20 Hz on average.
    start, end = 0.2, 1.6
    k0, k1 = round(start / TICK), round(end / TICK)
    sc = parse_scenario(scenario_text(
        extra="[rates]\nmag = 50\n" + _fault("w", "slow", "rate_hz = 30", start, end)
        + _fault("mag_x", "slow", "rate_hz = 20", start, end), duration_s=2.0))
    sets = _suite_run(sc)
    w = np.array([s.sent[RAW_INDEX["w"]] for s in sets])      # noisy: a refresh is new
    w_fresh = np.concatenate([[True], w[1:] != w[:-1]])
    want_w = {-(-25 * n // 3) for n in range(0, 100)}
    want_m = {5 * -(-5 * n // 2) for n in range(0, 100)}
    mag_fresh = _fresh_bits(sets, "mag_x")
    for k in range(len(sets)):
        inside = k0 <= k < k1
        assert w_fresh[k] == (not inside or k in want_w), k
        assert mag_fresh[k] == (k % 5 == 0 and (not inside or k in want_m)), k
    gaps = np.diff([k for k in range(k0, k1) if mag_fresh[k]])
    assert set(gaps.tolist()) == {10, 15}


# --------------------------------------------------------------------------- delayed
def test_delayed_sends_a_known_signal_exactly_delay_late() -> None:
    # Noise-free; x and psi ramp by known steps per tick, so the value sent at tick k is
    # the ramp's value at tick k - n (n = delay_s / tick) inside the window, its own outside.
    start, end, delay = 0.2, 0.6, 0.02
    n = round(delay / TICK)
    sc = parse_scenario(scenario_text(
        noise=False, duration_s=1.0,
        extra=_fault("x", "delayed", f"delay_s = {delay}", start, end)
        + _fault("attitude", "delayed", "delay_s = 0.012", start, end)))
    ticks = sc.n_ticks
    states = np.tile(np.array(sc.initial_state, dtype=float), (ticks, 1))
    states[:, 0] = 0.25 + 0.001 * np.arange(ticks)            # x (m)
    states[:, 3] = 0.5 + 0.002 * np.arange(ticks)             # psi (rad)
    sets = _suite_run(sc, states)
    k0, k1 = round(start / TICK), round(end / TICK)
    x = np.array([s.sent[RAW_INDEX["x"]] for s in sets])
    psi = np.array([s.sent[RAW_INDEX["psi"]] for s in sets])
    for k in range(ticks):
        lag_x = n if k0 <= k < k1 else 0
        lag_a = 3 if k0 <= k < k1 else 0
        assert x[k] == states[k - lag_x, 0], k
        assert psi[k] == states[k - lag_a, 3], k
    # The stamp is not delayed.
    assert [s.local_position_ned.time_boot_ms for s in sets] == [
        4 * k for k in range(ticks)]


# --------------------------------------------------------------------------- built-in
def test_yaw_sweep_scenario_is_fault_free_and_moves() -> None:
    sc = load_scenario("yaw-sweep")
    assert sc.faults == ()
    assert any(p.ramp for p in sc.reference) and any(p.psi_rate_rad_s for p in sc.reference)
    t = np.arange(0.0, sc.duration_s, TICK)
    w = sc.reference_at(t)
    # Continuous where the file says so: no step larger than the fastest entry moves a tick.
    assert np.max(np.abs(np.diff(w, axis=0))) < 0.01
    assert w[:, 3].max() - w[:, 3].min() > 2 * math.pi          # at least one full turn
