"""End to end: ``python -m plant_sim`` and ``python -m companion`` as real processes.

Free ports are picked at run time.  A Zenoh subscriber in the test connects to the
companion's listen endpoint and must see diagnoses and status payloads of the documented
schema.  Skips (with the reason) when the plant CLI or a gain set is not available.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from companion import schema
from companion.zenoh_io import ZenohSettings, loopback_endpoint, subscribe
from shared.net import free_udp_port

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.integration


def plant_cli_available() -> str | None:
    r = subprocess.run([sys.executable, "-m", "plant_sim", "--help"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    if r.returncode != 0 or "--mavlink" not in r.stdout:
        return f"python -m plant_sim is not usable: {r.stderr.strip()[-300:]}"
    return None


@pytest.fixture(scope="module")
def gains_file(tmp_path_factory) -> Path:
    from test_companion_io_app import fixture_gains_file
    return fixture_gains_file(tmp_path_factory.mktemp("gains"))


def test_plant_and_companion_processes_lockstep_3s(tmp_path, gains_file):
    reason = plant_cli_available()
    if reason:
        pytest.skip(reason)
    port = free_udp_port()
    zep = loopback_endpoint()
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on_sample(key: str, data: bytes) -> None:
        with lock:
            got.append((key, data))

    # The test listens and the companion connects: it finds us as soon as it opens Zenoh
    # (a connect to a not-yet-listening peer would wait for Zenoh's retry back-off).
    session, sub = subscribe(ZenohSettings(listen=[zep]), "quadfdi/quad1/**", on_sample)
    plant = subprocess.Popen(
        [sys.executable, "-m", "plant_sim", "--scenario", "paper-fault-free", "--lockstep",
         "--duration-s", "3", "--mavlink", f"udpin:127.0.0.1:{port}",
         "--log-dir", str(tmp_path / "plant"), "--peer-timeout-s", "60"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    comp = subprocess.Popen(
        [sys.executable, "-m", "companion", "--gains", str(gains_file),
         "--scenario", "paper-fault-free", "--mavlink", f"udpout:127.0.0.1:{port}",
         "--zenoh-connect", zep, "--exit-after-silence-s", "1.0", "--max-duration-s", "120",
         "--log-dir", str(tmp_path / "comp")],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        p_out, p_err = plant.communicate(timeout=180)
        c_out, c_err = comp.communicate(timeout=60)
    finally:
        for p in (plant, comp):
            if p.poll() is None:
                p.kill()
        sub.undeclare()
        session.close()
    assert plant.returncode == 0, p_err[-2000:]
    assert comp.returncode == 0, c_err[-2000:]

    # The plant's sim time reached 3 s: 750 ticks of 4 ms, every one answered in lockstep.
    stats = json.loads((tmp_path / "plant" / "link_stats.json").read_text())
    assert stats["ticks_done"] == 750 and stats["rx_commands_ok"] == 750
    assert stats["rx_commands_invalid"] == 0
    with open(tmp_path / "plant" / "truth.csv") as f:
        truth = list(csv.DictReader(f))
    assert int(truth[-1]["t_us"]) == 2_996_000   # the last tick integrates to 3.000 s
    summary = json.loads((tmp_path / "comp" / "companion_summary.json").read_text())
    assert summary["steps"] == 750 and summary["rejected_total"] == 0
    assert summary["stop_reason"].startswith("no measurement set")
    with open(tmp_path / "comp" / "companion.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["t_us"]) for r in rows] == [int(t["t_us"]) for t in truth]
    # Measurements arrive in the internal frames: compare with the plant's own record.
    for name, col in (("y_x", "meas_x_m"), ("y_y", "meas_y_m"), ("y_z", "meas_z_m"),
                      ("y_psi", "meas_psi_rad"), ("y_theta", "meas_theta_rad"),
                      ("y_w", "meas_w_m_s")):
        err = max(abs(float(r[name]) - float(t[col])) for r, t in zip(rows, truth))
        assert err < 1e-5, (name, err)

    # Zenoh: diagnoses and status of the documented schema.
    with lock:
        samples = list(got)
    kinds: dict[str, list[dict]] = {}
    for key, data in samples:
        vehicle, topic = schema.topic_of(key)
        kinds.setdefault(topic, []).append(schema.decode(data))
    assert kinds.get("diagnosis"), f"no diagnosis over Zenoh; got {sorted(kinds)}"
    assert kinds.get("status") and kinds.get("residuals")
    states = [d["state"] for d in kinds["diagnosis"]]
    # The plant ends with its "run complete" HEARTBEAT: the silence after it is the end of
    # the run, not a lost link (companion/README.md, link loss).
    assert "nominal" in states and "link-lost" not in states
    assert [e["event"] for e in summary["link_events"]] == ["ended"]
    assert any(s["link"]["state"] == "up" for s in kinds["status"])
