"""Ground stations see the diagnoses; errors name the right port (issue 13, rows 9 and 11).

* row 9: a lockstep run whose z bias is isolated, watched by three ground stations at once:
  a listener on the plant's ``--gcs`` output, a client on the plant's own port (HEARTBEAT
  MAV_TYPE_GCS) and MAVProxy (``--master udpout:`` to the plant's port, ``--daemon``).
  The companion's STATUSTEXT (component 191) reaches all three (the plant forwards the
  paired peer's packets as a router would, and relays its STATUSTEXT from component 1:
  MAVProxy's console prints only its target component's), MAVProxy's own tlog holds both
  and its console prints it; the plant's own "run complete" too.  The run itself is unchanged: every tick
  answered by the companion, no command from a ground station taken.
* row 11: a second plant on a busy port exits 2 naming ``--mavlink`` and the address; a
  busy ``--gcs udpin:`` port names ``--gcs``; a bad ``--peer`` names ``--peer``; a missing
  key file names the file.  No traceback.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
from pathlib import Path

import pytest
from _reliability import write_scenario
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2
from test_reliability_pairing import (Station, companion_to_the_end, finished_run, start_plant,
                                      wait_log)

from shared.net import free_udp_port
from tools.bench import REPO_ROOT, plant_command, process_groups, start_group

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

ISOLATED = "quadfdi: sensor z isolated"


def _tlog_statustext(path: Path) -> list[tuple[int, int, str]]:
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while True:
        m = conn.recv_match(type="STATUSTEXT")
        if m is None:
            return out
        text = m.text if isinstance(m.text, str) else m.text.decode()
        out.append((m.get_srcSystem(), m.get_srcComponent(), text))


def test_companion_statustext_reaches_every_ground_station(tmp_path: Path,
                                                           paper_gains_path: Path) -> None:
    mavproxy = shutil.which("mavproxy.py")
    duration = 8.0
    n = int(duration * 250)
    scn = write_scenario(tmp_path / "scn.toml", duration,
                         {"sensor": "z", "kind": "bias", "start_s": 4.0, "magnitude": 0.5})
    port, gport = free_udp_port(), free_udp_port()
    out_listener = Station(port, mavlink2.MAV_TYPE_GCS, bind_port=gport, heartbeats=False)
    client = Station(port, mavlink2.MAV_TYPE_GCS)
    mp_tlog = tmp_path / "mavproxy.tlog"
    with process_groups() as procs:
        plant = start_plant(scn, port, tmp_path, "--lockstep", "--gcs",
                            f"udpout:127.0.0.1:{gport}")
        procs.append(plant)
        out_listener.start()
        client.start()
        try:
            wait_log(tmp_path / "plant.log", "lockstep: set 0", plant)
            n_clients = 1
            if mavproxy:
                mp = start_group([mavproxy, f"--master=udpout:127.0.0.1:{port}", "--daemon",
                                  "--non-interactive", f"--logfile={mp_tlog}",
                                  f"--state-basedir={tmp_path}", "--default-modules=link"],
                                 tmp_path / "mavproxy.log")
                procs.append(mp)
                n_clients = 2
            wait_log(tmp_path / "plant.log", "ground station", plant, count=n_clients,
                     timeout_s=180)
            companion_to_the_end(paper_gains_path, scn, port, tmp_path, plant, procs)
        finally:
            client.close()
            out_listener.close()
    st, summary = finished_run(tmp_path, plant)
    print("row 9: forwarded", st["tx_forwarded"], "clients", st["clients"], "rejected",
          st["rejected"], "| --gcs output", out_listener.statustext, "| client",
          client.statustext)
    assert st["ticks_done"] == st["rx_commands_ok"] == summary["steps"] == n
    assert any(d["state"] == "isolated" and d["sensor"] == "z" for d in summary["diagnoses"])
    assert summary["mavlink"]["sent"]["STATUSTEXT"] >= 1
    assert st["tx_forwarded"] >= 1
    for station in (out_listener, client):
        texts = station.statustext
        assert any(c == 191 and t.startswith(ISOLATED) for _, c, t in texts), texts
        assert any(c == 1 and t.startswith(ISOLATED) for _, c, t in texts), texts
        assert (1, 1, "plant_sim: run complete") in texts, texts
        assert station.count("HEARTBEAT", (1, 1)) >= 2
    # The client on the plant's port got the ground-station rate, not every set.
    assert 0 < len(client.marker_ms) <= n // 5 + n // 250 + 5
    if mavproxy:
        texts = _tlog_statustext(mp_tlog)
        print("row 9: MAVProxy tlog STATUSTEXT", texts)
        assert any(c == 191 and t.startswith(ISOLATED) for _, c, t in texts), texts
        assert f"AP: {ISOLATED}" in (tmp_path / "mavproxy.log").read_text()


# =========================================================================== row 11
def _plant_error(*args: str, timeout: float = 120.0) -> tuple[int, str]:
    r = subprocess.run(plant_command("paper", *args), cwd=str(REPO_ROOT), capture_output=True,
                       check=False,
                       text=True, timeout=timeout)
    return r.returncode, r.stdout + r.stderr


def test_second_plant_on_a_busy_port_is_an_error(tmp_path: Path) -> None:
    port = free_udp_port()
    scn = write_scenario(tmp_path / "scn.toml", 1.0)
    with process_groups() as procs:
        first = start_plant(scn, port, tmp_path, "--lockstep")
        procs.append(first)
        wait_log(tmp_path / "plant.log", "lockstep: set 0", first)
        code, text = _plant_error(port, "--lockstep", "--no-logs")
        assert first.poll() is None       # the first plant is not disturbed
    print("row 11 second plant:", text.strip().splitlines()[-1])
    assert code == 2, text
    assert f"--mavlink udpin:127.0.0.1:{port}" in text and "in use" in text, text
    assert "Traceback" not in text


def test_busy_gcs_port_and_bad_options_name_themselves(tmp_path: Path) -> None:
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    bport = busy.getsockname()[1]
    try:
        code, text = _plant_error(free_udp_port(), "--no-logs", "--gcs",
                                  f"udpin:127.0.0.1:{bport}")
    finally:
        busy.close()
    print("row 11 busy --gcs:", text.strip().splitlines()[-1])
    assert code == 2 and f"--gcs udpin:127.0.0.1:{bport}" in text and "in use" in text, text
    assert "--mavlink" not in text.strip().splitlines()[-1]
    assert "Traceback" not in text
    code, text = _plant_error(free_udp_port(), "--no-logs", "--peer", "nowhere")
    assert code == 2 and "--peer 'nowhere'" in text and "Traceback" not in text, text
    missing = tmp_path / "no-such.key"
    code, text = _plant_error(free_udp_port(), "--no-logs", "--signing-key", str(missing))
    assert code == 2 and str(missing) in text and "Traceback" not in text, text
