"""Entry points of tools: --help, bad input, teardown when a child dies, listener formatting."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tools import listen, sitl

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("mod", ["tools.sitl", "tools.plot", "tools.listen", "tools.ftc_seeds"])
def test_help(mod):
    r = subprocess.run([sys.executable, "-m", mod, "--help"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and "usage:" in r.stdout


def test_listen_without_endpoint_is_a_usage_error():
    assert listen.main([]) == 2


def test_listen_line_format():
    p = {"schema": "quadfdi.diagnosis", "version": 1, "vehicle": "quad1", "t_sim_s": 20.348,
         "t_wall_unix_s": 1.0, "seq": 42, "reason": "change", "state": "isolated",
         "sensor": "y", "onset_t_s": 20.212,
         "signature": {"x": True, "y": False, "z": True, "psi": True},
         "residuals": {}, "thresholds": {}, "invalid_sensors": [], "candidates": ["y"],
         "ftc": {"enabled": True, "source": "no_y"}}
    line = listen.format_diagnosis(p)
    for part in ("20.348", "ISOLATED", "sensor y", "onset 20.212 s", "fired x.zp", "ftc no_y",
                 "[change]"):
        assert part in line, (part, line)


def test_bad_scenario_is_a_clear_error(tmp_path):
    with pytest.raises(sitl.SitlError, match="scenario"):
        sitl.SitlRun(sitl.SitlConfig(scenario="no-such-scenario", run_dir=tmp_path / "r"))


def test_free_ports_are_distinct_and_bindable():
    ports = {sitl.free_udp_port() for _ in range(5)}
    assert len(ports) >= 4 and all(1024 < p < 65536 for p in ports)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for our purposes
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except OSError:
        return False


@pytest.mark.integration
def test_companion_dying_mid_run_fails_cleanly_without_orphans(tmp_path, paper_gains_path):
    cfg = sitl.SitlConfig(scenario="paper", run_dir=tmp_path / "r", gains=paper_gains_path,
                          progress=False, figures=False,
                          companion_args=["--max-duration-s", "4"])
    with pytest.raises(sitl.SitlError, match=r"the companion died \(exit code 0\).*"
                                             r"the plant then ended \(exit code 3\)"):
        with sitl.SitlRun(cfg) as run:
            try:
                run.run()
            finally:
                pids = [c.pid for c in (run.plant, run.companion) if c is not None]
    assert len(pids) == 2
    assert not any(_alive(p) for p in pids)
    # the plant ended on its own command timeout and wrote its logs
    assert (tmp_path / "r" / "truth.csv").stat().st_size > 0
    assert (tmp_path / "r" / "run_meta.json").stat().st_size > 0


def test_after_compile_all_nothing_compiles_again(paper_gains_path):
    """tools.compile leaves every kernel compiled that the engine, the plant session and the
    companion's start-up (assembler, core) call: afterwards they trigger no numba
    compilation (numba:compile events)."""
    import numpy as np
    from numba.core import event

    from companion.assembly import Assembler
    from design.gains import load
    from design.measurements import output_matrix
    from plant_sim.session import PlantSession
    from shared.scenario import load_scenario
    from tools.compile import compile_all
    from tools.inprocess import CoreFactory, InProcessLoop, assembly_config

    rep = compile_all(paper_gains_path)
    assert list(rep.stages) == ["import", "calibrate", "plant", "companion", "engine"]
    assert rep.total_s >= sum(rep.stages.values()) > 0

    compiled = []

    class Recorder(event.Listener):
        def on_start(self, ev):
            compiled.append(ev.data["dispatcher"].py_func.__qualname__)

        def on_end(self, ev):
            pass

    rec = Recorder()
    event.register("numba:compile", rec)
    try:
        sc = load_scenario("paper").with_overrides(duration_s=0.1)
        gains = load(paper_gains_path)
        InProcessLoop(sc, gains, CoreFactory(gains)(np.asarray(sc.initial_estimate), True)).run()
        s = PlantSession(sc, record=False)
        s.tick()
        s.apply(s.last_command)
        x0 = np.asarray(sc.initial_estimate, dtype=float)
        Assembler(assembly_config(sc), None, output_matrix() @ x0)
        CoreFactory(gains)(x0, True)
    finally:
        event.unregister("numba:compile", rec)
    assert compiled == []
