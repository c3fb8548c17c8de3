"""tools.compare: the threshold search and the run reuse (scripted counts), the summary
(scripted rows), and the tiny grid through the CLI (every detector, a 1 m z step isolated)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Iterator

import pytest

from tools import compare
from tools.compare import AlarmCounter, Evaluation


def _floor_counts(k: float, budget: float):
    """count(s) = floor(k / s): non-increasing, feasible (<= budget) iff s > k / (budget+1)."""
    return lambda s: Evaluation(scale=s, alarms=math.floor(k / s), budget=budget)


@pytest.mark.parametrize("k,budget", [(7.3, 2), (0.5, 10), (300.0, 10), (1.0, 0)])
def test_search_scale_finds_the_smallest_feasible_scale(k: float, budget: float) -> None:
    tol = 0.05
    t = compare.search_scale(_floor_counts(k, budget), rel_tol=tol)
    exact = k / (budget + 1)                      # the boundary of the feasible set
    assert t.bracketed
    assert exact < t.scale <= exact * (1 + tol) * (1 + 1e-12)
    assert t.alarms == math.floor(k / t.scale) <= budget
    # every evaluation on the infeasible side is below the choice
    assert all(e.scale < t.scale for e in t.evaluations if not e.feasible)


def test_search_scale_limits() -> None:
    # always feasible: the lower limit, not bracketed
    t = compare.search_scale(lambda s: Evaluation(s, 0, 1.0), lo_limit=0.25)
    assert (t.scale, t.bracketed) == (0.25, False)
    # never feasible: the upper limit with its count
    t = compare.search_scale(lambda s: Evaluation(s, 50, 1.0), hi_limit=8.0)
    assert (t.scale, t.alarms, t.bracketed) == (8.0, 50, False)
    with pytest.raises(ValueError):
        compare.search_scale(lambda s: Evaluation(s, 0, 1.0), factor=1.0)


def _peaks_runner(peaks: list[list[float]], calls: list[tuple[float, int]]):
    """Run i alarms once per peak above the scale (a sample path non-increasing in s)."""
    def run_batch(scale: float, idx: list[int]) -> Iterator[tuple[int, int]]:
        for i in idx:
            calls.append((scale, i))
            yield i, sum(p > scale for p in peaks[i])
    return run_batch


def test_alarm_counter_reuses_quiet_runs_and_stops_over_budget() -> None:
    peaks = [[], [0.5], [0.9, 2.0, 3.0], [], [1.5], [0.2, 0.3]]
    calls: list[tuple[float, int]] = []
    c = AlarmCounter(len(peaks), budget=2, run_batch=_peaks_runner(peaks, calls))
    e = c(4.0)                                    # every run, none alarms
    assert (e.alarms, e.runs_made, e.feasible) == (0, 6, True)
    calls.clear()
    e = c(8.0)                                    # all known quiet from 4: nothing runs
    assert (e.alarms, e.runs_made, calls) == (0, 0, [])
    e = c(1.0)                                    # run 2 (2 peaks) and 4 (1) alarm: 3 > 2
    assert not e.feasible and e.alarms == 3 and e.runs_made <= 6
    calls.clear()
    e = c(0.1)                                    # runs that alarmed last go first
    assert calls[0][1] in (2, 4) and not e.feasible
    # a full search: the smallest feasible scale has <= 2 alarms, below it more
    calls.clear()
    c2 = AlarmCounter(len(peaks), budget=2, run_batch=_peaks_runner(peaks, calls))
    t = compare.search_scale(c2, rel_tol=0.01)
    brute = lambda s: sum(p > s for ps in peaks for p in ps)  # noqa: E731
    assert brute(t.scale) == t.alarms <= 2 and brute(t.scale / 1.01 * (1 - 1e-12)) > 2
    # quiet runs at a scale are not run again at higher scales
    seen_quiet: dict[int, float] = {}
    for s, i in calls:
        assert not (i in seen_quiet and s >= seen_quiet[i])
        if sum(p > s for p in peaks[i]) == 0:
            seen_quiet[i] = min(seen_quiet.get(i, math.inf), s)


def test_alarms_at_applies_the_reuse_rule() -> None:
    def ff(seed: int, scale: float, alarms: int) -> dict:
        return {"fault_free": True, "seed": seed, "threshold_scale": scale,
                "false_alarms": alarms, "fault_free_s": 45.0}
    rows = [ff(1, 1.0, 2), ff(1, 2.0, 0), ff(2, 1.0, 0), ff(3, 1.0, 1), ff(3, 2.0, 1),
            ff(4, 4.0, 0)]
    n, h, runs = compare.alarms_at(rows, 2.0)
    # seed 1 row at 2 (0), seed 2 quiet at 1 <= 2 (0), seed 3 at 2 (1), seed 4 unknown at 2
    assert (n, runs) == (1, 3) and h == pytest.approx(3 * 45.0 / 3600)
    assert compare.alarms_at(rows, 1.0)[:1] == (3,)


def _faulty(det: str, unit: str, kind: str, sigma: float, delay: float | None,
            iso: str | None, scen: str = "paper") -> dict:
    return {"fault_free": False, "detector": det, "scenario": scen, "unit": unit,
            "kind": kind, "magnitude_sigma": sigma, "detected": delay is not None,
            "delay_s": delay, "isolated_sensor": iso, "correct": iso == unit,
            "core_us": 10.0, "core_sets": 5, "extra": False}


def test_summarize_scripted_rows() -> None:
    rows = [
        _faulty("gos", "z", "bias", 1.0, None, None),
        _faulty("gos", "z", "bias", 1.0, 0.5, "z"),
        _faulty("gos", "z", "bias", 2.0, 0.2, "z"),
        _faulty("gos", "z", "bias", 2.0, 4.0, "baro"),
        _faulty("gos", "z", "bias", 5.0, 0.1, "z|baro"),
        _faulty("gos", "z", "bias", 5.0, 0.3, "z"),
        {"fault_free": True, "detector": "gos", "scenario": "paper", "seed": 1000,
         "threshold_scale": 0.5, "false_alarms": 3, "fault_free_s": 1800.0,
         "core_us": 40.0, "core_sets": 5},
        {"fault_free": True, "detector": "gos", "scenario": "paper", "seed": 1000,
         "threshold_scale": 1.0, "false_alarms": 1, "fault_free_s": 1800.0,
         "core_us": 20.0, "core_sets": 5},
    ]
    s = compare.summarize(rows, {"paper/gos": {"scale": 1.0}}, ["gos"])
    g = s["detectors"]["gos"]
    assert g["detection_rate"] == pytest.approx(5 / 6)
    assert g["median_delay_s"] == pytest.approx(0.3)
    assert g["p95_delay_s"] == pytest.approx(0.5 + 0.8 * (4.0 - 0.5))
    # baro is wrong; the group z|baro contains the faulty unit, so it is not
    assert g["wrong_isolations"] == 1 and g["correct_isolations"] == 3
    assert g["confusion"] == {"z": {"baro": 1, "none": 1, "z": 3, "z|baro": 1}}
    assert g["false_alarms_per_hour"] == pytest.approx(2.0)       # at the chosen scale 1.0
    assert g["fault_free_hours"] == pytest.approx(0.5)
    # within 10 s: 2 sigma (both detected); within 1 s: 5 sigma (2 sigma has a 4 s delay)
    assert g["min_detectable"]["paper"]["z"]["bias"] == {"within_1s": 5.0, "within_10s": 2.0}
    assert g["cpu_us_per_set"] == pytest.approx((6 * 10.0 + 20.0) / 35)
    assert g["threshold_scale"] == {"paper": 1.0}
    assert "gos" in compare.table(s)


@pytest.fixture(scope="module")
def quick(tmp_path_factory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("compare")
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = compare.main(["--quick", "--json", "--workers", "2", "--out", str(out)])
    assert rc == 0
    return json.loads(buf.getvalue()), out


KEYS = ("detection_rate", "median_delay_s", "p95_delay_s", "wrong_isolations", "confusion",
        "false_alarms_per_hour", "fault_free_hours", "min_detectable", "cpu_us_per_set",
        "threshold_scale")


def test_quick_table_structure(quick) -> None:
    s, out = quick
    dets = compare.detector_names()
    assert set(s["detectors"]) == set(dets)
    for d, v in s["detectors"].items():
        for k in KEYS:
            assert k in v, (d, k)
        assert v["fault_free_hours"] >= compare.QUICK["fault_free_hours"] * 2 - 1e-9
        assert set(v["threshold_scale"]) == {"paper", "realistic"}
        assert v["cpu_us_per_set"] > 0
        for sc in ("paper", "realistic"):
            md = v["min_detectable"][sc]
            assert set(md) == set(compare.QUICK["units"])
            for u in md:
                assert set(md[u]) == set(compare.QUICK["kinds"])
                assert set(md[u]["bias"]) == {"within_1s", "within_10s"}
        # the rate is the one measured at the chosen scale: at most the target
        assert v["false_alarms_per_hour"] <= 1.0
    for f in ("rows.jsonl", "tuning.json", "summary.json", "compare.txt", "compare_delay.png"):
        assert (out / f).stat().st_size > 0


def test_quick_every_detector_isolates_a_1m_z_step(quick) -> None:
    _, out = quick
    rows = [json.loads(line) for line in (out / "rows.jsonl").read_text().splitlines()]
    steps = [r for r in rows if not r["fault_free"] and r["extra"]]
    for d in compare.detector_names():
        for sc in ("paper", "realistic"):
            (r,) = [r for r in steps if r["detector"] == d and r["scenario"] == sc]
            assert (r["sensor"], r["kind"], r["magnitude"]) == ("z", "bias", 1.0)
            assert r["detected"] and r["isolated_sensor"] == "z", (d, sc, r["changes"])


def test_from_recomputes_the_same_summary(quick, capsys) -> None:
    s, out = quick
    assert compare.main(["--from", str(out), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["detectors"] == s["detectors"]


def test_bad_input_is_a_clear_error(tmp_path: Path) -> None:
    assert compare.main(["--detectors", "nope", "--out", str(tmp_path)]) == 2
    assert compare.main(["--from", str(tmp_path)]) == 2


def test_runner_stops_when_the_consumer_stops(monkeypatch) -> None:
    """An over-budget evaluation closes its batch: the serial runner runs nothing more."""
    from tools import campaign

    ran: list[int] = []
    monkeypatch.setattr(campaign, "run_one",
                        lambda task, gains_path: ran.append(task.seed) or
                        {"seed": task.seed, "false_alarms": 1})
    tasks = compare.fault_free_tasks("paper-fault-free", "", "gos", hours=0.1, run_s=50.0)
    assert len(tasks) == 8                                   # ceil(360 s / 45 s)
    with campaign.Runner("unused", workers=1) as runner:
        def run_batch(scale: float, idx: list[int]) -> Iterator[tuple[int, int]]:
            for row in runner.imap([tasks[i] for i in idx], "test"):
                yield row["seed"] - 1000, row["false_alarms"]
        e = AlarmCounter(len(tasks), budget=2, run_batch=run_batch)(1.0)
    assert (e.alarms, e.runs_made, len(ran)) == (3, 3, 3)
