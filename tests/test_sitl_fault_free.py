"""``paper-fault-free`` through ``tools.sitl`` (20 s via --duration-s): no alarm after convergence."""

from __future__ import annotations

import pytest

from tools import metrics, runlog, sitl

pytestmark = pytest.mark.integration

DURATION_S = 20.0
@pytest.fixture(scope="module")
def fault_free_run(tmp_path_factory, paper_gains_path):
    out = tmp_path_factory.mktemp("sitl") / "fault-free"
    cfg = sitl.SitlConfig(scenario="paper-fault-free", run_dir=out, gains=paper_gains_path,
                          duration_s=DURATION_S, progress=False, figures=False)
    return out, sitl.run_one(cfg)


def test_fault_free_run_completes(fault_free_run):
    out, s = fault_free_run
    assert s["faults"] == []
    assert s["sim_s"] == pytest.approx(DURATION_S, abs=0.01)
    assert s["loop"]["dropped"] == 0


def test_no_alarm_at_all_after_the_convergence_window(fault_free_run):
    out, s = fault_free_run
    assert s["false_alarms"] == []
    cl = runlog.read_companion_csv(out / "companion.csv")
    late = [st for t, st in zip(cl.t_s, cl.text["state"]) if t >= metrics.CONVERGENCE_S]
    assert set(late) == {"nominal"}, sorted(set(late))
