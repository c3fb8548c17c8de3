"""The paper scenario through ``tools.sitl``: two real processes, real UDP, real Zenoh.

One full 50 s lockstep run per test session (module fixture ``paper_run``); every test
asserts one acceptance criterion on it.  Stated bounds (s, m, rad):

* detection delay <= DETECT_DELAY_MAX_S of each fault, isolated as the faulty sensor;
* the y diagnosis clears within metrics.GRACE_S (3 s) after the sinusoid ends (25 s);
* no false alarm after the convergence window (metrics.CONVERGENCE_S = 5 s);
* healthy tracking: RMSE of reference - true over the fault-free intervals
  ([5, 20] and [28, 45] s) <= HEALTHY_RMSE_MAX per axis (steps of 0.5-0.8 m / 0.32 rad at
  5, 20, 35 s are inside these windows: a first-order response with the tracker's decay
  alpha = 2 /s gives about 0.05 m, the bound leaves room for disturbance and noise);
* FTC on, faulty axis: RMSE of reference - true over the whole fault window <=
  FTC_FAULTY_RMSE_MAX (y: the reference steps by 0.5 m at the sinusoid's onset, 20 s, so
  even the fault-free run has 0.20 m there; measured with FTC on 0.29 m, off 0.28 m; z:
  measured on 0.04 m, off 0.33 m), and from isolation + metrics.FTC_SETTLE_S (1.5 s) to the
  fault's end <= FTC_SETTLED_RMSE_MAX_M (measured on: y 0.026 m, z 0.010 m; FTC off: y
  0.13 m, z 0.33 m).  The residual y transient in [20, 21.6] s (true y dips to 0.82 m) is
  the 0.2-0.5 s between onset and isolation, while the nominal estimate follows the fault.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from companion import schema
from tools import metrics, runlog, sitl

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
DETECT_DELAY_MAX_S = 1.0
HEALTHY_RMSE_MAX = {"x": 0.25, "y": 0.25, "z": 0.25, "psi": 0.15}
FTC_FAULTY_RMSE_MAX = {"y": 0.35, "z": 0.10}       # m, whole fault window
FTC_SETTLED_RMSE_MAX_M = 0.05                       # m, from isolation + FTC_SETTLE_S
SUBSCRIBER_READY_TIMEOUT_S = 30.0

@dataclass
class PaperRun:
    run_dir: Path
    summary: dict[str, Any]
    wall_s: float
    test_payloads: list[dict[str, Any]] = field(default_factory=list)
    test_rejected: int = 0
    listen_stdout: str = ""
    listen_rc: int | None = None


class OwnSubscriber:
    """The test's own Zenoh peer session on the companion's listen endpoint (not the runner's)."""

    def __init__(self, endpoint: str, vehicle: str = "quad1") -> None:
        import zenoh

        from companion.zenoh_io import ZenohSettings, build_config, loopback_endpoint

        self.payloads: list[dict[str, Any]] = []
        self.rejected = 0
        self.status_seen = threading.Event()
        self._lock = threading.Lock()
        self.session = zenoh.open(build_config(ZenohSettings(listen=[loopback_endpoint()],
                                                             connect=[endpoint])))
        self.subs = [self.session.declare_subscriber(schema.key_expr(vehicle, t), self._on)
                     for t in ("diagnosis", "status")]

    def _on(self, sample: Any) -> None:
        try:
            p = schema.decode(sample.payload.to_bytes())
        except schema.SchemaError:
            with self._lock:
                self.rejected += 1
            return
        if p["schema"] == "quadfdi.status":
            self.status_seen.set()
            return
        with self._lock:
            self.payloads.append(p)

    def close(self) -> None:
        from companion.zenoh_io import close_quietly

        close_quietly([*self.subs, self.session])


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory, paper_gains_path) -> PaperRun:
    out = tmp_path_factory.mktemp("sitl") / "paper"
    own: dict[str, Any] = {}

    def before_plant(run: sitl.SitlRun) -> None:
        sub = OwnSubscriber(run.zenoh_endpoint)
        own["sub"] = sub
        if not sub.status_seen.wait(SUBSCRIBER_READY_TIMEOUT_S):
            raise sitl.SitlError("the test's own subscriber saw no status payload")
        own["listen"] = subprocess.Popen(
            [sys.executable, "-m", "tools.listen", "--json", "--connect", run.zenoh_endpoint,
             "--count", "5", "--timeout-s", "60"], cwd=ROOT, stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True)

    cfg = sitl.SitlConfig(scenario="paper", run_dir=out, gains=paper_gains_path,
                          progress=False, figures=True)
    try:
        summary = sitl.run_one(cfg, before_plant=[before_plant])
    finally:
        sub = own.get("sub")
        if sub is not None:
            sub.close()
        lp = own.get("listen")
        if lp is not None:
            try:
                stdout, _ = lp.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                lp.kill()
                stdout, _ = lp.communicate()
            own["listen_out"] = (stdout, lp.returncode)
    stdout, rc = own.get("listen_out", ("", None))
    return PaperRun(run_dir=out, summary=summary, wall_s=summary["wall_s"],
                    test_payloads=list(sub.payloads) if sub else [],
                    test_rejected=sub.rejected if sub else 0, listen_stdout=stdout,
                    listen_rc=rc)


