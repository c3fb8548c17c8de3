"""Floods do not stall lockstep (issue 13, row 5): real processes and sockets.

The same scenario (a z bias isolated mid-run) is flown twice in lockstep: alone, and with
100,000 mixed garbage datagrams sent in bursts of 256 to *each* UDP port (the plant's udpin
port and the companion's udpout socket) while the run goes on.  Before issue 13 every
flooded run stalled: the default receive buffer (166-256 datagrams) overflowed and the
kernel dropped the genuine set or command, the plant timed out (exit 3).  Now the sockets
ask for 8 MiB, the paired peer's datagrams are handled first, datagrams from anyone but the
peer (plant side) / the plant (companion side) are refused, and a set not answered within
the re-send timeout is sent again (the companion answers a repeated set with its command
again).  The flooded run must complete with the same diagnoses and the same trajectory,
tick for tick; the counters say what was refused and why.
"""

from __future__ import annotations

import os
import random
import socket
import struct
import threading
import time
from pathlib import Path

import pytest
from _reliability import UdpProxy, write_scenario
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc
from test_reliability_pairing import (companion_to_the_end, finished_run, same_truth,
                                      start_companion, start_plant, wait_log)

from shared import mavlink_wire as wire
from shared.net import free_udp_port
from tools.bench import process_groups

pytestmark = [pytest.mark.integration, pytest.mark.timeout(400)]

DURATION_S = 10.0
FLOOD = 100_000          # datagrams to each port
BURST = 256


def _unknown_id_frame(rng: random.Random) -> bytes:
    payload = bytes(rng.getrandbits(8) for _ in range(8))
    msgid = 0x0ABCDE
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 7, 1, 191, msgid & 0xFFFF,
                      msgid >> 16)
    crc = x25crc(hdr[1:] + payload)
    crc.accumulate(bytes([0]))
    return hdr + payload + struct.pack("<H", crc.crc)


def garbage(rng: random.Random, to_plant: bool, n: int = 64) -> list[bytes]:
    """``n`` datagrams of every kind: random bytes, cut and bad-CRC frames, unknown ids,
    well-formed but foreign commands (to the plant) or sensor messages stamped 9 s ahead
    (to the companion: the old spoofing gap), HEARTBEATs."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191 if to_plant else 1)
    out = []
    for i in range(n):
        kind = i % 7
        if to_plant:
            good = wire.FRAME_HIL_ACTUATOR_CONTROLS.pack(
                i % 256, 1, 191, (rng.randrange(0, 2500) * 4000,
                                  tuple(rng.random() for _ in range(4)) + (0.0,) * 12, 0, 1))
        else:
            good = mav.local_position_ned_encode(9_000 + rng.randrange(1000), 5.0, 5.0, -5.0,
                                                 0, 0, 0).pack(mav)
        if kind == 0:
            out.append(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))))
        elif kind == 1:
            out.append(good[: rng.randrange(1, len(good))])
        elif kind == 2:
            b = bytearray(good)
            b[rng.randrange(10, len(b))] ^= 0x5A
            out.append(bytes(b))
        elif kind == 3:
            out.append(_unknown_id_frame(rng))
        elif kind == 4:
            out.append(mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav))
        elif kind == 5 and not to_plant:
            out.append(mav.system_time_encode(0, 9_500 + rng.randrange(100)).pack(mav))
        else:
            out.append(good)
    return out


def flood(addr: tuple[str, int], to_plant: bool, done: dict[str, float],
          sent: dict[str, int], key: str) -> None:
    """:data:`FLOOD` datagrams to ``addr`` in bursts of :data:`BURST`, from one socket."""
    rng = random.Random(5 if to_plant else 6)
    pool = garbage(rng, to_plant)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    n = 0
    try:
        while n < FLOOD:
            for _ in range(min(BURST, FLOOD - n)):
                try:
                    sock.sendto(pool[n % len(pool)], addr)
                except OSError:
                    pass
                n += 1
            time.sleep(0.002)
    finally:
        sock.close()
        sent[key] = n
        done[key] = time.monotonic()


def udp_ports(pid: int) -> list[int]:
    """Local ports of the IPv4 UDP sockets process ``pid`` holds (/proc: its fds' socket
    inodes looked up in /proc/net/udp)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    ports = []
    with open("/proc/net/udp") as f:
        next(f)
        for line in f:
            cols = line.split()
            if cols[9] in inodes:
                ports.append(int(cols[1].split(":")[1], 16))
    return ports


def companion_port(pid: int, plant_port: int, timeout_s: float = 30.0) -> int:
    """The companion's UDP socket (its udpout source port)."""
    t_end = time.monotonic() + timeout_s
    ports: list[int] = []
    while time.monotonic() < t_end:
        ports = [p for p in udp_ports(pid) if p != plant_port]
        if len(ports) == 1:
            return ports[0]
        time.sleep(0.1)
    raise AssertionError(f"companion UDP sockets: {ports}")


