"""The plant as a real process over loopback UDP: lockstep, determinism, robustness, signing."""

from __future__ import annotations

import json
import os
import random
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from plant_sim.hover_client import run_client
from plant_sim.link import ensure_mavlink2, mavlink2, mavutil
from plant_sim.testing import REPO_ROOT, start_plant
from shared.net import free_udp_port

pytestmark = pytest.mark.integration
HOVER = [0.4291875] * 4     # paper airframe: m g / 4 / thrust_max


def _plant(tmp: Path, *args: str, duration: float = 1.0, scenario: str = "paper",
           name: str = "logs") -> tuple[subprocess.Popen, int, Path]:
    port = free_udp_port()
    logs = tmp / name
    proc = start_plant(["--scenario", scenario, "--lockstep", "--duration-s", str(duration),
                        "--mavlink", f"udpin:127.0.0.1:{port}", "--log-dir", str(logs),
                        "--log-level", "WARNING", *args])
    return proc, port, logs


def _finish(proc: subprocess.Popen, timeout: float = 30.0) -> tuple[int, str]:
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        raise
    return proc.returncode, err


def test_lockstep_loopback_sets_markers_and_sim_time(tmp_path: Path) -> None:
    ensure_mavlink2()
    gport = free_udp_port()
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gport}", source_system=255)
    proc, port, logs = _plant(tmp_path, "--gcs", f"udpout:127.0.0.1:{gport}", duration=1.0)
    types = ("LOCAL_POSITION_NED", "ATTITUDE", "HIGHRES_IMU", "SYSTEM_TIME")
    t0 = time.monotonic()
    res = run_client(f"udpout:127.0.0.1:{port}", HOVER, keep=types)
    wall = time.monotonic() - t0
    code, err = _finish(proc)
    assert code == 0, err
    assert res.ended and res.answered == 250
    hb = res.first["HEARTBEAT"]
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.type == mavlink2.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink2.MAV_AUTOPILOT_GENERIC
    # Sim time advances by exactly 4 ms per tick, and every set is complete and consistently stamped.
    ms = res.marker_ms
    assert ms == [4 * k for k in range(250)]
    for t in types[:3]:
        stamps = [m.time_boot_ms if t != "HIGHRES_IMU" else m.time_usec // 1000
                  for m in res.first[t + "_all"]]
        assert stamps == ms, t
    assert all(m.time_unix_usec == 0 for m in res.first["SYSTEM_TIME_all"])
    # MAVLink 2 on the wire
    assert res.first["SYSTEM_TIME"].get_msgbuf()[0] == 0xFD
    stats = json.loads((logs / "link_stats.json").read_text())
    assert stats["rx_commands_ok"] == 250 and stats["rx_bad_data"] == 0
    print(f"\nlockstep loopback: 250 ticks in {wall:.2f} s wall incl. start "
          f"(plant loop {stats['ticks_per_s']} ticks/s)")
    # The tlog reads back with pymavlink's mavlogdump.py
    dump = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types",
                           "SYSTEM_TIME", str(logs / "plant.tlog")],
                          capture_output=True, text=True, timeout=60, check=False)
    assert dump.returncode == 0, dump.stderr
    assert sum("SYSTEM_TIME" in line for line in dump.stdout.splitlines()) == 250
    truth = (logs / "truth.csv").read_text().splitlines()
    assert len(truth) == 251 and truth[0].startswith("tick,t_us,true_x_m")
    # The ground station output got the heartbeat and the sets decimated to 50 Hz.
    seen: dict[str, int] = {}
    while (m := gcs.recv_match(blocking=False)) is not None:
        seen[m.get_type()] = seen.get(m.get_type(), 0) + 1
    gcs.close()
    assert seen.get("HEARTBEAT", 0) >= 1 and seen.get("SYSTEM_TIME") == 50
    assert seen.get("HIGHRES_IMU") == 50


def test_same_scenario_and_seed_give_identical_truth(tmp_path: Path) -> None:
    outs = []
    for run in ("a", "b"):
        proc, port, logs = _plant(tmp_path, duration=2.0, name=run)
        res = run_client(f"udpout:127.0.0.1:{port}", HOVER)
        code, err = _finish(proc)
        assert code == 0 and res.answered == 500, err
        outs.append(logs)
    a, b = outs
    assert (a / "truth.csv").read_bytes() == (b / "truth.csv").read_bytes()
    assert (a / "run_meta.json").read_bytes() == (b / "run_meta.json").read_bytes()
    meta = json.loads((a / "run_meta.json").read_text())
    assert meta["seed"] == 1 and meta["fault_windows"][0]["sensor"] == "y"


