"""tools.inprocess and tools.bench: the in-process engine is the two-process rig, the figures."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from _reliability import read_csv, read_json
from tools import bench
from tools.inprocess import CoreFactory, InProcessLoop, run_scenario


@pytest.fixture(scope="module")
def gains(paper_gains_path):
    from design.gains import load
    return load(paper_gains_path)


def _scenario(name: str, duration_s: float):
    from shared.scenario import load_scenario
    return load_scenario(name).with_overrides(duration_s=duration_s)


def test_core_factory_gives_independent_cores(gains) -> None:
    """Cores of one factory (one calibration, copied) run as a self-calibrated core does."""
    f = CoreFactory(gains)
    sc = _scenario("paper", 1.0)
    x0 = np.asarray(sc.initial_estimate, dtype=float)
    r1 = InProcessLoop(sc, gains, f(x0, True)).run()
    r2 = InProcessLoop(sc, gains, f(x0, True)).run()
    r3 = run_scenario(sc, gains)             # calibrating its own decision
    np.testing.assert_array_equal(r1.position, r2.position)
    np.testing.assert_array_equal(r1.position, r3.position)
    assert r1.state == r2.state == r3.state


@pytest.mark.integration
def test_inprocess_equals_two_process_lockstep(tmp_path: Path, paper_gains_path: Path,
                                               gains) -> None:
    """Same scenario and gains: the same true trajectory and diagnoses, tick for tick."""
    duration = 2.0
    port = bench.free_udp_port()
    with bench.process_groups() as procs:
        plant = bench.start_group(bench.plant_command(
            "paper", port, "--lockstep", "--duration-s", str(duration), "--log-dir",
            str(tmp_path / "plant"), "--peer-timeout-s", "60"), tmp_path / "plant.log")
        procs.append(plant)
        comp = bench.start_group(bench.companion_command(
            paper_gains_path, "paper", port, "--no-zenoh", "--exit-after-silence-s", "2",
            "--log-dir", str(tmp_path / "comp")), tmp_path / "comp.log")
        procs.append(comp)
        plant.wait(timeout=120)
        comp.wait(timeout=60)
    assert plant.returncode == 0, (tmp_path / "plant.log").read_text()[-2000:]
    truth = read_csv(tmp_path / "plant" / "truth.csv")
    crow = read_csv(tmp_path / "comp" / "companion.csv")
    res = run_scenario(_scenario("paper", duration), gains)
    assert len(truth) == len(crow) == res.ticks == 500
    for i, ax in enumerate(("true_x_m", "true_y_m", "true_z_m", "true_psi_rad")):
        got = np.array([float(r[ax]) for r in truth])
        np.testing.assert_allclose(res.position[:, i], got, rtol=0, atol=1e-9, err_msg=ax)
    assert [r["state"] for r in crow] == res.state
    assert [r["source"] for r in crow] == res.source


def test_bench_inprocess_figures(paper_gains_path: Path) -> None:
    out = bench.bench_inprocess(paper_gains_path, steps=250, repeat=2)
    x = out["inprocess_x_real_time"]
    assert x["sim_s"] == pytest.approx(1.0) and x["ticks"] == 250 and x["median"] > 0
    assert len(x["runs_s"]) == 2 and x["deterministic"]


def test_bench_targets_and_table() -> None:
    figs = {"companion_compute_us": {"median": 10.0, "p99": 25.0},
            "loopback_latency_ms": {"median": 0.2, "p99": 0.4},
            "lockstep_x_real_time": {"median": 31.0, "p99": None},
            "inprocess_x_real_time": {"median": 5.0, "p99": None},
            "cold_start_s": {"median": 31.0, "p99": None}}
    met = bench.judge(figs)
    assert met == {"companion_compute_us": True, "loopback_latency_ms": False,
                   "loopback_latency_ms.p99": True, "lockstep_x_real_time": True,
                   "inprocess_x_real_time": False, "cold_start_s": False,
                   "companion_start_s": None, "plant_start_s": None}
    t = bench.table(figs)
    assert "companion_compute_us" in t and "NO" in t and "yes" in t
    assert "plant_start_s" not in t          # a figure not measured is not printed
    assert bench.dist([1.0, float("nan"), 3.0])["n"] == 2


def test_bench_cli_json(paper_gains_path: Path, capsys) -> None:
    assert bench.main(["--gains", str(paper_gains_path), "--skip-design", "--skip-processes",
                       "--skip-start", "--steps", "250", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert {"inprocess_x_real_time", "targets_met"} <= set(res)
    assert "cold_start_s" not in res and "lockstep_x_real_time" not in res


@pytest.mark.integration
def test_bench_process_figures_small(paper_gains_path: Path) -> None:
    lat = bench.bench_loopback(paper_gains_path, ticks=100, warmup=50, zenoh=False)
    f = lat["loopback_latency_ms"]
    assert f["n"] == 100 and 0 < f["median"] <= f["p99"]
    ls = bench.bench_lockstep(paper_gains_path, zenoh=False, duration_s=2.0)
    x = ls["lockstep_x_real_time"]
    assert x["ticks"] == 500 and x["median"] > 0 and math.isfinite(x["median"])
    c = ls["companion_compute_us"]
    assert 0 < c["median"] <= c["p99"]
    st = bench.bench_process_start(paper_gains_path, zenoh=False)
    assert 0 < st["companion_start_s"]["median"] < 60
    assert 0 < st["plant_start_s"]["median"] < 60


def test_help() -> None:
    import subprocess
    import sys
    for mod in ("tools.bench", "tools.inprocess", "tools.fastloop", "tools.campaign",
                "tools.compile"):
        r = subprocess.run([sys.executable, "-m", mod, "--help"], cwd=bench.REPO_ROOT,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "usage" in r.stdout, (mod, r.stderr)
