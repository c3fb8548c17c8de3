"""Benchmarks of the rig, one table: design, throughput, companion compute, latency, start.

``python -m tools.bench [--gains GAINS] [--steps 20000] [--latency-ticks 5000] [--json]``

Figures (median and p99 where a distribution exists; targets of issue 12):

* ``design_<lmi>`` -- wall seconds of every LMI (and ``total_solve`` / ``total_wall``) with
  clarabel and SCS side by side: :func:`tools.bench_design.measure` (``--design-repeat``,
  ``--skip-design``).  No target.
* ``lockstep_x_real_time`` -- the two-process run (real ``python -m plant_sim`` + real
  ``python -m companion``, lockstep, the ``paper`` scenario, Zenoh on unless
  ``--no-zenoh``): the plant's ``link_stats.json`` ``ticks_per_s`` times the tick period.
  Target >= 30x.
* ``companion_compute_us`` -- the companion's own compute time per measurement set in that
  run (``companion_summary.json`` ``loop_timing``: from the assembled set to the motor
  command decided, per set).  Target p99 <= 30 us.  ``companion_send_us``: packing and
  ``sendto`` of that command, apart (on a loaded host the ``sendto`` that wakes the plant
  can give the CPU away before it returns: link latency, measured end to end by
  ``loopback_latency_ms``).
* ``loopback_latency_ms`` -- from sending a sensor set (one datagram, as ``plant_sim.link``
  builds it) to receiving the ``HIL_ACTUATOR_CONTROLS`` answering its time stamp, over UDP
  loopback, against a real ``python -m companion`` process in lockstep.  The plant side is
  a harness in this process (:class:`PlantHarness`); the stamp is taken right before
  ``sendto`` and right after the answer's ``recvfrom``.  The first 250 ticks are excluded.
  Targets median <= 0.15 ms, p99 <= 0.5 ms.
* ``inprocess_x_real_time`` -- the ``paper`` scenario (extended or cut to ``--steps``
  ticks) through the in-process engine :mod:`tools.inprocess`, pinned to one CPU
  (``os.sched_setaffinity``): simulated seconds per wall second, best of
  ``--inprocess-repeat`` runs after a warm-up, the per-run set-up included.  Target >= 600x.
* ``cold_start_s`` -- :func:`tools.compile.compile_all` in a fresh copy of the packages
  (no ``__pycache__``: every kernel compiled from an empty cache), one process.  Target
  <= 30 s.  ``warm_compile_s``: the same call again (every kernel loaded from the cache).
* ``companion_start_s`` / ``plant_start_s`` -- warm start of either process: from
  ``Popen`` to its first datagram (the companion's HEARTBEAT; the plant's first sensor set
  after it hears a HEARTBEAT).  Target <= 2 s.  ``--skip-start`` skips these three.

Process helpers (:func:`start_group`, :func:`stop_group`, :func:`companion_command`,
:func:`plant_command`) are shared with the reliability tests.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from shared.net import free_udp_port

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parent.parent

#: Targets of issue 12 (figure -> (statistic, comparison, value)).
TARGETS: dict[str, tuple[str, str, float]] = {
    "lockstep_x_real_time": ("median", ">=", 30.0),
    "companion_compute_us": ("p99", "<=", 30.0),
    "loopback_latency_ms": ("median", "<=", 0.15),
    "loopback_latency_ms.p99": ("p99", "<=", 0.5),
    "inprocess_x_real_time": ("median", ">=", 600.0),
    "cold_start_s": ("median", "<=", 30.0),
    "companion_start_s": ("median", "<=", 2.0),
    "plant_start_s": ("median", "<=", 2.0),
}


# =========================================================================== processes
def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    return env


def start_group(cmd: Sequence[str], log_path: Path | None = None) -> subprocess.Popen:
    """Start ``cmd`` in its own process group (session), stdout+stderr to ``log_path``."""
    out: Any = subprocess.DEVNULL
    if log_path is not None:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        out = open(log_path, "w")
    try:
        return subprocess.Popen(list(cmd), cwd=str(REPO_ROOT), env=_env(), stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True)
    finally:
        if log_path is not None:
            out.close()


def stop_group(proc: subprocess.Popen | None, timeout_s: float = 10.0,
               sig: int = signal.SIGTERM) -> int | None:
    """Stop ``proc``'s process group: ``sig``, then SIGKILL after ``timeout_s``; exit code."""
    if proc is None:
        return None
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=timeout_s)
    return proc.returncode


