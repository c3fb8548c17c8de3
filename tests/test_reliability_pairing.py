"""Only the companion flies the vehicle (issue 13, rows 3 and 4): pairing, real processes.

The plant pairs with the first peer whose HIL_ACTUATOR_CONTROLS answers a set it sent (or
the one ``--peer`` names), not with the first HEARTBEAT; set 0 is sent again until
answered; commands from anyone else are counted ``rx_commands_not_paired`` and never
applied; a ground station (HEARTBEAT MAV_TYPE_GCS) or any other client gets the
ground-station stream (HEARTBEAT, every ``gcs_every``-th set, STATUSTEXT, the companion's
forwarded packets) and never the pairing.

* row 3: a GCS and a stale peer (HEARTBEAT, never answers) on the plant's port before the
  companion starts: the run completes on the companion's commands, every tick;
* row 4, lockstep: a third process answering the sets it sees with motors 0 (right stamps,
  unsigned and wrongly signed; signing off) changes nothing: the trajectory is the same,
  tick for tick, as without it;
* row 4, real time: random well-formed HIL_ACTUATOR_CONTROLS from a third process plus the
  right-stamped ones: none is applied, no failsafe, the vehicle ends at the reference;
* ``--peer HOST:PORT``: a faster competitor never pairs.

:class:`Station` is a MAVLink party on its own socket (GCS, stale peer, attacker), used by
the flood and GCS tests too.
"""

from __future__ import annotations

import random
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from _reliability import all_finite, read_csv, read_json, write_scenario
from pymavlink.dialects.v20 import common as mavlink2

from shared import mavlink_wire as wire
from shared.net import free_udp_port
from tools.bench import companion_command, plant_command, process_groups, start_group

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

HERE = Path(__file__).resolve().parent
HOVER = (0.4291875,) * 4     # paper airframe: m g / 4 / thrust_max
TICK_US = 4000


