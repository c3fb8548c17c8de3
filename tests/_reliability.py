"""Helpers of the reliability tests: a lossy/mutating UDP proxy, scenario files, run folders.

Also two small programs run as *separate processes* by the tests::

    python tests/_reliability.py attack --port P --seconds S [--key-file K]
        # a third MAVLink party: sends the plant's udpin port HIL_ACTUATOR_CONTROLS (motors
        # 0) for every tick stamp in turn, and for every sensor set it sees, unsigned and
        # signed with a wrong key
    python tests/_reliability.py subscribe --listen EP
        # a Zenoh peer printing one line per sample received (quadfdi/**)
"""

from __future__ import annotations

import argparse
import csv
import heapq
import json
import math
import os
import random
import select
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


# =========================================================================== UDP proxy
@dataclass
class ProxyStats:
    """Datagrams per direction: forwarded, dropped, injected, mutated."""

    up_fwd: int = 0         # companion -> plant
    up_drop: int = 0
    down_fwd: int = 0       # plant -> companion
    down_drop: int = 0
    injected_down: int = 0
    injected_up: int = 0
    mutated: int = 0


class UdpProxy:
    """Companion <-> proxy <-> plant, with loss, delay and a mutation hook (one thread).

    The companion sends to ``listen_port`` (``udpout:127.0.0.1:listen_port``); datagrams
    go on to the plant's ``udpin`` port from a second socket, and the plant's answers come
    back to the companion's last address.  ``drop`` is the loss probability per datagram and
    direction (``drop_up``, if given, for companion -> plant), ``delay_s`` + uniform ``jitter_s`` the added one-way delay (reordering can
    follow from the jitter), ``mutate_down(data, k) -> list[bytes]`` may rewrite, drop,
    duplicate or hold back plant -> companion datagrams.
    """

    def __init__(self, plant_port: int, drop: float = 0.0, delay_s: float = 0.0,
                 jitter_s: float = 0.0, seed: int = 1, drop_up: float | None = None,
                 mutate_down: Callable[[bytes, int], list[bytes]] | None = None) -> None:
        self.plant_addr = ("127.0.0.1", plant_port)
        self.down = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # faces the companion
        self.down.bind(("127.0.0.1", 0))
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)     # faces the plant
        self.up.bind(("127.0.0.1", 0))
        self.listen_port = int(self.down.getsockname()[1])
        self.companion_addr: tuple[str, int] | None = None
        self.drop, self.delay_s, self.jitter_s = drop, delay_s, jitter_s
        self.drop_up = drop if drop_up is None else drop_up
        self.rng = random.Random(seed)
        self.mutate_down = mutate_down
        self.stats = ProxyStats()
        self._heap: list[tuple[float, int, int, bytes]] = []   # (due, seq, direction, data)
        self._seq = 0
        self._k_down = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="udp-proxy", daemon=True)

    def start(self) -> "UdpProxy":
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.down.close()
        self.up.close()

    # -------------------------------------------------------------- injection
    def inject_down(self, data: bytes) -> bool:
        """Send ``data`` to the companion from the proxy's socket (False: address unknown)."""
        if self.companion_addr is None:
            return False
        with self._lock:
            self.down.sendto(data, self.companion_addr)
            self.stats.injected_down += 1
        return True

    def inject_up(self, data: bytes) -> None:
        """Send ``data`` to the plant from the proxy's upstream socket."""
        with self._lock:
            self.up.sendto(data, self.plant_addr)
            self.stats.injected_up += 1

    # -------------------------------------------------------------- loop
    def _schedule(self, direction: int, data: bytes) -> None:
        delay = self.delay_s + (self.rng.uniform(0.0, self.jitter_s) if self.jitter_s else 0.0)
        if delay <= 0.0:
            self._send(direction, data)
            return
        self._seq += 1
        heapq.heappush(self._heap, (time.monotonic() + delay, self._seq, direction, data))

    def _send(self, direction: int, data: bytes) -> None:
        with self._lock:
            try:
                if direction == 0:
                    self.up.sendto(data, self.plant_addr)
                    self.stats.up_fwd += 1
                elif self.companion_addr is not None:
                    self.down.sendto(data, self.companion_addr)
                    self.stats.down_fwd += 1
            except OSError:
                pass

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic()
            while self._heap and self._heap[0][0] <= now:
                _, _, d, data = heapq.heappop(self._heap)
                self._send(d, data)
            timeout = 0.05 if not self._heap else max(0.0, min(0.05, self._heap[0][0] - now))
            try:
                ready, _, _ = select.select([self.down, self.up], [], [], timeout)
            except (OSError, ValueError):
                return
            for s in ready:
                try:
                    data, addr = s.recvfrom(65535)
                except OSError:
                    continue
                if s is self.down:            # from the companion
                    self.companion_addr = addr
                    if self.drop_up and self.rng.random() < self.drop_up:
                        self.stats.up_drop += 1
                        continue
                    self._schedule(0, data)
                else:                         # from the plant
                    if self.drop and self.rng.random() < self.drop:
                        self.stats.down_drop += 1
                        continue
                    self._k_down += 1
                    out = [data]
                    if self.mutate_down is not None:
                        out = self.mutate_down(data, self._k_down)
                        if out != [data]:
                            self.stats.mutated += 1
                    for d in out:
                        self._schedule(1, d)