@contextlib.contextmanager
def process_groups() -> Iterator[list[subprocess.Popen]]:
    """A list to append started processes to; every group is stopped on exit (even on error)."""
    procs: list[subprocess.Popen] = []
    try:
        yield procs
    finally:
        for p in reversed(procs):
            stop_group(p, timeout_s=5.0)


def plant_command(scenario: str, port: int, *args: str) -> list[str]:
    """``python -m plant_sim`` listening on ``udpin:127.0.0.1:port``."""
    return [sys.executable, "-m", "plant_sim", "--scenario", scenario,
            "--mavlink", f"udpin:127.0.0.1:{port}", *args]


def companion_command(gains: Path, scenario: str | None, port: int, *args: str) -> list[str]:
    """``python -m companion`` sending to ``udpout:127.0.0.1:port``."""
    cmd = [sys.executable, "-m", "companion", "--gains", str(gains),
           "--mavlink", f"udpout:127.0.0.1:{port}"]
    if scenario:
        cmd += ["--scenario", scenario]
    return [*cmd, *args]


def wait_for_file(path: Path, proc: subprocess.Popen | None, timeout_s: float) -> bool:
    """Wait (bounded) until ``path`` exists or ``proc`` ended; True if it exists."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if path.exists():
            return True
        if proc is not None and proc.poll() is not None:
            return path.exists()
        time.sleep(0.05)
    return path.exists()


# =========================================================================== statistics
def dist(values: Sequence[float] | np.ndarray) -> dict[str, float | int | None]:
    """Median, p99, max and count of the finite values (same unit as the input)."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"median": None, "p99": None, "max": None, "n": 0}
    return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max()), "n": int(v.size)}


def judge(figures: dict[str, Any]) -> dict[str, bool | None]:
    """Which targets are met (None where the figure is missing)."""
    out: dict[str, bool | None] = {}
    for key, (stat, op, val) in TARGETS.items():
        name = key.split(".")[0]
        f = figures.get(name)
        x = None if not isinstance(f, dict) else f.get(stat)
        if x is None:
            out[key] = None
        else:
            out[key] = bool(x <= val) if op == "<=" else bool(x >= val)
    return out


# =========================================================================== in process
def bench_inprocess(gains_path: Path, steps: int, scenario: str = "paper",
                    pin_cpu: bool = True, repeat: int = 3) -> dict[str, Any]:
    """In-process throughput (x real time) of :mod:`tools.inprocess` on one CPU.

    Best of ``repeat`` runs after one short run that loads (or compiles) the loop; every
    run must give the same diagnoses and trajectory (``deterministic``).
    """
    from design.gains import load as load_gains
    from shared.scenario import load_scenario
    from tools.inprocess import CoreFactory, InProcessLoop

    gains = load_gains(gains_path)
    base = load_scenario(scenario)
    # ``steps`` ticks of the scenario (the faults and the reference keep their times).
    sc = base.with_overrides(duration_s=round(steps * base.rates.tick_us * 1e-6, 6))
    x0 = np.asarray(sc.initial_estimate, dtype=float)
    affinity = None
    if pin_cpu and hasattr(os, "sched_setaffinity"):
        affinity = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {min(affinity)})
    try:
        factory = CoreFactory(gains)
        t0 = time.perf_counter()
        InProcessLoop(sc, gains, factory(x0, True)).run(max_ticks=10)   # load / compile
        load_s = time.perf_counter() - t0
        runs = [InProcessLoop(sc, gains, factory(x0, True)).run() for _ in range(max(repeat, 1))]
    finally:
        if affinity is not None:
            os.sched_setaffinity(0, affinity)
    same = all(r.state == runs[0].state and np.array_equal(r.position, runs[0].position)
               for r in runs)
    best = min(runs, key=lambda r: r.wall_s)
    return {"inprocess_x_real_time": {"median": best.speed, "p99": None, "sim_s": best.sim_s,
                                      "wall_s": best.wall_s, "one_cpu": affinity is not None,
                                      "scenario": sc.name, "ticks": best.ticks,
                                      "runs_s": [round(r.wall_s, 4) for r in runs],
                                      "load_s": round(load_s, 2), "deterministic": same}}


# =========================================================================== start-up
#: The packages a fresh copy of the tree needs to run tools.compile.
_PACKAGES = ("design", "shared", "plant_sim", "companion", "tools")


