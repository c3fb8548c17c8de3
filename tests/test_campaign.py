"""tools.campaign: scenario derivation, pure scoring, local pool, Dask, CLI outputs."""

from __future__ import annotations

import json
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