# =========================================================================== scenarios, logs
def write_scenario(path: Path, duration_s: float, fault: dict[str, Any] | None = None,
                   seed: int = 1, base: str = "paper-fault-free") -> Path:
    """A scenario file: ``base`` with one fault table appended (``fault`` keys of [[fault]])."""
    from shared.scenario import parse_scenario, scenario_path

    text = _drop_late_references(scenario_path(base).read_text(), duration_s)
    text = text.replace("duration_s = 50.0", f"duration_s = {float(duration_s)!r}", 1)
    text = text.replace("seed = 1\n", f"seed = {int(seed)}\n", 1)
    if fault:
        text += "\n[[fault]]\n" + "".join(
            f"{k} = {json.dumps(v)}\n" for k, v in fault.items())
    path.write_text(text)
    parse_scenario(text, source=str(path))   # fail here, not in a subprocess
    return path


def _drop_late_references(text: str, duration_s: float) -> str:
    """Remove the ``[[reference]]`` tables at or after ``duration_s`` (the loader rejects them)."""
    import re

    blocks = re.split(r"(?m)^(?=\[)", text)
    keep = []
    for b in blocks:
        if b.startswith("[[reference]]"):
            m = re.search(r"(?m)^t_s\s*=\s*([0-9.]+)", b)
            if m and float(m.group(1)) >= duration_s:
                continue
        keep.append(b)
    return "".join(keep)


#: Wall seconds without input before the real-time failsafe / link-lost alarm of
#: :func:`start_realtime_pair` (why not the 0.5 s defaults: there).
REALTIME_STALL_S = 2.0


def start_realtime_pair(procs: list, scn: Path, plant_port: int, companion_port: int,
                        gains: Path, tmp_path: Path) -> tuple[Any, Any]:
    """Start plant (``plant_port``) and companion (to ``companion_port``, e.g. a proxy) in
    real time, each in its own process group appended to ``procs``; logs in ``tmp_path``.

    The plant's command-loss failsafe and the companion's link-lost alarm wait
    :data:`REALTIME_STALL_S` instead of their 0.5 s defaults: these tests are about what
    lost, late or mangled datagrams do (0.5 s of input lost by chance, 125 datagrams in a
    row at 10 % loss, does not happen), and with the defaults a host that deschedules one
    process for half a second (a loaded 2-core CI runner) would fail them.  The failsafe
    and the link-lost alarm themselves are tested with short timeouts elsewhere.
    """
    from tools.bench import companion_command, plant_command, start_group

    stall = str(REALTIME_STALL_S)
    plant = start_group(plant_command(str(scn), plant_port, "--realtime", "--log-dir",
                                      str(tmp_path / "plant"), "--peer-timeout-s", "60",
                                      "--command-loss-timeout-s", stall,
                                      "--log-level", "WARNING"), tmp_path / "plant.log")
    procs.append(plant)
    comp = start_group(companion_command(gains, str(scn), companion_port, "--realtime",
                                         "--no-zenoh", "--log-dir", str(tmp_path / "comp"),
                                         "--link-timeout-s", stall,
                                         "--max-duration-s", "120", "--log-level", "warning"),
                       tmp_path / "comp.log")
    procs.append(comp)
    return plant, comp


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def read_json(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())