def bench_cold_start(gains_path: Path) -> dict[str, Any]:
    """:func:`tools.compile.compile_all` in a fresh copy of the packages, twice.

    The copy has no ``__pycache__`` (numba's cache lives there), so the first call compiles
    every kernel from an empty cache; the second loads them.  Both in a new process
    (``python -m tools.compile`` run from the copy, which it imports first).
    """
    import shutil

    with tempfile.TemporaryDirectory(prefix="bench-cold-") as tmp:
        root = Path(tmp)
        for pkg in _PACKAGES:
            shutil.copytree(REPO_ROOT / pkg, root / pkg,
                            ignore=shutil.ignore_patterns("__pycache__"))
        env = _env()
        env["PYTHONPATH"] = str(root)
        env.pop("NUMBA_CACHE_DIR", None)
        out = []
        for _ in range(2):
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "tools.compile", "--gains",
                                str(gains_path.resolve()), "--json"], cwd=root, env=env,
                               capture_output=True, text=True, timeout=900, check=False)
            wall = time.perf_counter() - t0
            if r.returncode != 0:
                raise RuntimeError("python -m tools.compile failed: " + r.stderr[-2000:])
            out.append({**json.loads(r.stdout), "process_wall_s": round(wall, 3)})
    cold, warm = out
    return {"cold_start_s": {"median": cold["process_wall_s"], "p99": None, **cold},
            "warm_compile_s": {"median": warm["process_wall_s"], "p99": None, **warm}}