# --------------------------------------------------------------------------- plumbing
def test_run_folder_holds_both_sides_figures_and_summary(paper_run):
    d = paper_run.run_dir
    for name in ("truth.csv", "run_meta.json", "link_stats.json", "plant.tlog", "companion.csv",
                 "companion_summary.json", "diagnoses.jsonl", "residuals.jsonl", "status.jsonl",
                 "run_info.json", "summary.json", "gains.json", "plant.log", "companion.log",
                 "fig3_scheduling.png", "fig4_tracking.png", "fig5_residuals_fault_free.png",
                 "fig6_faulty_residuals.png", "fig7_ftc.png"):
        assert (d / name).is_file(), name
    s = json.loads((d / "summary.json").read_text())
    for k in ("faults", "false_alarms", "tracking_rmse", "tracking_window_s",
              "tracking_rmse_faulty_axis", "loop", "wall_s", "sim_s"):
        assert k in s
    assert s["sim_s"] == pytest.approx(50.0, abs=0.01)
    info = json.loads((d / "run_info.json").read_text())
    assert info["exit_codes"] == {"plant": 0, "companion": 0}
    assert s["loop"]["dropped"] == 0                      # lockstep: every tick answered
    print(f"paper run: {paper_run.wall_s:.1f} s wall for 50 s sim")


def test_tlog_reads_back_with_pymavlink(paper_run):
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(str(paper_run.run_dir / "plant.tlog"))
    counts: Counter[str] = Counter()
    while (msg := m.recv_match()) is not None:
        counts[msg.get_type()] += 1
    m.close()
    ticks = 12500
    for t in ("HIGHRES_IMU", "LOCAL_POSITION_NED", "ATTITUDE", "HIL_ACTUATOR_CONTROLS"):
        assert counts[t] >= ticks * 0.99, (t, counts)


def test_own_zenoh_subscriber_receives_diagnoses(paper_run):
    got = paper_run.test_payloads
    assert paper_run.test_rejected == 0
    for p in got:
        schema.validate(p)
        assert p["vehicle"] == "quad1"
    times = [p["t_sim_s"] for p in got if p["t_sim_s"] is not None]
    assert max(times) > 45.0
    # every change the companion logged reached this subscriber too (keep-alives are 1 Hz
    # of wall time, so their number depends on the machine)
    run = runlog.load_run(paper_run.run_dir)
    run.diagnoses = got
    check = runlog.zenoh_check(run)
    assert check["changes_logged"] >= 5 and check["missing_count"] == 0, check
    states = {(p["state"], p["sensor"]) for p in got}
    assert ("isolated", "y") in states and ("isolated", "z") in states, states
    # the runner's own capture missed no change logged by the companion
    assert paper_run.summary["zenoh"]["missing_count"] == 0, paper_run.summary["zenoh"]


def test_listen_cli_prints_raw_payloads(paper_run):
    lines = [ln for ln in paper_run.listen_stdout.splitlines() if ln.strip()]
    assert paper_run.listen_rc == 0 and len(lines) == 5
    for ln in lines:
        assert schema.validate(json.loads(ln))["schema"] == "quadfdi.diagnosis"


# --------------------------------------------------------------------------- acceptance
def _fault(s: dict[str, Any], sensor: str) -> dict[str, Any]:
    return next(f for f in s["faults"] if f["sensor"] == sensor)


def test_y_sinusoid_detected_and_isolated(paper_run):
    f = _fault(paper_run.summary, "y")
    assert f["detection_delay_s"] is not None and 0.0 < f["detection_delay_s"] <= DETECT_DELAY_MAX_S, f
    assert f["isolated_sensor"] == "y" and f["correct"], f


def test_y_diagnosis_clears_after_the_sinusoid(paper_run):
    f = _fault(paper_run.summary, "y")
    assert f["cleared_s"] is not None and f["cleared_s"] <= f["end_s"] + metrics.GRACE_S, f


def test_z_step_detected_and_isolated(paper_run):
    f = _fault(paper_run.summary, "z")
    assert f["detection_delay_s"] is not None and 0.0 < f["detection_delay_s"] <= DETECT_DELAY_MAX_S, f
    assert f["isolated_sensor"] == "z" and f["correct"], f


def test_no_false_alarm_after_convergence(paper_run):
    assert paper_run.summary["false_alarms"] == []


def test_healthy_axes_track_the_references(paper_run):
    r = paper_run.summary["tracking_rmse_fault_free"]
    assert paper_run.summary["tracking_fault_free_intervals_s"] == [[5.0, 20.0], [28.0, 45.0]]
    for ax, bound in HEALTHY_RMSE_MAX.items():
        assert r[ax] is not None and r[ax] <= bound, (ax, r)


def test_ftc_keeps_the_faulty_axis_within_bound(paper_run):
    s = paper_run.summary
    assert s["ftc"] == "on"
    assert [t["sensor"] for t in s["tracking_rmse_faulty_axis"]] == ["y", "z"]
    for t in s["tracking_rmse_faulty_axis"]:
        assert t["axis"] == t["sensor"] and t["ftc"] == "on"
        assert t["rmse"] <= FTC_FAULTY_RMSE_MAX[t["axis"]], t
        assert t["rmse_settled"] is not None and t["rmse_settled"] <= FTC_SETTLED_RMSE_MAX_M, t