def all_finite(rows: list[dict[str, str]], prefix: str) -> bool:
    """Every column starting with ``prefix`` holds a finite number in every row."""
    cols = [c for c in rows[0] if c.startswith(prefix)] if rows else []
    return bool(cols) and all(math.isfinite(float(r[c])) for r in rows for c in cols)


# =========================================================================== third parties
def _attack(port: int, seconds: float, key_file: str | None) -> int:
    """Spray the plant's port with forged HIL_ACTUATOR_CONTROLS (motors 0): every tick
    stamp in turn (a plant with signing on sends no set to an unsigned client, so the
    attacker guesses), and the stamp of any set it does see."""
    from pymavlink.dialects.v20 import common as mavlink2

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    rx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    rx.robust_parsing = True
    unsigned = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    wrong = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    wrong.signing.secret_key = os.urandom(32)         # not the shared key
    wrong.signing.sign_outgoing = True
    wrong.signing.timestamp = int((time.time() - 1420070400) * 100_000) + 10_000_000
    sent = 0
    t_end = time.monotonic() + seconds
    plant = ("127.0.0.1", port)
    next_hb = 0.0
    spray = 0              # blind: the plant sends sets only to clients that pass signing

    def forge(t_us: int) -> None:
        nonlocal sent
        for mav in (unsigned, wrong):
            msg = mav.hil_actuator_controls_encode(t_us, [0.0] * 16, 0, 1)
            sock.sendto(msg.pack(mav), plant)
            mav.seq = (mav.seq + 1) % 256
            sent += 1

    while time.monotonic() < t_end:
        now = time.monotonic()
        if now >= next_hb:
            next_hb = now + 0.2
            sock.sendto(unsigned.heartbeat_encode(18, 8, 0, 0, 4).pack(unsigned), plant)
        # Commands for every tick stamp in turn (4 ms ticks, the first 60 s), one pair per
        # millisecond or so: a signing test, not a flood (8 pairs per ms, with the plant's
        # signature check per packet, starved its pairing on a loaded host).
        forge((spray % 15000) * 4000)
        spray += 1
        r, _, _ = select.select([sock], [], [], 0.001)
        if not r:
            continue
        data, _ = sock.recvfrom(65535)
        for m in rx.parse_buffer(data) or []:
            if m.get_type() == "SYSTEM_TIME":    # a set seen: answer its stamp too
                forge(int(m.time_boot_ms) * 1000)
    print(json.dumps({"sent": sent}), flush=True)
    return 0


def _subscribe(listen: str) -> int:
    """Zenoh peer listening on ``listen``; one line per sample on stdout (until killed)."""
    from companion.zenoh_io import ZenohSettings, subscribe

    n = [0]

    def on_sample(key: str, data: bytes) -> None:
        n[0] += 1
        print(f"sample {n[0]} {key}", flush=True)

    session, sub = subscribe(ZenohSettings(listen=[listen]), "quadfdi/**", on_sample)
    print("ready", flush=True)
    while True:
        time.sleep(1.0)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="third parties for the reliability tests")
    sp = ap.add_subparsers(dest="cmd", required=True)
    a = sp.add_parser("attack", help="inject HIL_ACTUATOR_CONTROLS without the key")
    a.add_argument("--port", type=int, required=True)
    a.add_argument("--seconds", type=float, default=10.0)
    a.add_argument("--key-file", default=None)
    s = sp.add_parser("subscribe", help="Zenoh subscriber peer")
    s.add_argument("--listen", required=True)
    ns = ap.parse_args()
    sys.exit(_attack(ns.port, ns.seconds, ns.key_file) if ns.cmd == "attack"
             else _subscribe(ns.listen))