class Station:
    """A MAVLink party on its own UDP socket towards the plant's port, in a thread.

    Sends HEARTBEAT (``mav_type``, system ``sysid``, component ``compid``) at 1 Hz and
    records what it receives: message counts by type and source, SYSTEM_TIME stamps,
    STATUSTEXTs.  ``answer``: motor commands to answer every SYSTEM_TIME marker with
    (HIL_ACTUATOR_CONTROLS, the marker's time), or None.  ``heartbeats`` False: a silent
    listener (e.g. on the plant's ``--gcs`` output port, ``bind_port``).
    """

    def __init__(self, plant_port: int, mav_type: int, sysid: int = 255, compid: int = 190,
                 answer: tuple[float, ...] | None = None, bind_port: int = 0,
                 heartbeats: bool = True) -> None:
        self.plant = ("127.0.0.1", plant_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", bind_port))
        self.port = int(self.sock.getsockname()[1])
        self.tx = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx.robust_parsing = True
        self.mav_type, self.answer, self.heartbeats = mav_type, answer, heartbeats
        self.counts: dict[tuple[str, int, int], int] = {}
        self.marker_ms: list[int] = []
        self.statustext: list[tuple[int, int, str]] = []
        self.answered = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> Station:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.sock.close()

    def count(self, mtype: str, src: tuple[int, int] | None = None) -> int:
        return sum(n for (t, s, c), n in self.counts.items()
                   if t == mtype and (src is None or (s, c) == src))

    def _send(self, msg: object) -> None:
        try:
            self.sock.sendto(msg.pack(self.tx), self.plant)
        except OSError:
            pass

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb and self.heartbeats:
                next_hb = now + 1.0
                self._send(self.tx.heartbeat_encode(self.mav_type, 8, 0, 0, 4))
            r, _, _ = select.select([self.sock], [], [], 0.05)
            if not r:
                continue
            try:
                data = self.sock.recv(65535)
            except OSError:
                continue
            for m in self.rx.parse_buffer(data) or []:
                t = m.get_type()
                if t == "BAD_DATA":
                    continue
                key = (t, m.get_srcSystem(), m.get_srcComponent())
                self.counts[key] = self.counts.get(key, 0) + 1
                if t == "STATUSTEXT":
                    text = m.text if isinstance(m.text, str) else m.text.decode()
                    self.statustext.append((m.get_srcSystem(), m.get_srcComponent(), text))
                elif t == "SYSTEM_TIME":
                    self.marker_ms.append(int(m.time_boot_ms))
                    if self.answer is not None:
                        self._send(self.tx.hil_actuator_controls_encode(
                            int(m.time_boot_ms) * 1000, list(self.answer) + [0.0] * 12, 0, 1))
                        self.answered += 1


def wait_log(path: Path, text: str, proc: subprocess.Popen, timeout_s: float = 120.0,
             count: int = 1) -> None:
    """Wait until ``text`` is in ``path`` ``count`` times (the process must stay up)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if path.exists() and path.read_text().count(text) >= count:
            return
        assert proc.poll() is None, path.read_text()[-3000:]
        time.sleep(0.05)
    raise AssertionError(f"{text!r} not in {path} within {timeout_s} s:\n"
                         + path.read_text()[-3000:])


def start_plant(scn: Path, port: int, out: Path, *args: str) -> subprocess.Popen:
    return start_group(plant_command(str(scn), port, "--log-dir", str(out / "plant"),
                                     "--peer-timeout-s", "120", "--log-level", "INFO", *args),
                       out / "plant.log")


def start_companion(gains: Path, scn: Path, port: int, out: Path, *args: str
                    ) -> subprocess.Popen:
    return start_group(companion_command(gains, str(scn), port, "--no-zenoh",
                                         "--max-duration-s", "200", "--log-dir",
                                         str(out / "comp"), "--log-level", "warning", *args),
                       out / "comp.log")


def companion_to_the_end(gains: Path, scn: Path, port: int, out: Path,
                         plant: subprocess.Popen, procs: list, silence_s: float = 2.0,
                         plant_timeout_s: float = 240.0) -> subprocess.Popen:
    """Start the companion (it exits ``silence_s`` after the last set), wait for the plant's
    run to end and for the companion to exit; returns the companion's process."""
    comp = start_companion(gains, scn, port, out, "--exit-after-silence-s", str(silence_s))
    procs.append(comp)
    plant.wait(timeout=plant_timeout_s)
    comp.wait(timeout=60)
    return comp


def finished_run(out: Path, plant: subprocess.Popen) -> tuple[dict, dict]:
    """The plant's ``link_stats.json`` and the companion's summary of a run in ``out`` whose
    plant exited 0 (else the assertion shows the plant's log)."""
    assert plant.returncode == 0, (out / "plant.log").read_text()[-3000:]
    return (read_json(out / "plant" / "link_stats.json"),
            read_json(out / "comp" / "companion_summary.json"))


def same_truth(a: Path, b: Path) -> bool:
    ra, rb = read_csv(a / "plant" / "truth.csv"), read_csv(b / "plant" / "truth.csv")
    cols = [c for c in ra[0] if c.startswith(("true_", "cmd_"))]
    return len(ra) == len(rb) and all(x[c] == y[c] for x, y in zip(ra, rb) for c in cols)


# =========================================================================== row 3
def test_gcs_and_stale_peer_before_companion_lockstep(tmp_path: Path,
                                                      paper_gains_path: Path) -> None:
    duration = 4.0
    n = int(duration * 250)
    scn = write_scenario(tmp_path / "scn.toml", duration)
    port = free_udp_port()
    with process_groups() as procs:
        plant = start_plant(scn, port, tmp_path, "--lockstep")
        procs.append(plant)
        wait_log(tmp_path / "plant.log", "lockstep: set 0", plant)
        gcs = Station(port, mavlink2.MAV_TYPE_GCS).start()
        stale = Station(port, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, sysid=1, compid=192).start()
        try:
            wait_log(tmp_path / "plant.log", "client 127.0.0.1:", plant, count=2)
            time.sleep(1.0)              # set 0 goes to the stale peer, again and again
            assert plant.poll() is None
            companion_to_the_end(paper_gains_path, scn, port, tmp_path, plant, procs)
        finally:
            gcs.close()
            stale.close()
    st, summary = finished_run(tmp_path, plant)
    print("row 3 plant", {k: st[k] for k in ("ticks_done", "rx_commands_ok", "tx_resent_sets",
                                              "pairings", "paired_peer", "rejected")})
    assert st["ticks_done"] == st["rx_commands_ok"] == summary["steps"] == n, st
    assert st["pairings"] == 1
    assert st["paired_peer"] not in (f"127.0.0.1:{gcs.port}", f"127.0.0.1:{stale.port}")
    assert st["tx_resent_sets"] >= 5, st        # set 0 again while nobody answered
    # The stale peer got set 0 several times, then the ground-station rate; the GCS
    # never got a set before the pairing, then the ground-station rate (50 Hz: 1 in 5).
    assert stale.marker_ms.count(0) >= 5, stale.marker_ms[:20]
    for s in (gcs, stale):
        later = [t for t in s.marker_ms if t > 0]
        assert n // 5 - 2 <= len(later) <= n // 5 + n // 250 + 2, (len(later), s.counts)
        assert s.count("HEARTBEAT", (1, 1)) >= 2
        assert ("STATUSTEXT", 1, 1) in s.counts           # "run complete"
    assert gcs.marker_ms.count(0) <= 1


# =========================================================================== row 4
def _fly_lockstep(tmp: Path, gains: Path, scn: Path, attack: bool) -> Path:
    port = free_udp_port()
    with process_groups() as procs:
        plant = start_plant(scn, port, tmp, "--lockstep")
        procs.append(plant)
        comp = start_companion(gains, scn, port, tmp, "--exit-after-silence-s", "2")
        procs.append(comp)
        if attack:
            wait_log(tmp / "plant.log", "paired with", plant)
            procs.append(subprocess.Popen(
                [sys.executable, str(HERE / "_reliability.py"), "attack", "--port", str(port),
                 "--seconds", "200"], stdout=subprocess.DEVNULL, start_new_session=True))
        plant.wait(timeout=240)
        comp.wait(timeout=60)
    assert plant.returncode == 0, (tmp / "plant.log").read_text()[-3000:]
    return tmp


def test_third_party_commands_change_nothing_lockstep(tmp_path: Path,
                                                      paper_gains_path: Path) -> None:
    duration = 6.0
    n = int(duration * 250)
    scn = write_scenario(tmp_path / "scn.toml", duration)
    clean = _fly_lockstep(tmp_path / "clean", paper_gains_path, scn, attack=False)
    hit = _fly_lockstep(tmp_path / "attacked", paper_gains_path, scn, attack=True)
    a = read_json(clean / "plant" / "link_stats.json")
    b = read_json(hit / "plant" / "link_stats.json")
    print("row 4 lockstep, attacked:", b["rejected"], "ok", b["rx_commands_ok"])
    assert a["ticks_done"] == b["ticks_done"] == a["rx_commands_ok"] == b["rx_commands_ok"] == n
    assert a["rejected"]["not_paired"] == 0
    # The attacker (up from some time after the pairing) answers every set it gets (1 in 5,
    # the ground-station rate) twice (unsigned and wrongly signed): all refused.
    assert b["rejected"]["not_paired"] > 20, b["rejected"]
    assert b["pairings"] == 1
    assert same_truth(clean, hit)


def _blast(port: int, stop: threading.Event, sent: list[int], seed: int = 3) -> None:
    """Well-formed HIL_ACTUATOR_CONTROLS with random stamps and motor values, ~2 kHz."""
    rng = random.Random(seed)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    seq = 0
    try:
        while not stop.is_set():
            for _ in range(20):
                t_us = rng.randrange(0, 20_000_000 // TICK_US) * TICK_US
                motors = tuple(rng.random() for _ in range(4)) + (0.0,) * 12
                buf = wire.FRAME_HIL_ACTUATOR_CONTROLS.pack(seq, 1, 191, (t_us, motors, 0, 0))
                seq = (seq + 1) % 256
                sock.sendto(buf, ("127.0.0.1", port))
                sent[0] += 1
            stop.wait(0.01)
    finally:
        sock.close()


def test_random_commands_from_third_process_realtime(tmp_path: Path,
                                                     paper_gains_path: Path) -> None:
    duration = 8.0
    scn = write_scenario(tmp_path / "scn.toml", duration)
    port = free_udp_port()
    sent = [0]
    stop = threading.Event()
    with process_groups() as procs:
        plant = start_plant(scn, port, tmp_path, "--realtime")
        procs.append(plant)
        comp = start_companion(paper_gains_path, scn, port, tmp_path, "--realtime")
        procs.append(comp)
        wait_log(tmp_path / "plant.log", "paired with", plant)
        procs.append(subprocess.Popen(
            [sys.executable, str(HERE / "_reliability.py"), "attack", "--port", str(port),
             "--seconds", "200"], stdout=subprocess.DEVNULL, start_new_session=True))
        th = threading.Thread(target=_blast, args=(port, stop, sent), daemon=True)
        th.start()
        try:
            plant.wait(timeout=duration * 4 + 60)
        finally:
            stop.set()
            th.join(timeout=5)
    st, summary = finished_run(tmp_path, plant)
    print("row 4 real time:", st["rejected"], "ok", st["rx_commands_ok"], "ticks",
          st["ticks_done"], "blasted", sent[0], "companion sent",
          summary["mavlink"]["sent"]["HIL_ACTUATOR_CONTROLS"])
    assert sent[0] > 1000
    assert st["ticks_done"] == int(duration * 250)
    # Only the companion's commands are applied: at most one per set, and every one the
    # plant took is one the companion sent.
    assert st["rx_commands_ok"] <= min(st["ticks_done"],
                                       summary["mavlink"]["sent"]["HIL_ACTUATOR_CONTROLS"])
    assert st["rx_commands_ok"] > 0.9 * summary["steps"]
    assert st["rejected"]["not_paired"] >= 0.95 * sent[0], st["rejected"]
    assert st["pairings"] == 1 and st["failsafe_ticks"] == 0, st
    rows = read_csv(tmp_path / "comp" / "companion.csv")
    assert all_finite(rows, "xhat_")
    last = read_csv(tmp_path / "plant" / "truth.csv")[-1]
    for axis in ("x", "y", "z"):
        assert abs(float(last[f"true_{axis}_m"]) - 1.0) < 0.5, (axis, last)


def test_pinned_peer_wins_over_a_faster_candidate(tmp_path: Path) -> None:
    pinned_port = free_udp_port()
    port = free_udp_port()
    scn = write_scenario(tmp_path / "scn.toml", 1.0)
    with process_groups() as procs:
        plant = start_plant(scn, port, tmp_path, "--lockstep", "--peer",
                            f"127.0.0.1:{pinned_port}")
        procs.append(plant)
        wait_log(tmp_path / "plant.log", "lockstep: set 0", plant)
        fast = Station(port, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, 1, 191, answer=HOVER).start()
        try:
            time.sleep(1.0)              # the competitor asks first, answers nothing useful
            pinned = Station(port, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, 1, 191, answer=HOVER,
                             bind_port=pinned_port).start()
            try:
                plant.wait(timeout=120)
            finally:
                pinned.close()
        finally:
            fast.close()
    assert plant.returncode == 0, (tmp_path / "plant.log").read_text()[-3000:]
    st = read_json(tmp_path / "plant" / "link_stats.json")
    print("pinned peer:", st["rejected"], st["paired_peer"])
    assert st["paired_peer"] == f"127.0.0.1:{pinned_port}"
    assert st["rx_commands_ok"] == st["ticks_done"] == 250
    # (the competitor gets the ground-station stream once the pinned peer is paired)
    assert 0 < st["rejected"]["not_paired"] <= fast.answered, fast.answered
