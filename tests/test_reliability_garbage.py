"""Garbage on both UDP ports while flying (real time): nothing stops, counters say why.

Plant (``--realtime``) <-> proxy <-> companion (``--realtime``).  While the vehicle flies
the paper-fault-free reference, the test

* injects into both sides: random bytes, truncated frames, frames with a bad CRC, frames
  with an unknown message id, and (to the plant, from the companion's address, i.e. the
  paired peer's) HIL_ACTUATOR_CONTROLS with NaN/negative motor values stamped with the
  latest set's time (so they are refused for their values, not their stamp) and with a
  stale stamp;
* rewrites the plant's datagrams on their way to the companion: duplicates, reordering,
  replays of old datagrams (time stamps going backwards), a NaN/inf field, an absurd gyro;

and checks: both processes keep running to the end of the scenario, every injected class
shows in the right counter (companion_summary.json ``rejected``, plant link_stats.json),
the companion's estimates stay finite, the plant never enters its failsafe, and the vehicle
ends near the reference.  Counts only, no timing.
"""

from __future__ import annotations

import math
import random
import struct
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc

from shared import mavlink_wire as wire
from _reliability import (UdpProxy, all_finite, read_csv, read_json, start_realtime_pair,
                          write_scenario)
from tools.bench import process_groups, stop_group
from shared.net import free_udp_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

DURATION_S = 10.0


def unknown_id_frame(sysid: int, compid: int, msgid: int = 0x0ABCDE) -> bytes:
    """A well-formed MAVLink 2 frame whose message id is not in the dialect."""
    payload = b"\x01\x02\x03\x04"
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 7, sysid, compid,
                      msgid & 0xFFFF, msgid >> 16)
    crc = x25crc(hdr[1:] + payload)
    crc.accumulate(bytes([0]))
    return hdr + payload + struct.pack("<H", crc.crc)


class Mutator:
    """Rewrites plant -> companion datagrams (duplicate, reorder, replay, bad fields)."""

    def __init__(self) -> None:
        self.rx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx.robust_parsing = True
        self.tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.held: bytes | None = None
        self.last_t_us = 0                  # stamp of the latest set seen (SYSTEM_TIME)
        self.old: list[bytes] = []
        self.counts = {"dup": 0, "reorder": 0, "replay": 0, "nan": 0, "inf": 0, "absurd": 0}

    def _rewrite(self, data: bytes, field: tuple[str, str, float]) -> bytes:
        mtype, name, value = field
        out = []
        for m in self.rx.parse_buffer(data) or []:
            if m.get_type() == mtype:
                vals = [getattr(m, f) for f in m.get_fieldnames()]
                vals[m.get_fieldnames().index(name)] = value
                m = getattr(self.tx, mtype.lower() + "_encode")(*vals)
            out.append(m.pack(self.tx))
            self.tx.seq = (self.tx.seq + 1) % 256
        return b"".join(out)

    def __call__(self, data: bytes, k: int) -> list[bytes]:
        frames = wire.scan(data)
        if frames and frames[-1][0] == mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME:
            self.last_t_us = int(frames[-1][3][1]) * 1000
        if k < 750:                 # let the loop settle first (3 s of flight)
            return [data]
        if k % 200 == 0:
            self.old.append(data)
        if self.held is not None:
            held, self.held = self.held, None
            self.counts["reorder"] += 1
            return [data, held]
        if k % 31 == 0:
            self.counts["dup"] += 1
            return [data, data]
        if k % 47 == 0:
            self.held = data
            return []
        if k % 53 == 0 and self.old:
            self.counts["replay"] += 1
            return [data, self.old[0]]
        if k % 59 == 0:
            self.counts["nan"] += 1
            return [self._rewrite(data, ("LOCAL_POSITION_NED", "x", math.nan))]
        if k % 61 == 0:
            self.counts["inf"] += 1
            return [self._rewrite(data, ("ATTITUDE", "roll", math.inf))]
        if k % 67 == 0:
            self.counts["absurd"] += 1
            return [self._rewrite(data, ("HIGHRES_IMU", "xgyro", 1.0e6))]
        return [data]


