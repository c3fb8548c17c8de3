"""The SITL runner when a process dies, and Zenoh through a router (issue 13, rows 1, 2, 10, 11).

Real processes, real UDP on 127.0.0.1, real Zenoh sessions; ports chosen at run time.

* kill -9 of the companion mid-run: the runner lets the plant end on its own command timeout
  (it writes its logs), reports which process died, exits with a clean error (no traceback):
  ``truth.csv`` complete up to the last tick the plant ran, ``run_meta.json`` and
  ``link_stats.json`` written, ``run_info.json`` records both exit codes;
* kill -9 of the plant: the runner waits for the companion's link-lost diagnosis, stops the
  companion as at the end of a run (its summary written), reports the plant's death;
* ``--zenoh-config`` naming no file is an error (exit 2), not a traceback;
* ``--zenoh-config`` with a client-mode config connected to a router: the run completes, the
  runner captures the diagnoses through the router, and an outside subscriber on the router
  sees them too.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from shared.net import free_tcp_port
from tools import sitl

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
DURATION_S = 12.0
KILL_AT_SIM_S = 6.0          # kill after the companion has been running a while (sim time)


def _config(tmp_path: Path, gains: Path, **kw) -> sitl.SitlConfig:
    return sitl.SitlConfig(scenario="paper", run_dir=tmp_path / "run", gains=gains,
                           duration_s=DURATION_S, progress=False, figures=False, **kw)


def _kill_when(run: sitl.SitlRun, who: str, at_s: float, done: threading.Event) -> None:
    """SIGKILL the named child's process group once the captured sim time passes ``at_s``."""
    deadline = time.monotonic() + 120.0
    while time.monotonic() < deadline and not done.is_set():
        t = run.capture.t_sim_s if run.capture else None
        child = getattr(run, who)
        if t is not None and t >= at_s and child is not None:
            os.killpg(child.pid, signal.SIGKILL)
            return
        time.sleep(0.02)


def _run_with_kill(tmp_path: Path, gains: Path, who: str) -> tuple[sitl.SitlRun, str]:
    cfg = _config(tmp_path, gains)
    done = threading.Event()
    with sitl.SitlRun(cfg) as run:
        killer = threading.Thread(target=_kill_when, args=(run, who, KILL_AT_SIM_S, done),
                                  daemon=True)
        with pytest.raises(sitl.SitlError) as err:
            run.run([lambda r: killer.start()])
        done.set()
    return run, str(err.value)


def _truth_rows(run_dir: Path) -> list[list[str]]:
    lines = (run_dir / "truth.csv").read_text().splitlines()
    return [ln.split(",") for ln in lines[1:] if ln and not ln.startswith("#")]


def test_companion_killed_mid_run_loses_no_plant_log(tmp_path, paper_gains_path):
    run, msg = _run_with_kill(tmp_path, paper_gains_path, "companion")
    assert "the companion died (killed by SIGKILL)" in msg, msg
    assert "Traceback" not in msg
    rows = _truth_rows(run.run_dir)
    ticks = [int(r[0]) for r in rows]
    t_s = [int(r[1]) / 1e6 for r in rows]
    # every tick from 0 up to the kill, none after the end of the run, none twice
    assert ticks == list(range(len(ticks)))
    assert KILL_AT_SIM_S - 1.0 <= t_s[-1] < DURATION_S
    for name in ("run_meta.json", "link_stats.json", "run_info.json"):
        assert json.loads((run.run_dir / name).read_text()), name
    info = json.loads((run.run_dir / "run_info.json").read_text())
    assert info["exit_codes"]["companion"] == -signal.SIGKILL
    assert info["exit_codes"]["plant"] not in (None, -signal.SIGKILL)


def test_plant_killed_mid_run_companion_reports_link_lost(tmp_path, paper_gains_path):
    run, msg = _run_with_kill(tmp_path, paper_gains_path, "plant")
    assert "the plant died (killed by SIGKILL)" in msg, msg
    assert "Traceback" not in msg
    states = [json.loads(ln)["state"] for ln in
              (run.run_dir / "diagnoses.jsonl").read_text().splitlines() if ln]
    assert states[-1] == "link-lost", states
    summary = json.loads((run.run_dir / "companion_summary.json").read_text())
    assert summary
    info = json.loads((run.run_dir / "run_info.json").read_text())
    assert info["exit_codes"]["plant"] == -signal.SIGKILL
    assert info["exit_codes"]["companion"] == 0
    assert (run.run_dir / "companion.csv").stat().st_size > 0


def test_missing_zenoh_config_is_an_error_not_a_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "tools.sitl", "--zenoh-config",
                        str(tmp_path / "nonexistent.json5"), "--out", str(tmp_path / "r")],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2
    assert "nonexistent.json5: no such file" in r.stderr
    assert "Traceback" not in r.stderr


def test_routed_zenoh_end_to_end(tmp_path, paper_gains_path):
    """A Zenoh router (the Python API, mode router), the pair as its clients, the runner's
    capture through it, and an outside client subscriber: every one sees the diagnoses."""
    import zenoh

    from companion import schema

    port = free_tcp_port()
    rcfg = zenoh.Config()
    rcfg.insert_json5("mode", json.dumps("router"))
    rcfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    rcfg.insert_json5("scouting/multicast/enabled", "false")
    client = tmp_path / "client.json5"
    client.write_text(json.dumps({"mode": "client",
                                  "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                                  "scouting": {"multicast": {"enabled": False}}}))
    router = zenoh.open(rcfg)
    outside: list[dict] = []
    try:
        sub_session = zenoh.open(zenoh.Config.from_file(str(client)))
        sub = sub_session.declare_subscriber(
            schema.key_expr("quad1", "diagnosis"),
            lambda s: outside.append(schema.decode(s.payload.to_bytes())))
        cfg = _config(tmp_path, paper_gains_path, zenoh_config=str(client))
        cfg.duration_s = 22.0                       # through the y fault at 20 s
        with sitl.SitlRun(cfg) as run:
            run.run()
        captured = [json.loads(ln) for ln in
                    (run.run_dir / "diagnoses.jsonl").read_text().splitlines() if ln]
        time.sleep(0.5)
        sub.undeclare()
        sub_session.close()
    finally:
        router.close()
    assert run.zenoh_endpoint is None            # nothing dialled outside the config
    for seen in (captured, outside):
        isolated = [d.get("sensor") for d in seen if d.get("state") == "isolated"]
        assert "y" in isolated, [(d.get("state"), d.get("sensor")) for d in seen]
