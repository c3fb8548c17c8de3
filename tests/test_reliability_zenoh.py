"""No Zenoh peer, or one that disappears: the control loop is unaffected.

Lockstep, so a stall would end the run with the plant's command timeout (exit code 3); the
assertions are counts: every tick answered, the companion's step count equals the ticks,
the sim time reached the end.  Case 1: the companion connects to an endpoint nobody listens
on.  Case 2: a subscriber peer *process* receives samples and is SIGKILLed mid-run.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from _reliability import read_json, write_scenario
from tools.bench import companion_command, plant_command, process_groups, start_group, stop_group
from shared.net import free_tcp_port, free_udp_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

HERE = Path(__file__).resolve().parent


def _run(tmp: Path, gains: Path, scn: Path, duration_s: float, zenoh_args: list[str],
         during=None) -> tuple[dict, dict]:
    port = free_udp_port()
    with process_groups() as procs:
        plant = start_group(plant_command(str(scn), port, "--lockstep", "--log-dir",
                                          str(tmp / "plant"), "--peer-timeout-s", "60",
                                          "--command-timeout-s", "5", "--log-level", "WARNING"),
                            tmp / "plant.log")
        procs.append(plant)
        comp = start_group(companion_command(gains, str(scn), port, *zenoh_args,
                                             "--exit-after-silence-s", "2",
                                             "--max-duration-s", "150", "--log-dir",
                                             str(tmp / "comp"), "--log-level", "info"),
                           tmp / "comp.log")
        procs.append(comp)
        if during is not None:
            during(plant)
        plant.wait(timeout=200)
        comp.wait(timeout=60)
    assert plant.returncode == 0, (tmp / "plant.log").read_text()[-3000:]
    assert comp.returncode == 0, (tmp / "comp.log").read_text()[-3000:]
    return read_json(tmp / "plant" / "link_stats.json"), read_json(tmp / "comp" /
                                                                  "companion_summary.json")


def test_no_zenoh_peer(tmp_path: Path, paper_gains_path: Path) -> None:
    duration = 4.0
    scn = write_scenario(tmp_path / "scn.toml", duration)
    nobody = f"tcp/127.0.0.1:{free_tcp_port()}"
    stats, summary = _run(tmp_path, paper_gains_path, scn, duration, ["--zenoh-connect", nobody])
    n = int(duration * 250)
    assert stats["ticks_done"] == stats["rx_commands_ok"] == n
    assert summary["steps"] == n and summary["last_t_sim_s"] == pytest.approx(duration - 0.004)
    z = summary["zenoh"]
    assert z["enqueued"] > 0, z          # the loop kept publishing, to nobody


def test_zenoh_peer_disappears(tmp_path: Path, paper_gains_path: Path) -> None:
    duration = 16.0
    scn = write_scenario(tmp_path / "scn.toml", duration)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    sub = subprocess.Popen([sys.executable, str(HERE / "_reliability.py"), "subscribe",
                            "--listen", ep], stdout=subprocess.PIPE, text=True,
                           start_new_session=True)
    got = {"n": 0, "ready": False}

    def reader() -> None:
        for line in sub.stdout:                     # type: ignore[union-attr]
            if line.startswith("ready"):
                got["ready"] = True
            elif line.startswith("sample"):
                got["n"] += 1

    threading.Thread(target=reader, daemon=True).start()
    t_end = time.monotonic() + 60
    while not got["ready"] and time.monotonic() < t_end:
        time.sleep(0.05)
    assert got["ready"], "subscriber did not start"
    killed = {"at_samples": None}

    def kill_mid_run(plant: subprocess.Popen) -> None:
        # Kill the peer once it has received samples, while the run is still going.
        t_end = time.monotonic() + 120
        while got["n"] < 30 and plant.poll() is None and time.monotonic() < t_end:
            time.sleep(0.02)
        killed["at_samples"] = got["n"]
        killed["plant_running"] = plant.poll() is None
        stop_group(sub, sig=signal.SIGKILL)

    try:
        stats, summary = _run(tmp_path, paper_gains_path, scn, duration,
                              ["--zenoh-connect", ep], during=kill_mid_run)
    finally:
        stop_group(sub, sig=signal.SIGKILL)
    assert killed["at_samples"] and killed["at_samples"] >= 30
    assert killed["plant_running"], "the run ended before the peer was killed"
    n = int(duration * 250)
    assert stats["ticks_done"] == stats["rx_commands_ok"] == n
    assert summary["steps"] == n
    z = summary["zenoh"]
    # Publishing went on after the peer vanished (the queue never blocked the loop).
    assert z["enqueued"] > killed["at_samples"]