def garbage_loop(proxy: UdpProxy, stop: threading.Event, counts: dict[str, int],
                 mut: Mutator) -> None:
    """Inject garbage of every class into both sides, ~every 10 ms, until ``stop``."""
    rng = random.Random(7)
    pmav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)       # plant-looking
    cmav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)     # companion-looking
    while not stop.is_set():
        good_down = pmav.local_position_ned_encode(0, 1.0, 1.0, -1.0, 0, 0, 0).pack(pmav)
        good_up = cmav.hil_actuator_controls_encode(0, [0.4] * 16, 0, 0).pack(cmav)
        bad_crc_down = good_down[:-3] + bytes([good_down[-3] ^ 0xFF]) + good_down[-2:]
        bad_crc_up = good_up[:-1] + bytes([good_up[-1] ^ 0xFF])
        nan_cmd = cmav.hil_actuator_controls_encode(
            mut.last_t_us, [math.nan, -5.0, math.inf, 0.4] + [0.0] * 12, 0, 0).pack(cmav)
        items = [("random", bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 200))),
                  bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 200)))),
                 ("truncated", good_down[: len(good_down) // 2], good_up[: len(good_up) // 2]),
                 ("bad_crc", bad_crc_down, bad_crc_up),
                 ("unknown", unknown_id_frame(1, 1), unknown_id_frame(1, 191))]
        for name, down, up in items:
            if proxy.inject_down(down):
                counts[name] = counts.get(name, 0) + 1
            proxy.inject_up(up)
        proxy.inject_up(nan_cmd)
        counts["nan_cmd"] = counts.get("nan_cmd", 0) + 1
        if mut.last_t_us > 1_000_000:     # a good command for a set 1 s old: stale
            proxy.inject_up(cmav.hil_actuator_controls_encode(
                mut.last_t_us - 1_000_000, [0.4] * 16, 0, 0).pack(cmav))
            counts["stale_cmd"] = counts.get("stale_cmd", 0) + 1
        stop.wait(0.01)


def test_garbage_both_ports_while_flying(tmp_path: Path, paper_gains_path: Path) -> None:
    scn = write_scenario(tmp_path / "scn.toml", DURATION_S)
    port = free_udp_port()
    mut = Mutator()
    proxy = UdpProxy(port, mutate_down=mut).start()
    stop = threading.Event()
    injected: dict[str, int] = {}
    with process_groups() as procs:
        plant, comp = start_realtime_pair(procs, scn, port, proxy.listen_port,
                                          paper_gains_path, tmp_path)
        # Inject once the vehicle flies (the companion's first datagram reached the proxy).
        t_end = time.monotonic() + 60
        while proxy.companion_addr is None and time.monotonic() < t_end:
            time.sleep(0.05)
        assert proxy.companion_addr is not None, (tmp_path / "comp.log").read_text()[-2000:]
        while proxy.stats.down_fwd < 750 and plant.poll() is None:
            time.sleep(0.05)
        th = threading.Thread(target=garbage_loop, args=(proxy, stop, injected, mut), daemon=True)
        th.start()
        try:
            plant.wait(timeout=DURATION_S * 4 + 60)   # bounded: the scenario ends by itself
        finally:
            stop.set()
            th.join(timeout=5)
        alive_at_end = comp.poll() is None
        stop_group(comp)
        proxy.close()
    plant_log = (tmp_path / "plant.log").read_text()
    assert plant.returncode == 0, plant_log[-3000:]
    assert alive_at_end, (tmp_path / "comp.log").read_text()[-3000:]
    assert comp.returncode == 0

    stats = read_json(tmp_path / "plant" / "link_stats.json")
    summary = read_json(tmp_path / "comp" / "companion_summary.json")
    rej = summary["rejected"]
    # Companion: every injected class is counted under its reason.
    assert injected["random"] > 50 and injected["unknown"] > 50
    assert rej["bad_crc"] > 0, rej
    assert rej["parse_error"] > 0, rej          # random bytes, truncated frames
    assert rej["unknown_message"] >= injected["unknown"] // 2, rej
    assert rej["duplicate"] > 0, rej
    assert rej["backwards"] + rej["stale"] > 0, rej
    # (a rewritten datagram can also lose on its stamp, e.g. right after a replay: 80 %)
    assert mut.counts["nan"] > 0 and mut.counts["inf"] > 0 and mut.counts["absurd"] > 0
    assert rej["non_finite"] >= 0.8 * (mut.counts["nan"] + mut.counts["inf"]), rej
    assert rej["out_of_range"] >= 0.8 * mut.counts["absurd"], rej
    detail = summary["rejected_detail"]
    assert any(k.startswith("LOCAL_POSITION_NED.x:non_finite") for k in detail), detail
    assert any(k.startswith("HIGHRES_IMU.xgyro:out_of_range") for k in detail), detail
    # Plant: garbage and bad commands counted, never fatal.
    assert stats["rx_bad_data"] > 0 and stats["rx_unknown_id"] > 0, stats
    assert stats["rx_commands_invalid"] >= injected["nan_cmd"] // 2, stats
    assert stats["rejected"]["invalid_values"] == stats["rx_commands_invalid"]
    assert stats["rejected"]["stale_time"] >= injected["stale_cmd"] // 2, stats
    assert stats["rejected"]["not_paired"] == 0 and stats["pairings"] == 1, stats
    print("garbage (real time): plant rejected", stats["rejected"])
    # The flight went on: the scenario ran to its end on the companion's commands.
    assert stats["ticks_done"] == int(DURATION_S * 250)
    assert stats["failsafe_ticks"] == 0, stats
    assert summary["steps"] > 0.9 * stats["ticks_done"]
    rows = read_csv(tmp_path / "comp" / "companion.csv")
    assert all_finite(rows, "xhat_") and all_finite(rows, "xnom_")
    truth = read_csv(tmp_path / "plant" / "truth.csv")
    last = truth[-1]
    for axis, ref in (("x", 1.0), ("y", 1.0), ("z", 1.0)):
        assert abs(float(last[f"true_{axis}_m"]) - ref) < 0.5, (axis, last[f"true_{axis}_m"])