def _fly(tmp: Path, gains: Path, scn: Path, with_flood: bool) -> dict:
    port = free_udp_port()
    done: dict[str, float] = {}
    sent: dict[str, int] = {}
    with process_groups() as procs:
        plant = start_plant(scn, port, tmp, "--lockstep")
        procs.append(plant)
        comp = start_companion(gains, scn, port, tmp, "--exit-after-silence-s", "3")
        procs.append(comp)
        threads = []
        if with_flood:
            wait_log(tmp / "plant.log", "paired with", plant)
            cport = companion_port(comp.pid, port)
            for key, addr, to_plant in (("plant", ("127.0.0.1", port), True),
                                        ("companion", ("127.0.0.1", cport), False)):
                th = threading.Thread(target=flood, args=(addr, to_plant, done, sent, key),
                                      daemon=True)
                th.start()
                threads.append(th)
        plant.wait(timeout=300)
        plant_end = time.monotonic()
        for th in threads:
            th.join(timeout=120)
        comp.wait(timeout=60)
    stats, summary = finished_run(tmp, plant)
    return {"stats": stats, "summary": summary, "done": done, "sent": sent,
            "plant_end": plant_end}


def test_flood_both_ports_lockstep_same_diagnoses(tmp_path: Path,
                                                  paper_gains_path: Path) -> None:
    scn = write_scenario(tmp_path / "scn.toml", DURATION_S,
                         {"sensor": "z", "kind": "bias", "start_s": 4.0, "magnitude": 0.5})
    n = int(DURATION_S * 250)
    clean = _fly(tmp_path / "clean", paper_gains_path, scn, with_flood=False)
    hit = _fly(tmp_path / "flood", paper_gains_path, scn, with_flood=True)
    st, summ = hit["stats"], hit["summary"]
    print("row 5 flood: plant rejected", st["rejected"], "not-peer datagrams",
          st["rx_datagrams_not_peer"], "resent sets", st["tx_resent_sets"], "rcvbuf",
          st["rcvbuf_bytes"], "loop s", st["loop_time_s"], "| companion rx_not_from_plant",
          summ["mavlink"]["signing_counters"]["rx_not_from_plant"], "resent commands",
          summ["mavlink"]["sent"]["HIL_ACTUATOR_CONTROLS_resent"], "rejected",
          summ["rejected_total"], "| clean loop s", clean["stats"]["loop_time_s"])
    # The whole flood went out while the run was on.
    assert hit["sent"] == {"plant": FLOOD, "companion": FLOOD}, hit["sent"]
    assert max(hit["done"].values()) < hit["plant_end"], "the run ended before the flood"
    for r in (clean, hit):
        assert r["stats"]["ticks_done"] == r["stats"]["rx_commands_ok"] == n
        assert r["stats"]["pairings"] == 1
    def diag(r: dict) -> list:
        return [(d["t_sim_s"], d["state"], d["sensor"]) for d in r["summary"]["diagnoses"]]
    assert diag(hit) == diag(clean) and ("isolated" in [d[1] for d in diag(clean)]), diag(hit)
    assert same_truth(tmp_path / "clean", tmp_path / "flood")
    # What was refused, and why (most of the flood: the kernel may still drop some).
    rej = st["rejected"]
    assert rej["not_paired"] > 0 and rej["malformed"] > 0 and rej["unknown_id"] > 0, rej
    assert st["rx_datagrams_not_peer"] > FLOOD // 2, st
    assert summ["mavlink"]["signing_counters"]["rx_not_from_plant"] > FLOOD // 2
    assert st["rcvbuf_bytes"] >= 4 * 1024 * 1024


def test_lost_sets_and_commands_are_sent_again_lockstep(tmp_path: Path,
                                                        paper_gains_path: Path) -> None:
    """A seeded proxy drops 2 % of the datagrams each way: every lost set is sent again
    after the re-send timeout, every lost command is sent again by the companion when the
    set comes again; the run completes with the trajectory of a lossless run, tick for
    tick (before issue 13: the first loss ended the run on the 5 s command timeout)."""
    duration = 4.0
    n = int(duration * 250)
    scn = write_scenario(tmp_path / "scn.toml", duration)
    runs = {}
    for name, drop in (("clean", 0.0), ("lossy", 0.02)):
        port = free_udp_port()
        out = tmp_path / name
        proxy = UdpProxy(port, drop=drop, seed=4).start()
        try:
            with process_groups() as procs:
                plant = start_plant(scn, port, out, "--lockstep")
                procs.append(plant)
                companion_to_the_end(paper_gains_path, scn, proxy.listen_port, out, plant,
                                     procs, silence_s=3, plant_timeout_s=300)
        finally:
            proxy.close()
        runs[name] = (*finished_run(out, plant), proxy.stats)
    st, summ, ps = runs["lossy"]
    print("lossy lockstep: proxy dropped", ps.down_drop, "sets /", ps.up_drop,
          "to the plant; plant re-sent", st["tx_resent_sets"], "sets, companion re-sent",
          summ["mavlink"]["sent"]["HIL_ACTUATOR_CONTROLS_resent"], "commands; rejected",
          st["rejected"])
    assert ps.down_drop > 0 and ps.up_drop > 0
    assert st["ticks_done"] == st["rx_commands_ok"] == n
    assert st["tx_resent_sets"] >= ps.down_drop
    assert summ["mavlink"]["sent"]["HIL_ACTUATOR_CONTROLS_resent"] > 0
    assert same_truth(tmp_path / "clean", tmp_path / "lossy")
