"""tools.metrics on synthetic records: detection delay, isolation, clearing, false alarms, RMSE."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tools import metrics
from tools.metrics import DiagnosisChange as C
from tools.metrics import FaultWindow, MetricSettings

Y_FAULT = FaultWindow("y", "sinusoid", 20.0, 25.0)
Z_FAULT = FaultWindow("z", "bias", 45.0, 50.0)
PAPER_LIKE = [C(0.0, "nominal"), C(20.3, "detected"), C(20.4, "isolated", "y"),
              C(25.8, "nominal"), C(45.2, "detected"), C(45.25, "isolated", "z")]


def test_detection_delay_isolation_and_clearing():
    y = metrics.fault_outcome(PAPER_LIKE, Y_FAULT, 50.0)
    assert y.detected_s == pytest.approx(20.3)
    assert y.detection_delay_s == pytest.approx(0.3)
    assert y.isolated_sensor == "y" and y.isolated_s == pytest.approx(20.4) and y.correct
    assert y.cleared_s == pytest.approx(25.8)
    z = metrics.fault_outcome(PAPER_LIKE, Z_FAULT, 50.0)
    assert z.detection_delay_s == pytest.approx(0.2)
    assert z.isolated_sensor == "z" and z.correct
    assert z.cleared_s is None                    # lasts to the end of the run


def test_wrong_isolation_and_missed_detection():
    ch = [C(0.0, "nominal"), C(21.0, "isolated", "x"), C(23.0, "nominal")]
    o = metrics.fault_outcome(ch, Y_FAULT, 50.0)
    assert o.detected_s == 21.0 and o.isolated_sensor == "x" and not o.correct
    missed = metrics.fault_outcome([C(0.0, "nominal")], Y_FAULT, 50.0)
    assert missed.detected_s is None and missed.detection_delay_s is None
    assert missed.isolated_sensor is None and not missed.correct
    assert missed.cleared_s == 25.0               # never alarmed: clear at the end


def test_ambiguous_counts_as_detection_not_isolation():
    ch = [C(0.0, "nominal"), C(20.5, "ambiguous"), C(26.0, "nominal")]
    o = metrics.fault_outcome(ch, Y_FAULT, 50.0)
    assert o.detection_delay_s == pytest.approx(0.5) and o.isolated_sensor is None


def test_late_detection_within_grace_counts_after_it_does_not():
    late = [C(0.0, "nominal"), C(27.0, "isolated", "y"), C(28.5, "nominal")]
    assert metrics.fault_outcome(late, Y_FAULT, 50.0).detection_delay_s == pytest.approx(7.0)
    too_late = [C(0.0, "nominal"), C(28.5, "isolated", "y"), C(29.0, "nominal")]
    assert metrics.fault_outcome(too_late, Y_FAULT, 50.0).detected_s is None
    # ... and it is a false alarm
    fa = metrics.false_alarms(too_late, [Y_FAULT], 50.0)
    assert [(f.t_s, f.sensor) for f in fa] == [(28.5, "y")]


def test_no_false_alarm_in_the_paper_like_timeline():
    assert metrics.false_alarms(PAPER_LIKE, [Y_FAULT, Z_FAULT], 50.0) == []


def test_convergence_window_excluded_and_stated():
    ch = [C(0.0, "ambiguous"), C(3.0, "nominal"), C(10.0, "detected"), C(10.5, "nominal")]
    fa = metrics.false_alarms(ch, [], 20.0)
    assert [(f.t_s, f.state, f.duration_s) for f in fa] == [(10.0, "detected", 0.5)]
    # an alarm straddling the end of the convergence window counts from its end
    ch2 = [C(0.0, "ambiguous"), C(6.0, "nominal")]
    fa2 = metrics.false_alarms(ch2, [], 20.0)
    assert [(f.t_s, f.duration_s) for f in fa2] == [(5.0, 1.0)]
    fa3 = metrics.false_alarms(ch2, [], 20.0, MetricSettings(convergence_s=7.0))
    assert fa3 == []


def test_alarm_that_does_not_clear_is_a_false_alarm_after_the_grace():
    ch = [C(0.0, "nominal"), C(20.2, "isolated", "y"), C(31.0, "nominal")]
    fa = metrics.false_alarms(ch, [Y_FAULT], 50.0)
    assert [(f.t_s, f.sensor) for f in fa] == [(28.0, "y")]
    assert fa[0].duration_s == pytest.approx(3.0)
    assert metrics.fault_outcome(ch, Y_FAULT, 50.0).cleared_s == 31.0


def test_sensor_invalid_is_an_alarm_and_names_the_sensor():
    ch = [C(0.0, "nominal"), C(12.0, "sensor-invalid", "mag"), C(13.0, "nominal")]
    fa = metrics.false_alarms(ch, [], 20.0)
    assert [(f.t_s, f.state, f.sensor) for f in fa] == [(12.0, "sensor-invalid", "mag")]
    drop = FaultWindow("psi_mag", "dropout", 11.5, 14.0)
    o = metrics.fault_outcome(ch, drop, 20.0)
    assert o.isolated_sensor == "mag" and o.correct          # psi_mag -> failure unit mag


def test_fault_free_intervals():
    iv = metrics.fault_free_intervals([Y_FAULT, Z_FAULT], 50.0)
    assert iv == [(5.0, 20.0), (28.0, 45.0)]
    assert metrics.fault_free_intervals([], 20.0) == [(5.0, 20.0)]
    assert metrics.fault_free_intervals([FaultWindow("y", "bias", 2.0, 4.0)], 20.0) == [(7.0, 20.0)]


def test_faults_in_a_shortened_run_are_clipped_or_dropped():
    kept = metrics.faults_in_run([Y_FAULT, Z_FAULT], 22.0)
    assert [(f.sensor, f.end_s) for f in kept] == [("y", 22.0)]


def test_changes_from_samples_collapses_repeats():
    t = np.arange(6) * 0.004
    st = ["nominal", "nominal", "detected", "isolated", "isolated", "nominal"]
    se = ["", "", "", "y", "y", ""]
    ch = metrics.changes_from_samples(t, st, se)
    assert [(c.state, c.sensor) for c in ch] == [("nominal", None), ("detected", None),
                                                 ("isolated", "y"), ("nominal", None)]
    pay = [{"t_sim_s": 1.0, "state": "nominal", "sensor": None, "reason": "keepalive"},
           {"t_sim_s": 0.5, "state": "nominal", "sensor": None, "reason": "change"},
           {"t_sim_s": 2.0, "state": "isolated", "sensor": "z", "reason": "change"}]
    assert [(c.t_s, c.state) for c in metrics.changes_from_payloads(pay)] == [
        (0.5, "nominal"), (2.0, "isolated")]


def test_rmse_with_yaw_wrapping():
    t = np.linspace(0.0, 10.0, 1001)
    ref = np.zeros((t.size, 4))
    pos = np.zeros((t.size, 4))
    ref[:, 0] = 1.0
    pos[:, 0] = 1.1                                   # x error -0.1 m
    pos[:, 1] = 0.2 * np.sin(2 * math.pi * t)         # y: RMS 0.2/sqrt(2)
    ref[:, 3] = math.pi - 0.05                        # psi across +-pi: error 0.1 rad, not 2 pi
    pos[:, 3] = -math.pi + 0.05
    r = metrics.tracking_rmse(t, ref, pos, (0.0, 10.0))
    assert r["x"] == pytest.approx(0.1)
    assert r["y"] == pytest.approx(0.2 / math.sqrt(2), rel=1e-2)
    assert r["z"] == 0.0
    assert r["psi"] == pytest.approx(0.1)
    # windows: only [5, 6] s, where y's sinusoid still has RMS 0.2/sqrt(2)
    assert metrics.tracking_rmse(t, ref, pos, (5.0, 6.0))["y"] == pytest.approx(0.1414, rel=2e-2)
    assert metrics.tracking_rmse(t, ref, pos, (20.0, 30.0))["x"] is None
    both = metrics.tracking_rmse_intervals(t, ref, pos, [(0.0, 1.0), (9.0, 10.0)])
    assert both["x"] == pytest.approx(0.1)


def test_faulty_axis_rmse_maps_the_sensor():
    t = np.linspace(0.0, 30.0, 3001)
    ref = np.zeros((t.size, 4))
    pos = np.zeros((t.size, 4))
    pos[(t >= 20.0) & (t <= 25.0), 1] = 0.3
    r = metrics.faulty_axis_rmse(t, ref, pos, Y_FAULT, "on")
    assert r["axis"] == "y" and r["rmse"] == pytest.approx(0.3) and r["ftc"] == "on"
    baro = metrics.faulty_axis_rmse(t, ref, pos, FaultWindow("z_baro", "bias", 20.0, 25.0), "off")
    assert baro["axis"] == "z" and baro["rmse"] == 0.0
    other = metrics.faulty_axis_rmse(t, ref, pos, FaultWindow("accel_x", "bias", 20.0, 25.0), "on")
    assert other["axis"] is None and set(other["rmse"]) == {"x", "y", "z", "psi"}


def test_failure_units():
    assert [metrics.failure_unit(s) for s in ("y", "z_baro", "pressure", "mag_x", "psi_mag",
                                             "gyro_z", "p", "theta", "w", "accel_x")] == [
        "y", "baro", "baro", "mag", "mag", "gyro", "gyro", "attitude", "velocity", None]


def test_loop_stats():
    ls = metrics.loop_stats(np.array([0.1, 0.2, 0.3, 10.0]), np.array([0, 0, 1, 0]), 6)
    assert ls["median_ms"] == pytest.approx(0.25)
    assert ls["p99_ms"] > 9.0
    assert ls["dropped"] == 1 + 2


def test_summarize_keys():
    t = np.linspace(0.0, 50.0, 5001)
    ref = np.zeros((t.size, 4))
    rec = metrics.RunRecords(t_s=t, reference=ref, position=ref.copy(), changes=PAPER_LIKE,
                             faults=[Y_FAULT, Z_FAULT], t_end_s=50.0,
                             compute_ms=np.full(t.size, 0.5), cmd_source=np.zeros(t.size),
                             ticks_planned=t.size, ftc="on")
    s = metrics.summarize(rec, wall_s=12.0)
    for k in ("faults", "false_alarms", "tracking_rmse", "tracking_window_s",
              "tracking_rmse_faulty_axis", "loop", "wall_s", "sim_s"):
        assert k in s
    assert s["tracking_window_s"] == [5.0, 50.0]
    assert [f["correct"] for f in s["faults"]] == [True, True]
    assert s["loop"] == {"median_ms": 0.5, "p99_ms": 0.5, "dropped": 0}