def test_lockstep_timeout_names_the_tick(tmp_path: Path) -> None:
    proc, port, logs = _plant(tmp_path, "--command-timeout-s", "0.5", duration=5.0)
    res = run_client(f"udpout:127.0.0.1:{port}", HOVER, max_sets=20)
    code, err = _finish(proc)
    assert res.answered == 20
    assert code == 3 and "tick 20" in err
    rows = (logs / "truth.csv").read_text().splitlines()
    assert len(rows) == 1 + 21 and rows[-1].split(",")[0] == "20"


def _raw_v2(msgid: int, payload: bytes, seq: int = 0) -> bytes:
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, 7, 7,
                      msgid & 0xFFFF, msgid >> 16)
    return hdr + payload + b"\x00\x00"


def test_garbage_and_bad_commands_are_counted_not_fatal(tmp_path: Path) -> None:
    proc, port, logs = _plant(tmp_path, duration=0.4)
    ensure_mavlink2()
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                      source_component=191)
    mav = conn.mav
    rng = random.Random(5)
    answered = 0
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        mav.heartbeat_send(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID,
                           0, 0, mavlink2.MAV_STATE_ACTIVE)
        m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
        if m is not None:
            break
    done = False
    while not done and time.monotonic() < deadline:
        m = conn.recv_match(blocking=True, timeout=1.0)
        if m is None:
            continue
        if m.get_type() == "HEARTBEAT" and m.system_status == mavlink2.MAV_STATE_POWEROFF:
            done = True
        if m.get_type() != "SYSTEM_TIME":
            continue
        t_us = m.time_boot_ms * 1000
        conn.write(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))))   # noise
        good = mav.hil_actuator_controls_encode(t_us, HOVER + [0.0] * 12, 0, 1).pack(mav)
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        conn.write(bytes(bad_crc))
        conn.write(_raw_v2(54321, b"\x01\x02\x03"))                                    # unknown id
        conn.write(mav.hil_actuator_controls_encode(t_us, [float("nan")] + HOVER[1:] + [0.0] * 12,
                                                    0, 1).pack(mav))                  # invalid
        conn.write(mav.hil_actuator_controls_encode(t_us + 4000, HOVER + [0.0] * 12, 0, 1).pack(mav))
        conn.write(good)
        answered += 1
    conn.close()
    code, err = _finish(proc)
    assert code == 0, err
    assert answered == 100
    st = json.loads((logs / "link_stats.json").read_text())
    assert st["rx_commands_ok"] == 100
    assert st["rx_commands_invalid"] == 100 and st["rx_commands_stale"] == 100
    # Random bytes sometimes frame as packets of unknown ids too: at least one per tick.
    assert st["rx_unknown_id"] >= 100 and st["rx_bad_data"] >= 100


def test_signing_rejects_unsigned_and_accepts_signed(tmp_path: Path) -> None:
    key_file = tmp_path / "key.txt"
    key_file.write_text("correct horse battery staple\n")
    from shared.mavlink_signing import load_signing_key
    key = load_signing_key(key_file)
    assert len(key) == 32
    # Unsigned peer: its HEARTBEATs are rejected, the plant never starts.
    proc, port, logs = _plant(tmp_path, "--signing-key", str(key_file), "--peer-timeout-s", "1.0",
                              duration=0.2, name="unsigned")
    res = run_client(f"udpout:127.0.0.1:{port}", HOVER, timeout_s=1.5)
    code, err = _finish(proc)
    assert code == 4 and res.answered == 0, err
    st = json.loads((logs / "link_stats.json").read_text())
    assert st["rx_bad_signature"] > 0 and st["rx_heartbeats"] == 0
    # Signed peer with the same key: the run completes.
    proc, port, logs = _plant(tmp_path, "--signing-key", str(key_file), duration=0.2, name="signed")
    res = run_client(f"udpout:127.0.0.1:{port}", HOVER, signing_key=key)
    code, err = _finish(proc)
    assert code == 0 and res.answered == 50, err
    # The plant signs what it sends: the incompat flag says so.
    assert res.first["SYSTEM_TIME"].get_header().incompat_flags & mavlink2.MAVLINK_IFLAG_SIGNED
    st = json.loads((logs / "link_stats.json").read_text())
    assert st["signing_goodsig"] >= 50 and st["rx_bad_signature"] == 0


