"""The SITL runner when a process dies, and Zenoh through a router (issue 13, rows 1, 2, 10, 11).

Real processes, real UDP on 127.0.0.1, real Zenoh sessions; ports chosen at run time.

* kill -9 of the plant mid-run (``python -m tools.sitl`` as its own process, its child
  killed at a stated sim time): truth.csv holds every tick up to the kill less at most its
  0.1 s block (>= t_kill x 250 - 25 rows, none torn, or a torn last line reported by the
  runner), run_meta.json / link_stats.json as of the last second ("partial"); the runner
  waits for the companion's link-lost diagnosis and stops it as at the end of a run (its
  companion.csv and summary complete), exits 1 with a message naming the plant and the
  files it left, no traceback;
* kill -9 of the companion: companion.csv likewise (>= t_kill x 250 - 25 rows); the plant
  ends on its own command timeout with its logs final; the runner names the companion;
* the streamed truth.csv is byte for byte the in-memory table;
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


def _child_pid(parent: int, module: str) -> int | None:
    """The pid of the runner's child ``python -m <module>`` (from /proc), or None."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == parent and b"-m" in cmd and module.encode() in cmd:
            return int(d.name)
    return None


def _last_t_sim(path: Path) -> float | None:
    """Sim time of the last complete line of the runner's residuals capture."""
    try:
        lines = path.read_bytes().split(b"\n")[:-1]
    except OSError:
        return None
    return json.loads(lines[-1])["t_sim_s"] if lines else None


def _runner_with_kill(tmp_path: Path, gains: Path, module: str
                      ) -> tuple[int, str, Path, float]:
    """``python -m tools.sitl`` as its own process; SIGKILL its child ``python -m <module>``
    once the captured sim time passes KILL_AT_SIM_S.  (rc, stderr, run dir, sim time of the
    kill, from the last residuals payload the runner captured before it)."""
    run_dir = tmp_path / "run"
    err_path = tmp_path / "runner.stderr"
    with open(err_path, "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "tools.sitl", "--scenario", "paper",
                                 "--duration-s", str(DURATION_S), "--gains", str(gains),
                                 "--out", str(run_dir), "--no-figures", "--no-progress"],
                                cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err)
        try:
            t_kill = None
            deadline = time.monotonic() + 240.0
            while t_kill is None:
                assert proc.poll() is None, err_path.read_text()[-3000:]
                assert time.monotonic() < deadline, "the run never reached the kill time"
                t = _last_t_sim(run_dir / "residuals.jsonl")
                if t is not None and t >= KILL_AT_SIM_S:
                    pid = _child_pid(proc.pid, module)
                    assert pid is not None, f"no child python -m {module}"
                    os.kill(pid, signal.SIGKILL)
                    t_kill = t
                time.sleep(0.01)
            rc = proc.wait(timeout=180)
        finally:
            if proc.poll() is None:
                proc.kill()
    return rc, err_path.read_text(), run_dir, t_kill


def _csv_rows(path: Path) -> tuple[list[str], list[list[str]], bool]:
    """(header, complete rows, torn last line?) of a CSV a process may have been killed
    writing: a last line without its newline is torn, never counted."""
    data = path.read_bytes()
    torn = bool(data) and not data.endswith(b"\n")
    lines = data.decode().split("\n")
    lines = lines[:-1]                       # the torn tail, or "" after the last newline
    return lines[0].split(","), [ln.split(",") for ln in lines[1:]], torn


def _report(run_dir: Path, who: str, t_kill: float) -> None:
    """Print what each process left (pytest -s shows it; the README quotes it)."""
    files = sitl.file_report(run_dir)
    print(f"\nkill -9 of the {who} at t = {t_kill:.3f} s sim: "
          + ", ".join(f"{k} {v}" for k, v in files.items()))


