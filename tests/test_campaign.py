"""tools.campaign: scenario derivation, pure scoring, local pool, Dask, CLI outputs."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tools import campaign
from tools.campaign import RunTask


def _task(sensor="z", kind="bias", magnitude=0.5, seed=2, duration=8.0) -> RunTask:
    return RunTask(seed=seed, sensor=sensor, kind=kind, magnitude=magnitude,
                   duration_s=duration, fault_start_s=5.5, fault_end_s=7.5)


def test_make_scenario_one_fault_with_overrides() -> None:
    sc = campaign.make_scenario(_task(kind="sinusoid", magnitude=0.3))
    assert sc.duration_s == 8.0 and sc.seed == 2 and sc.name == "paper-fault-free"
    (f,) = sc.faults
    assert (f.sensor, f.kind, f.start_s, f.end_s) == ("z", "sinusoid", 5.5, 7.5)
    assert f.params["amplitude"] == 0.3 and f.params["frequency_hz"] == 1.0
    ff = campaign.make_scenario(RunTask(3, None, None, 0.0, 8.0, 5.5, 7.5))
    assert ff.faults == () and ff.seed == 3
    for kind in campaign.MAGNITUDE_KINDS + campaign.FIXED_KINDS:
        campaign.make_scenario(_task(kind=kind))          # every kind validates


def test_build_grid_counts() -> None:
    g = campaign.build_grid([1, 2], ["bias", "stuck"], ["x", "z"],
                            {"x": (0.1, 0.2, 0.5), "z": (0.1, 0.2, 0.5)}, 3, 12.0, 6.0, 10.0)
    assert sum(t.fault_free for t in g) == 3
    assert len(g) == 3 + 2 * (2 * 3 + 2 * 1)


def test_fault_free_only_on_another_base_scenario() -> None:
    a = campaign.build_parser().parse_args(
        ["--seeds", "0", "--fault-free-runs", "3", "--duration-s", "50",
         "--base", "paper-fault-free-disturbance-x2"])
    tasks = campaign.tasks_from_args(a)
    assert [t.seed for t in tasks] == [1000, 1001, 1002] and all(t.fault_free for t in tasks)
    sc = campaign.make_scenario(tasks[0])
    assert sc.name == "paper-fault-free-disturbance-x2" and sc.disturbance.amplitude == 1.0
    assert sc.faults == () and sc.duration_s == 50.0
    with pytest.raises(ValueError, match="nothing to run"):
        campaign.tasks_from_args(campaign.build_parser().parse_args(
            ["--seeds", "0", "--fault-free-runs", "0"]))


def test_evaluate_pure() -> None:
    t = np.arange(0, 8.0, 0.004)
    st = ["nominal"] * len(t)
    se: list[str | None] = [None] * len(t)
    for i, ti in enumerate(t):
        if 5.6 <= ti < 6.0:
            st[i] = "detected"
        elif 6.0 <= ti < 7.8:
            st[i], se[i] = "isolated", "z"
    row = campaign.evaluate(_task(), t, st, se, 8.0)
    assert row["detected"] and not row["masked"] and row["correct"]
    assert row["delay_s"] == pytest.approx(0.1, abs=0.005)
    assert row["false_alarms"] == 0
    # an alarm already active at the onset is not a detection of this fault
    st2 = ["ambiguous" if ti >= 5.2 else "nominal" for ti in t]
    row2 = campaign.evaluate(_task(), t, st2, [None] * len(t), 8.0)
    assert row2["masked"] and not row2["detected"] and row2["false_alarms"] == 1


def test_summarize_pure() -> None:
    rows = []
    for m, det in ((0.1, [False, False]), (0.2, [True, False]), (0.5, [True, True])):
        for d in det:
            rows.append({"fault_free": False, "sensor": "z", "kind": "bias", "magnitude": m,
                         "detected": d, "masked": False, "delay_s": 0.2 if d else None,
                         "correct": d, "false_alarms": 0, "fault_free_s": 5.0})
    rows.append({"fault_free": True, "sensor": None, "kind": None, "magnitude": 0.0,
                 "false_alarms": 1, "fault_free_s": 1800.0})
    s = campaign.summarize(rows, detect_rate=0.9)
    (p,) = s["per_sensor_kind"]
    assert p["smallest_detectable_magnitude"] == 0.5
    assert p["detection_rate"] == pytest.approx(0.5) and p["delay_median_s"] == 0.2
    assert s["false_alarms_per_hour"] == pytest.approx(2.0)
    assert "false alarms" in campaign.table(s)


def test_wrong_and_group_isolations_and_tilt() -> None:
    base = {"fault_free": False, "kind": "bias", "magnitude": 0.1, "detected": True,
            "masked": False, "delay_s": 0.3, "false_alarms": 0, "fault_free_s": 5.0}
    rows = [{**base, "sensor": "mag", "isolated_sensor": "mag", "correct": True,
             "max_tilt_deg": 3.0},
            {**base, "sensor": "mag", "isolated_sensor": "psi|mag", "correct": False,
             "max_tilt_deg": 7.5},
            {**base, "sensor": "mag", "isolated_sensor": "psi", "correct": False,
             "max_tilt_deg": 4.0, "loss_of_control_s": 12.0},
            {**base, "sensor": "mag", "isolated_sensor": None, "correct": False,
             "max_tilt_deg": 2.0}]
    assert [campaign.is_wrong_isolation(r) for r in rows] == [False, False, True, False]
    assert [campaign.is_group_isolation(r) for r in rows] == [False, True, False, False]
    s = campaign.summarize(rows)
    (p,) = s["per_sensor_kind"]
    assert (p["wrong_isolations"], p["group_isolations"], p["max_tilt_deg"],
            p["loss_of_control_runs"]) == (1, 1, 7.5, 1)
    assert p["delay_p95_s"] == pytest.approx(0.3)
    assert s["wrong_isolations"] == 1 and s["max_tilt_deg"] == 7.5
    text = campaign.table(s)
    assert "wrong isolations: 1" in text and "7.5" in text


@pytest.fixture(scope="module")
def small_tasks() -> list[RunTask]:
    return [RunTask(1000, None, None, 0.0, 8.0, 5.5, 7.5), _task("z", "bias", 0.5)]


@pytest.fixture(scope="module")
def local_rows(small_tasks, paper_gains_path) -> list[dict]:
    return campaign.run_local(small_tasks, str(paper_gains_path), workers=2)


def test_local_pool(local_rows) -> None:
    assert len(local_rows) == 2
    fault = next(r for r in local_rows if not r["fault_free"])
    assert fault["estimates_finite"] and fault["sim_s"] == pytest.approx(8.0)
    # a 0.5 m step on z (redundant barometer) is detected and isolated
    assert fault["detected"] and fault["correct"], fault["changes"]


def test_pool_and_serial_runs_give_the_same_rows(small_tasks, local_rows,
                                                 paper_gains_path) -> None:
    """A run's row does not depend on where it ran (pool of 2, or in this process)."""
    rows = campaign.run_local(small_tasks, str(paper_gains_path), workers=1)
    key = lambda r: (r["fault_free"], r["seed"])  # noqa: E731
    for a, b in zip(sorted(rows, key=key), sorted(local_rows, key=key)):
        assert {k: v for k, v in a.items() if k != "wall_s"} == \
            {k: v for k, v in b.items() if k != "wall_s"}