def test_sigterm_writes_logs_and_exits_zero(tmp_path: Path) -> None:
    proc, port, logs = _plant(tmp_path, duration=50.0)
    res = run_client(f"udpout:127.0.0.1:{port}", HOVER, max_sets=100)
    assert res.answered == 100
    proc.send_signal(signal.SIGTERM)
    code, err = _finish(proc)
    assert code == 0, err
    # The signal may land just before or after the plant takes the 100th command.
    done = json.loads((logs / "run_meta.json").read_text())["ticks"]["done"]
    assert done in (99, 100)
    rows = (logs / "truth.csv").read_text().splitlines()
    assert done <= len(rows) - 1 <= done + 1      # + the tick sent but not yet answered


def test_realtime_failsafe_after_command_loss(tmp_path: Path) -> None:
    port = free_udp_port()
    logs = tmp_path / "rt"
    proc = start_plant(["--scenario", "paper-fault-free", "--realtime", "--speed", "2",
                        "--duration-s", "1.2", "--mavlink", f"udpin:127.0.0.1:{port}",
                        "--log-dir", str(logs), "--log-level", "WARNING",
                        "--command-loss-timeout-s", "0.05", "--failsafe-hold-s", "0.05",
                        "--failsafe-descend-s", "0.05"])
    res = run_client(f"udpout:127.0.0.1:{port}", HOVER, max_sets=40)
    code, err = _finish(proc)
    assert code == 0, err
    assert res.answered == 40
    lines = (logs / "truth.csv").read_text().splitlines()
    col = lines[0].split(",").index("cmd_source")
    src = [int(l.split(",")[col]) for l in lines[1:]]
    assert len(src) == 300
    assert src[0] in (0, 1) and {2, 3, 4} <= set(src)
    first_fs = src.index(2)
    assert src[first_fs:] == sorted(src[first_fs:])      # hold -> descend -> cut, in order
    assert "failsafe" in err


def test_help_runs() -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    for mod in ("plant_sim", "plant_sim.hover_client"):
        out = subprocess.run([sys.executable, "-m", mod, "--help"], capture_output=True,
                             text=True, cwd=REPO_ROOT, env=env, timeout=60, check=False)
        assert out.returncode == 0 and "usage" in out.stdout


def test_signed_set_resent_after_a_side_heartbeat_is_not_a_replay(tmp_path: Path) -> None:
    """A peer whose first packet from the plant is the 1 Hz HEARTBEAT sent while set 0 waits
    (it registered between two resends) can still answer set 0.

    The set is resent as the same signed bytes; were it signed on the HEARTBEAT's signing
    stream, that fresher HEARTBEAT would make every later copy a replay for the peer's
    window (MAVLink 2 keeps one per link id, system, component), and the plant would wait
    for an answer that cannot come.  The peer here checks signatures as the companion does
    (:func:`shared.mavlink_signing.configure_signing`) and reads nothing of the plant's but
    lone HEARTBEAT datagrams until one has come.
    """
    import socket

    from shared.mavlink_signing import configure_signing, write_signing_key

    key_file = tmp_path / "key"
    key = write_signing_key(key_file)
    proc, port, logs = _plant(tmp_path, "--signing-key", str(key_file), "--peer-timeout-s",
                              "20", duration=0.2)
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    configure_signing(mav, key)
    mav.robust_parsing = True            # a rejected packet is dropped, as the companion does
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(0.05)
    plant = ("127.0.0.1", port)
    heard_side_heartbeat = False
    answered = skipped = 0
    deadline = time.monotonic() + 60
    next_hb = 0.0
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            if time.monotonic() >= next_hb:
                sock.sendto(mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav), plant)
                next_hb = time.monotonic() + 0.2
            try:
                data = sock.recv(65535)
            except socket.timeout:
                continue
            lone_heartbeat = (data[0] == 0xFD and data[7:10] == b"\x00\x00\x00"
                              and len(data) == 12 + data[1] + 13)
            if not heard_side_heartbeat and not lone_heartbeat:
                skipped += 1
                continue
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT" and lone_heartbeat:
                    heard_side_heartbeat = True
                elif m.get_type() == "SYSTEM_TIME":
                    t_us = m.time_boot_ms * 1000
                    sock.sendto(mav.hil_actuator_controls_encode(
                        t_us, HOVER + [0.0] * 12, 0, 1).pack(mav), plant)
                    answered += 1
    finally:
        sock.close()
    code, err = _finish(proc)
    assert heard_side_heartbeat and skipped > 0      # set-0 copies came before it, unread
    assert code == 0 and answered == 50, err
    st = json.loads((logs / "link_stats.json").read_text())
    assert st["rx_commands_ok"] == 50 and st["tx_resent_sets"] > 0, st