def _first_datagram(sock: socket.socket, timeout_s: float, poke: Any = None,
                    min_len: int = 0) -> bytes | None:
    """The first datagram of at least ``min_len`` bytes on ``sock`` within ``timeout_s``
    (``poke()`` every 50 ms)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if poke is not None:
            poke()
        r, _, _ = select.select([sock], [], [], 0.05)
        if r:
            data, _ = sock.recvfrom(65535)
            if len(data) >= min_len:
                return data
    return None


#: Bytes of an unsigned MAVLink 2 HEARTBEAT datagram (12 header + CRC, 9 payload).
_HEARTBEAT_LEN = 21


def bench_process_start(gains_path: Path, scenario: str = "paper",
                        zenoh: bool = True) -> dict[str, Any]:
    """Warm start of each process: ``Popen`` to its first datagram (s).

    Companion: its first HEARTBEAT to a socket playing the plant (it sends it once it is
    ready to step).  Plant: its first sensor set (a datagram longer than a lone HEARTBEAT)
    after a socket playing the companion starts sending it HEARTBEATs (the plant in
    lockstep sends set 0 when it hears a peer).  The kernels are compiled first (:mod:`tools.compile`),
    so this is a start from a warm cache.
    """
    from companion.link import new_mavlink
    from tools.compile import compile_all

    compile_all(gains_path)
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-start-") as tmp, process_groups() as procs:
        d = Path(tmp)
        port = free_udp_port()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", port))
        try:
            extra = ["--exit-after-silence-s", "1", "--max-duration-s", "30",
                     "--log-dir", str(d / "comp"), "--log-level", "warning"]
            if not zenoh:
                extra.append("--no-zenoh")
            t0 = time.perf_counter()
            procs.append(start_group(companion_command(gains_path, scenario, port, *extra),
                                     d / "companion.log"))
            got = _first_datagram(sock, 60.0)
            if got is None:
                raise RuntimeError("no HEARTBEAT from the companion within 60 s")
            out["companion_start_s"] = {"median": time.perf_counter() - t0, "p99": None,
                                        "zenoh": zenoh}
        finally:
            sock.close()
        stop_group(procs.pop())
        port = free_udp_port()
        t0 = time.perf_counter()
        procs.append(start_group(plant_command(scenario, port, "--lockstep", "--duration-s",
                                               "1", "--log-dir", str(d / "plant"),
                                               "--peer-timeout-s", "30"), d / "plant.log"))
        # The companion's own HEARTBEAT (onboard controller, component 191): a GCS-type one
        # makes no lockstep peer candidate, so the plant would send it no set 0.
        mav = new_mavlink(None, 1, 191)
        hb = mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav)  # onboard controller, active
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            got = _first_datagram(sock, 60.0, lambda: sock.sendto(hb, ("127.0.0.1", port)),
                                  min_len=_HEARTBEAT_LEN + 1)
            if got is None:
                raise RuntimeError("no datagram from the plant within 60 s")
            out["plant_start_s"] = {"median": time.perf_counter() - t0, "p99": None}
        finally:
            sock.close()
    return out


# =========================================================================== loopback
class PlantHarness:
    """The plant side of the link in this process: a session, the plant's encoder, a socket.

    Binds ``udpin``-style on ``127.0.0.1:port``, learns the peer from its first datagram,
    sends one datagram per tick exactly as :meth:`plant_sim.link.MavlinkLink.send_set`
    builds it (via :class:`tools.inprocess.InProcessLoop`'s packer) and waits for the
    HIL_ACTUATOR_CONTROLS that answers the tick's time stamp.
    """

    def __init__(self, scenario: Any, port: int) -> None:
        from companion.link import new_mavlink
        from plant_sim.session import PlantSession

        self.session = PlantSession(scenario, record=False)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.peer: tuple[str, int] | None = None
        self.enc = new_mavlink(None, 1, 1)        # the plant's identity (1, 1)
        self.hb_every = scenario.rates.period_ticks("heartbeat")
        self.mav = new_mavlink(None, 1, 1)

    def close(self) -> None:
        self.sock.close()

    def _datagram(self, sset: Any) -> bytes:
        from tools.inprocess import tick_packets

        return b"".join(tick_packets(self.enc, sset, self.hb_every))

    def wait_peer(self, timeout_s: float) -> bool:
        """Wait for the companion's first datagram (its HEARTBEAT); True if it came."""
        t_end = time.monotonic() + timeout_s
        while self.peer is None and time.monotonic() < t_end:
            r, _, _ = select.select([self.sock], [], [], 0.1)
            if r:
                _, addr = self.sock.recvfrom(65535)
                self.peer = addr
        return self.peer is not None

    def run(self, ticks: int, timeout_s: float = 5.0) -> np.ndarray:
        """Lockstep for ``ticks`` ticks; returns the latency per tick (s, NaN if timed out)."""
        s, sock, mav = self.session, self.sock, self.mav
        lat = np.full(ticks, np.nan)
        perf = time.perf_counter
        for k in range(min(ticks, s.n_ticks)):
            sset = s.tick()
            data = self._datagram(sset)
            t_us = sset.t_us
            cmd = None
            t0 = perf()
            sock.sendto(data, self.peer)
            deadline = t0 + timeout_s
            while cmd is None:
                left = deadline - perf()
                if left <= 0:
                    break
                r, _, _ = select.select([sock], [], [], left)
                if not r:
                    continue
                try:
                    buf, _ = sock.recvfrom(65535)
                except BlockingIOError:
                    continue
                t1 = perf()
                for m in mav.parse_buffer(buf) or []:
                    if m.get_type() == "HIL_ACTUATOR_CONTROLS" and m.time_usec == t_us:
                        cmd = list(m.controls[:4])
                        lat[k] = t1 - t0
            if cmd is None:
                log.warning("tick %d: no answer within %.1f s", k, timeout_s)
                break
            s.apply(cmd)
        return lat


def bench_loopback(gains_path: Path, ticks: int, scenario: str = "paper", zenoh: bool = True,
                   warmup: int = 250) -> dict[str, Any]:
    """Loopback latency against a real companion process (see the module docstring)."""
    from shared.scenario import load_scenario

    sc = load_scenario(scenario)
    n = min(ticks + warmup, sc.n_ticks)
    port = free_udp_port()
    with tempfile.TemporaryDirectory(prefix="bench-lat-") as tmp, process_groups() as procs:
        harness = PlantHarness(sc, port)
        try:
            extra = ["--exit-after-silence-s", "3", "--max-duration-s", "600",
                     "--log-dir", str(Path(tmp) / "comp"), "--log-level", "warning"]
            if not zenoh:
                extra.append("--no-zenoh")
            procs.append(start_group(companion_command(gains_path, scenario, port, *extra),
                                     Path(tmp) / "companion.log"))
            if not harness.wait_peer(60.0):
                raise RuntimeError("the companion did not send a HEARTBEAT within 60 s: "
                                   + (Path(tmp) / "companion.log").read_text()[-2000:])
            lat = harness.run(n)
        finally:
            harness.close()
    ms = lat[warmup:] * 1e3
    return {"loopback_latency_ms": {**dist(ms), "ticks": int(np.isfinite(ms).sum()),
                                    "harness": "in-process plant side (PlantSession + "
                                               "plant encoder + UDP socket)",
                                    "zenoh": zenoh}}


def bench_lockstep(gains_path: Path, scenario: str = "paper", zenoh: bool = True,
                   timeout_s: float = 900.0, duration_s: float | None = None) -> dict[str, Any]:
    """The two-process lockstep run; throughput from the plant's link_stats.json.

    ``duration_s`` shortens the scenario (plant ``--duration-s``; tests).
    """
    from shared.scenario import load_scenario

    sc = load_scenario(scenario)
    short = ["--duration-s", str(duration_s)] if duration_s else []
    port = free_udp_port()
    with tempfile.TemporaryDirectory(prefix="bench-ls-") as tmp, process_groups() as procs:
        d = Path(tmp)
        plant = start_group(plant_command(scenario, port, "--lockstep", *short, "--log-dir",
                                          str(d / "plant"), "--peer-timeout-s", "120",
                                          "--log-level", "WARNING"), d / "plant.log")
        procs.append(plant)
        extra = ["--exit-after-silence-s", "2", "--max-duration-s", str(timeout_s),
                 "--log-dir", str(d / "comp"), "--log-level", "warning"]
        if not zenoh:
            extra.append("--no-zenoh")
        comp = start_group(companion_command(gains_path, scenario, port, *extra), d / "comp.log")
        procs.append(comp)
        try:
            plant.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired as exc:
            raise RuntimeError(f"lockstep run did not end within {timeout_s} s") from exc
        comp.wait(timeout=60)
        stats_path = d / "plant" / "link_stats.json"
        if plant.returncode != 0 or not stats_path.exists():
            raise RuntimeError(f"plant exit {plant.returncode}: "
                               + (d / "plant.log").read_text()[-2000:])
        stats = json.loads(stats_path.read_text())
        summary = json.loads((d / "comp" / "companion_summary.json").read_text())
    tps = float(stats["ticks_per_s"])
    x = tps * sc.rates.tick_us * 1e-6
    lt = summary.get("loop_timing", {})

    def us(key: str) -> float | None:
        v = lt.get(key)
        return None if v is None else float(v) * 1e3

    return {"lockstep_x_real_time": {"median": x, "p99": None, "ticks_per_s": tps,
                                     "ticks": stats.get("ticks_done"),
                                     "wall_s": stats.get("wall_time_s"), "zenoh": zenoh},
            "companion_compute_us": {"median": us("compute_median_ms"),
                                     "p99": us("compute_p99_ms"), "n": lt.get("steps"),
                                     "zenoh": zenoh, "source": "companion_summary.json"},
            "companion_send_us": {"median": us("send_median_ms"), "p99": us("send_p99_ms"),
                                  "n": lt.get("steps"), "zenoh": zenoh,
                                  "source": "companion_summary.json"}}


def bench_design(airframe: str, repeat: int) -> dict[str, Any]:
    """Design times per LMI, clarabel vs SCS (:func:`tools.bench_design.measure`)."""
    from tools import bench_design

    return {"design": bench_design.measure(airframe, repeat)}


# =========================================================================== table
def _f(v: Any, nd: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, (int, float)):
        if not math.isfinite(float(v)):
            return "nan"
        return f"{v:.{nd}f}" if abs(v) < 1e4 else f"{v:.3g}"
    return str(v)


def table(res: dict[str, Any]) -> str:
    """The one table (figure, unit, median, p99, target, met)."""
    met = judge(res)
    rows: list[tuple[str, str, str, str, str, str]] = []
    d = res.get("design")
    if d:
        names = [k for k in d.get("CLARABEL", {}) if k not in ("certified", "error")]
        for n in names:
            c, s = d["CLARABEL"].get(n), d.get("SCS", {}).get(n)
            rows.append((f"design {n} (clarabel | SCS)", "s", f"{_f(c)} | {_f(s)}", "-",
                         "-", "-"))
        rows.append(("design certified (clarabel | SCS)", "", f"{_f(d['CLARABEL'].get('certified'))}"
                     f" | {_f(d.get('SCS', {}).get('certified'))}", "", "", ""))
    lat = (None if met.get("loopback_latency_ms") is None
           else bool(met["loopback_latency_ms"] and met.get("loopback_latency_ms.p99")))
    specs = [("lockstep_x_real_time", "x", ">= 30", met.get("lockstep_x_real_time")),
             ("companion_compute_us", "us", "p99 <= 30", met.get("companion_compute_us")),
             ("companion_send_us", "us", "(pack + sendto)", None),
             ("loopback_latency_ms", "ms", "med <= 0.15, p99 <= 0.5", lat),
             ("inprocess_x_real_time", "x", ">= 600", met.get("inprocess_x_real_time")),
             ("cold_start_s", "s", "<= 30", met.get("cold_start_s")),
             ("warm_compile_s", "s", "(cache loaded)", None),
             ("companion_start_s", "s", "<= 2", met.get("companion_start_s")),
             ("plant_start_s", "s", "<= 2", met.get("plant_start_s"))]
    for name, unit, target, ok in specs:
        f = res.get(name)
        if not f:
            continue
        rows.append((name, unit, _f(f.get("median"), 2 if unit != "ms" else 3),
                     _f(f.get("p99"), 2 if unit != "ms" else 3), target, _f(ok)))
    w = [max(len(r[i]) for r in rows + [("figure", "unit", "median", "p99", "target", "met")])
         for i in range(6)]
    head = ("figure", "unit", "median", "p99", "target", "met")
    lines = ["  ".join(h.ljust(w[i]) if i == 0 else h.rjust(w[i]) for i, h in enumerate(head)),
             "-" * (sum(w) + 10)]
    for r in rows:
        lines.append("  ".join(c.ljust(w[i]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(r)))
    return "\n".join(lines)


# =========================================================================== CLI
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m tools.bench",
        description="Benchmarks: design time per LMI (clarabel vs SCS), lockstep and "
                    "in-process throughput, companion compute, UDP loopback latency, cold "
                    "and warm start.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--gains", type=Path, default=REPO_ROOT / "gains" / "paper.json",
                    help="gains file (python -m design)")
    ap.add_argument("--airframe", default="paper", help="airframe of the design benchmark")
    ap.add_argument("--scenario", default="paper", help="scenario of the loop benchmarks")
    ap.add_argument("--steps", type=int, default=20000,
                    help="in-process ticks for the throughput figure")
    ap.add_argument("--latency-ticks", type=int, default=5000,
                    help="loopback ticks measured (after 250 warm-up ticks)")
    ap.add_argument("--design-repeat", type=int, default=1, help="design runs per solver")
    ap.add_argument("--skip-design", action="store_true", help="no design benchmark")
    ap.add_argument("--skip-processes", action="store_true",
                    help="no process benchmarks (loopback latency, lockstep)")
    ap.add_argument("--skip-start", action="store_true",
                    help="no start-up figures (cold compile in a fresh copy, warm starts)")
    ap.add_argument("--no-zenoh", action="store_true", help="companion processes without Zenoh")
    ap.add_argument("--no-pin", action="store_true", help="do not pin the in-process run to one CPU")
    ap.add_argument("--inprocess-repeat", type=int, default=3,
                    help="runs of the compiled in-process engine (the best counts)")
    ap.add_argument("--json", action="store_true", help="one JSON object keyed by figure name")
    ap.add_argument("--log-level", default="WARNING", help="logging level")
    return ap


def run_all(args: argparse.Namespace) -> dict[str, Any]:
    """Every selected figure (dict keyed by figure name, plus ``targets_met``)."""
    res: dict[str, Any] = {}
    if not args.skip_design:
        log.info("design benchmark (clarabel and SCS, %d run(s) each)", args.design_repeat)
        res.update(bench_design(args.airframe, args.design_repeat))
    if not args.skip_start:
        log.info("cold start: every kernel compiled in a fresh copy of the packages")
        res.update(bench_cold_start(args.gains))
        log.info("warm start of each process")
        res.update(bench_process_start(args.gains, args.scenario, not args.no_zenoh))
    log.info("in-process: %d ticks of %s", args.steps, args.scenario)
    res.update(bench_inprocess(args.gains, args.steps, args.scenario, not args.no_pin,
                               args.inprocess_repeat))
    if not args.skip_processes:
        log.info("loopback latency: %d ticks against a companion process", args.latency_ticks)
        res.update(bench_loopback(args.gains, args.latency_ticks, args.scenario,
                                  not args.no_zenoh))
        log.info("lockstep: plant + companion processes, %s", args.scenario)
        res.update(bench_lockstep(args.gains, args.scenario, not args.no_zenoh))
    res["targets_met"] = judge(res)
    res["machine"] = {"cpus": os.cpu_count(), "loadavg_1min": os.getloadavg()[0],
                      "python": sys.version.split()[0]}
    return res


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not args.gains.exists():
        log.error("%s not found (python -m design --airframe paper --out %s)", args.gains,
                  args.gains)
        return 2
    res = run_all(args)
    if args.json:
        print(json.dumps(res, default=float))
    else:
        print(table(res))
        m = res["machine"]
        print(f"\n{m['cpus']} CPUs, load average {m['loadavg_1min']:.2f} at the end; "
              f"latency harness: in-process plant side over UDP loopback")
    return 0


if __name__ == "__main__":
    sys.exit(main())