def test_plant_killed_nothing_lost(tmp_path, paper_gains_path):
    """kill -9 of the plant: truth.csv complete up to its last 0.1 s block, run_meta.json and
    link_stats.json as of the last second (partial), the companion stopped cleanly after
    its link-lost (companion.csv complete, its summary written), the runner's rc 1 and
    one message naming the plant, no traceback."""
    rc, err, run_dir, t_kill = _runner_with_kill(tmp_path, paper_gains_path, "plant_sim")
    _report(run_dir, "plant", t_kill)
    assert rc == 1, err[-3000:]
    assert "the plant died (killed by SIGKILL) before the end of the run" in err, err[-3000:]
    assert "Traceback" not in err
    header, rows, torn = _csv_rows(run_dir / "truth.csv")
    assert all(len(r) == len(header) for r in rows)
    ticks = [int(r[0]) for r in rows]
    assert ticks == list(range(len(ticks)))               # every tick, none twice
    assert len(rows) >= t_kill * 250 - 25, (len(rows), t_kill)
    assert all(r[header.index("cmd_source")] != "-1" for r in rows)   # each one answered
    report = sitl.file_report(run_dir)
    assert report["truth.csv"].startswith(f"{len(rows)} rows")
    assert ("torn" in report["truth.csv"]) == torn
    assert f"truth.csv {report['truth.csv']}" in err    # the runner's message says so
    meta = json.loads((run_dir / "run_meta.json").read_text())
    assert meta["partial"] is True and meta["ticks"]["done"] >= (t_kill - 1.0) * 250 - 25
    stats = json.loads((run_dir / "link_stats.json").read_text())
    assert stats["partial"] is True and stats["exit_code"] is None
    # the companion saw the link go and was stopped as at the end of a run
    header_c, rows_c, torn_c = _csv_rows(run_dir / "companion.csv")
    assert not torn_c and all(len(r) == len(header_c) for r in rows_c)
    assert len(rows_c) >= t_kill * 250 - 25
    states = [json.loads(ln)["state"] for ln in
              (run_dir / "diagnoses.jsonl").read_text().splitlines() if ln]
    assert states[-1] == "link-lost", states
    assert json.loads((run_dir / "companion_summary.json").read_text())["steps"] > 0
    info = json.loads((run_dir / "run_info.json").read_text())
    assert info["exit_codes"]["plant"] == -signal.SIGKILL
    assert info["exit_codes"]["companion"] == 0


def test_companion_killed_nothing_lost(tmp_path, paper_gains_path):
    """kill -9 of the companion: companion.csv complete up to its last 0.1 s flush (a torn
    last line only if the kill hit a write, and then reported), the plant ended on its own
    command timeout with complete logs, the runner's rc 1 and one message naming the
    companion, no traceback."""
    rc, err, run_dir, t_kill = _runner_with_kill(tmp_path, paper_gains_path, "companion")
    _report(run_dir, "companion", t_kill)
    assert rc == 1, err[-3000:]
    assert "the companion died (killed by SIGKILL)" in err, err[-3000:]
    assert "the plant then ended (exit code 3)" in err
    assert "Traceback" not in err
    header, rows, torn = _csv_rows(run_dir / "companion.csv")
    assert all(len(r) == len(header) for r in rows)
    assert len(rows) >= t_kill * 250 - 25, (len(rows), t_kill)
    t_us = [int(r[1]) for r in rows]
    assert t_us == [4000 * k for k in range(len(rows))]   # every set, in order
    report = sitl.file_report(run_dir)
    assert report["companion.csv"].startswith(f"{len(rows)} rows")
    assert ("torn" in report["companion.csv"]) == torn
    # its summary as last rewritten while running (at the first set, then every 1 s wall)
    assert report["companion_summary.json"].endswith(", partial"), report
    partial = json.loads((run_dir / "companion_summary.json").read_text())
    assert partial["partial"] is True and 0 <= partial["steps"] <= len(rows)
    # the plant: all of its logs, final
    header_t, rows_t, torn_t = _csv_rows(run_dir / "truth.csv")
    assert not torn_t and [int(r[0]) for r in rows_t] == list(range(len(rows_t)))
    assert KILL_AT_SIM_S * 250 <= len(rows_t) < DURATION_S * 250
    for name in ("run_meta.json", "link_stats.json"):
        assert "partial" not in json.loads((run_dir / name).read_text()), name
    info = json.loads((run_dir / "run_info.json").read_text())
    assert info["exit_codes"]["companion"] == -signal.SIGKILL
    assert info["exit_codes"]["plant"] == 3


def test_streamed_truth_is_the_in_memory_table(tmp_path):
    """PlantSession.stream_logs writes, block by block, the bytes write_csv writes at once;
    mid-run the file holds every complete tick up to the last 0.1 s block."""
    from plant_sim.physics import hover_command
    from plant_sim.session import PlantSession
    from shared.scenario import load_scenario

    sc = load_scenario("paper").with_overrides(1.0, None)
    s = PlantSession(sc)
    s.stream_logs(tmp_path / "a")
    hover = hover_command(sc.airframe)
    for _ in range(137):
        s.tick()
        s.apply(hover)
    s.tick()                                             # one tick left unanswered
    s.recorder.catch_up()
    mid = (tmp_path / "a" / "truth.csv").read_bytes()
    assert mid.endswith(b"\n") and mid.count(b"\n") - 1 == 125    # 5 blocks of 25
    assert json.loads((tmp_path / "a" / "run_meta.json").read_text())["partial"] is True
    s.write_logs(tmp_path / "a")
    s.write_logs(tmp_path / "b")                         # from memory
    a = (tmp_path / "a" / "truth.csv").read_bytes()
    assert a == (tmp_path / "b" / "truth.csv").read_bytes()
    assert a.startswith(mid) and a.count(b"\n") - 1 == 138
    assert a.rstrip(b"\n").rsplit(b"\n", 1)[1].split(b",")[s.recorder.columns.index(
        "cmd_source")] == b"-1"
    meta = json.loads((tmp_path / "a" / "run_meta.json").read_text())
    assert "partial" not in meta and meta["ticks"]["done"] == 137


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