def test_dask_local_cluster_same_results(small_tasks, local_rows, paper_gains_path) -> None:
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        rows = campaign.run_dask(small_tasks, str(paper_gains_path), client)
    key = lambda r: (r["fault_free"], r["seed"])  # noqa: E731
    for a, b in zip(sorted(rows, key=key), sorted(local_rows, key=key)):
        assert a["changes"] == b["changes"]
        assert a.get("delay_s") == b.get("delay_s")


def test_cli_outputs(tmp_path: Path, paper_gains_path: Path, capsys) -> None:
    rc = campaign.main(["--gains", str(paper_gains_path), "--seeds", "1", "--kinds", "bias",
                        "--sensors", "z", "--magnitudes", "0.5", "--fault-free-runs", "1",
                        "--duration-s", "8", "--fault-start-s", "5.5", "--fault-end-s", "7.5",
                        "--workers", "1", "--out", str(tmp_path), "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    assert s["runs"] == 2 and s["per_sensor_kind"][0]["sensor"] == "z"
    for f in ("campaign.json", "campaign.txt", "campaign.png"):
        assert (tmp_path / f).stat().st_size > 0
    assert (tmp_path / "campaign.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------ glitch kind, clearing
def _glitch(sensor="y", magnitude=2.0, seed=1, glitch_s=1.0, duration=18.0) -> RunTask:
    return RunTask(seed=seed, sensor=sensor, kind="glitch", magnitude=magnitude,
                   duration_s=duration, fault_start_s=6.0, fault_end_s=16.0,
                   glitch_s=glitch_s)


def test_glitch_is_a_bias_held_glitch_s_from_the_onset() -> None:
    """Its window is [start, start + glitch_s), whatever fault_end_s says."""
    t = _glitch(magnitude=2.0, glitch_s=1.0)
    assert t.end_s == 7.0 and _task().end_s == 7.5     # other kinds: fault_end_s
    text = campaign.fault_table(t)
    assert 'kind = "bias"' in text and "start_s = 6.0\n" in text and "end_s = 7.0\n" in text
    assert "magnitude = 2.0\n" in text and "16.0" not in text
    (f,) = campaign.make_scenario(t).faults
    assert (f.sensor, f.kind, f.start_s, f.end_s, f.params["magnitude"]) == \
        ("y", "bias", 6.0, 7.0, 2.0)
    (f,) = campaign.make_scenario(_glitch(magnitude=0.5, glitch_s=0.25)).faults
    assert (f.start_s, f.end_s, f.params["magnitude"]) == (6.0, 6.25, 0.5)


def test_glitch_grid_ladders_and_window_from_the_options() -> None:
    a = campaign.build_parser().parse_args(
        ["--kinds", "glitch,bias", "--sensors", "y,baro", "--seeds", "2", "--glitch-s", "0.5",
         "--duration-s", "18", "--fault-start-s", "6", "--fault-end-s", "16",
         "--fault-free-runs", "0"])
    tasks = campaign.tasks_from_args(a)
    glitches = [t for t in tasks if t.kind == "glitch"]
    assert sorted({(t.sensor, t.magnitude) for t in glitches}) == sorted(
        [("y", m) for m in campaign.DEFAULT_GLITCH_MAGNITUDES["y"]]
        + [("baro", m) for m in campaign.DEFAULT_GLITCH_MAGNITUDES["baro"]])
    assert len(glitches) == 2 * (4 + 4)
    assert {(t.glitch_s, t.end_s) for t in glitches} == {(0.5, 6.5)}
    biases = [t for t in tasks if t.kind == "bias"]
    assert {t.end_s for t in biases} == {16.0} and len(biases) == 2 * (5 + 5)
    # a glitch-only grid needs no --fault-end-s after its onset; the glitch must fit the run
    late = ["--kinds", "glitch", "--sensors", "y", "--seeds", "1", "--fault-free-runs", "0",
            "--duration-s", "18", "--fault-start-s", "12"]
    (t,) = {t.end_s for t in campaign.tasks_from_args(campaign.build_parser().parse_args(late))}
    assert t == 13.0
    with pytest.raises(ValueError, match="glitch"):
        campaign.tasks_from_args(campaign.build_parser().parse_args(late + ["--glitch-s", "7"]))
    with pytest.raises(ValueError, match="fault-end-s"):
        campaign.tasks_from_args(campaign.build_parser().parse_args(
            late + ["--kinds", "glitch,bias"]))


def test_evaluate_scores_the_glitch_window() -> None:
    """The same diagnosis, alarm 6.04-7.6 s: a 1 s glitch ended at 7 s (clear delay 0.6 s,
    late by neither rule), a bias to 16 s has not ended (no clearing)."""
    t = np.arange(0, 18.0, 0.004)
    st = ["isolated" if 6.04 <= ti < 7.6 else "nominal" for ti in t]
    se = ["y" if s == "isolated" else None for s in st]
    g = campaign.evaluate(_glitch(), t, st, se, 18.0)
    assert g["window_end_s"] == 7.0 and g["detected"] and g["correct"]
    assert g["cleared_s"] == pytest.approx(7.6, abs=0.005)
    assert campaign.clear_delay_s(g) == pytest.approx(0.6, abs=0.005)
    assert not campaign.is_late_clear(g) and campaign.is_late_clear(g, late_s=0.5)
    assert g["false_alarms"] == 0
    b = campaign.evaluate(replace(_glitch(), kind="bias"), t, st, se, 18.0)
    assert b["window_end_s"] == 16.0 and b["cleared_s"] == 16.0
    assert campaign.clear_delay_s(b) == 0.0


def test_summarize_clear_delays_known_answer() -> None:
    """Detected runs ending at 7 s, cleared at 7.0, 7.2, 7.5, 8.0, 8.4 s and never: delays
    0, 0.2, 0.5, 1.0, 1.4 -> median 0.5, p95 (linear) 1.0 + 0.8 x 0.4 = 1.32; late: 1.4 and
    the one never cleared (1.0 is not past 1 s); the undetected run does not count."""
    base = {"fault_free": False, "sensor": "y", "kind": "glitch", "magnitude": 2.0,
            "masked": False, "delay_s": 0.04, "correct": True, "isolated_sensor": "y",
            "false_alarms": 0, "fault_free_s": 5.0, "window_end_s": 7.0, "detected": True}
    rows = [{**base, "cleared_s": c} for c in (7.0, 7.2, 7.5, 8.0, 8.4, None)]
    rows.append({**base, "detected": False, "delay_s": None, "correct": False,
                 "isolated_sensor": None, "cleared_s": 11.0})
    rows.append({**base, "sensor": "z", "cleared_s": 7.3})
    s = campaign.summarize(rows)
    y, z = sorted(s["per_sensor_kind"], key=lambda p: p["sensor"])
    assert y["clear_median_s"] == pytest.approx(0.5)
    assert y["clear_p95_s"] == pytest.approx(1.32)
    assert y["clear_late_runs"] == 2
    assert (z["clear_median_s"], z["clear_late_runs"]) == (pytest.approx(0.3), 0)
    assert s["clear_late_runs"] == 2
    json.loads(json.dumps(s))                           # the JSON summary carries them
    text = campaign.table(s)
    head, _, y_line, z_line = text.splitlines()[:4]
    assert head.split()[-7:] == ["clear", "med", "s", "clear", "p95", "s", "late"]
    assert y_line.split()[-3:] == ["0.500", "1.320", "2"]
    assert z_line.split()[-3:] == ["0.300", "0.300", "0"]
    assert "1 s after the fault's end: 2" in text


def test_paper_y_glitch_2m_run_one(paper_gains_path) -> None:
    """Issue 14: a 2 m, 1 s glitch on y (paper, seed 1): detected and isolated as y, tilt
    below 20 deg, the diagnosis back to nominal within 1 s of the glitch's end."""
    row = campaign.run_one(_glitch("y", 2.0, seed=1), str(paper_gains_path))
    assert row["detected"] and row["isolated_sensor"] == "y" and row["correct"], row["changes"]
    assert row["glitch_s"] == 1.0 and row["window_end_s"] == 7.0
    assert row["max_tilt_deg"] < 20.0 and row["loss_of_control_s"] is None
    assert row["cleared_s"] is not None and 0.0 <= campaign.clear_delay_s(row) <= 1.0, \
        row["changes"]
    assert not campaign.is_late_clear(row)
