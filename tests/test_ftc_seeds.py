"""tools.ftc_seeds: the --compare-ftc figure over seeds, on the in-process engine."""

from __future__ import annotations

import numpy as np
import pytest

from tools import ftc_seeds


def test_ftc_on_beats_off_on_both_paper_faults_and_the_summary_is_of_the_runs(
        paper_gains_path, compiled_kernels):
    on = ftc_seeds.run(paper_gains_path, "paper", [1, 2], ftc=True, progress=False)
    off = ftc_seeds.run(paper_gains_path, "paper", [1, 2], ftc=False, progress=False)
    assert [f["sensor"] for f in on["faults"]] == ["y", "z"]
    assert on["settle_s"] == 1.5 and len(on["per_seed"]) == 2
    for i, (f_on, f_off) in enumerate(zip(on["faults"], off["faults"])):
        assert f_on["axis"] == f_on["sensor"]
        assert f_on["isolated"] == f_on["runs"] == 2          # both isolated, both seeds
        values = [row[i]["rmse"] for row in on["per_seed"]]
        assert f_on["mean"] == pytest.approx(np.mean(values), rel=1e-12)
        assert f_on["min"] <= f_on["mean"] <= f_on["max"]
        assert f_on["sem"] == pytest.approx(np.std(values) / np.sqrt(2), rel=1e-12)
        # Once the isolated sensor is left out, the faulty axis holds: FTC off chases the
        # faulty measurement (paper: 0.14 m on y, 0.33 m on z against 0.02-0.03 and 0.01).
        assert f_on["mean"] < 0.5 * f_off["mean"], (f_on, f_off)
        # what the fault did to the flight (against the same seed flown fault-free): FTC
        # off follows the faulty measurement, FTC on stays near the fault-free path
        assert f_on["deviation"]["mean"] < 0.5 * f_off["deviation"]["mean"], (f_on, f_off)
        devs = [row[i]["deviation"] for row in on["per_seed"]]
        assert f_on["deviation"]["mean"] == pytest.approx(np.mean(devs), rel=1e-12)
        assert all(row[i]["fault_free"] > 0 for row in on["per_seed"])


def test_a_run_against_itself_deviates_by_nothing(paper_gains_path, compiled_kernels):
    from design.gains import load
    from shared.scenario import load_scenario
    from tools.inprocess import CoreFactory, InProcessLoop

    sc = load_scenario("paper").with_overrides(seed=3)
    gains = load(paper_gains_path)
    res = InProcessLoop(sc, gains, CoreFactory(gains)(np.asarray(sc.initial_estimate, float),
                                                      True)).run()
    rows = ftc_seeds.settled_rmse(res, ftc_seeds.fault_windows(sc), sc.duration_s, True, res)
    for r in rows:
        assert r["deviation"] == 0.0 and r["fault_free"] == r["rmse"] > 0


def test_cli_errors_and_summary(tmp_path, capsys):
    assert ftc_seeds.main(["--gains", str(tmp_path / "none.json")]) == 2
    assert "gains file not found" in capsys.readouterr().err
    assert ftc_seeds.main(["--seeds", "0"]) == 2
    assert ftc_seeds.summarise([None, None]) == {"runs": 2, "isolated": 0, "mean": None,
                                                 "sem": None, "min": None, "max": None}
    s = ftc_seeds.summarise([0.1, None, 0.3])
    assert s["runs"] == 3 and s["isolated"] == 2 and s["mean"] == pytest.approx(0.2)
    assert s["sem"] == pytest.approx(0.1 / np.sqrt(2)) and (s["min"], s["max"]) == (0.1, 0.3)
