"""Benchmarks of the rig, one table: design, companion step, loopback latency, throughput.

``python -m tools.bench [--gains GAINS] [--steps 20000] [--latency-ticks 5000] [--json]``

Figures (median and p99 where a distribution exists; targets of issue 6):

* ``design_<lmi>`` — wall seconds of every LMI (and ``total_solve`` / ``total_wall``) with
  clarabel and SCS side by side: :func:`tools.bench_design.measure` (``--design-repeat``,
  ``--skip-design``).  No target.
* ``step_compute_us`` — ``companion.app.Core.step`` + ``Core.propagate`` (observer bank,
  decision, FTC selector, tracker) per control step, measured in process by
  :mod:`tools.inprocess` over ``--steps`` steps of the ``paper`` scenario (extended past
  50 s when more steps are asked for).  Target p99 <= 300 us.
* ``loopback_latency_ms`` — from sending a sensor set (one datagram, as ``plant_sim.link``
  builds it) to receiving the ``HIL_ACTUATOR_CONTROLS`` answering its time stamp, over UDP
  loopback, against a real ``python -m companion`` process in lockstep.  The plant side is
  a harness in this process (:class:`PlantHarness`: a ``PlantSession`` + the plant's
  encoder + a UDP socket), because ``plant_sim`` does not log per-tick latency; the stamp
  is taken right before ``sendto`` and right after the answer's ``recvfrom`` (before it is
  parsed).  The first 250 ticks (start-up, calibration) are excluded.  Targets median
  <= 0.5 ms, p99 <= 2 ms.
* ``lockstep_x_real_time`` — the two-process run (real ``python -m plant_sim`` + real
  ``python -m companion``, lockstep, the ``paper`` scenario): the plant's
  ``link_stats.json`` ``ticks_per_s`` (from tick 0 to the end) times the tick period.
  Target >= 10x.
* ``inprocess_x_real_time`` — the ``paper`` scenario through the compiled in-process engine
  :mod:`tools.fastloop` (plant, sensors, faults, float32 wire, assembly and companion core
  in one compiled loop; the diagnoses of :mod:`tools.inprocess`), pinned to
  one CPU (``os.sched_setaffinity``): simulated seconds per wall second, best of
  ``--inprocess-repeat`` runs after a warm-up, the per-run set-up (random draws, memories)
  included.  Target >= 200x.  ``inprocess_python_x_real_time`` /
  ``inprocess_direct_x_real_time``: the Python loop of :mod:`tools.inprocess` with and
  without the MAVLink byte layer, for comparison (no target).

The companion process runs as the SITL runner runs it (Zenoh on, loopback defaults, logs
written) unless ``--no-zenoh``.  Process helpers (:func:`start_group`, :func:`stop_group`,
:func:`companion_command`, :func:`plant_command`) are shared with the reliability tests.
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

#: Targets of issue 6 (figure -> (statistic, comparison, value)).
TARGETS: dict[str, tuple[str, str, float]] = {
    "step_compute_us": ("p99", "<=", 300.0),
    "loopback_latency_ms": ("median", "<=", 0.5),
    "loopback_latency_ms.p99": ("p99", "<=", 2.0),
    "lockstep_x_real_time": ("median", ">=", 10.0),
    "inprocess_x_real_time": ("median", ">=", 200.0),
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
    """Step compute (us per step) and in-process throughput (x real time) on one CPU.

    The throughput figure is the compiled engine (:mod:`tools.fastloop`, best of
    ``repeat`` runs after one warm-up that loads or compiles it); the Python loop
    (:mod:`tools.inprocess`, wire and direct modes) gives the per-step compute times and
    its own throughput figures for comparison.
    """
    from design.gains import load as load_gains
    from shared.scenario import load_scenario
    from tools.fastloop import FastLoop
    from tools.inprocess import CoreFactory, InProcessLoop

    gains = load_gains(gains_path)
    base = load_scenario(scenario)
    # The scenario's own duration, or longer/shorter to give ``steps`` steps (the faults and
    # the reference schedule keep their times).
    sc = base.with_overrides(duration_s=round(steps * base.rates.tick_us * 1e-6, 6))
    x0 = np.asarray(sc.initial_estimate, dtype=float)
    affinity = None
    if pin_cpu and hasattr(os, "sched_setaffinity"):
        affinity = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {min(affinity)})
    try:
        factory = CoreFactory(gains)
        prev = logging.getLogger("companion").level
        logging.getLogger("companion").setLevel(logging.ERROR)  # the clamp warnings
        try:
            res = InProcessLoop(sc, gains, factory(x0, True), wire=True, record=False).run()
            # The same run without the MAVLink byte layer (tools.inprocess wire=False): how
            # much of a tick the encode/parse of the datagrams costs.
            direct = InProcessLoop(sc, gains, factory(x0, True), wire=False,
                                   record=False).run()
            t0 = time.perf_counter()
            FastLoop(sc, gains, factory(x0, True)).run(max_ticks=10)   # load / compile
            load_s = time.perf_counter() - t0
            fast = [FastLoop(sc, gains, factory(x0, True)).run() for _ in range(max(repeat, 1))]
        finally:
            logging.getLogger("companion").setLevel(prev)
    finally:
        if affinity is not None:
            os.sched_setaffinity(0, affinity)
    same = all(f.state == res.state and f.source == res.source
               and np.array_equal(f.position, fast[0].position) for f in fast)
    best = min(fast, key=lambda f: f.wall_s)
    one_cpu = affinity is not None
    step = dist(res.compute_us)
    return {"step_compute_us": {**step, "scenario": sc.name, "steps": res.ticks},
            "step_compute_cpu_us": {**dist(res.compute_cpu_us), "clock": "thread CPU time"},
            "inprocess_x_real_time": {"median": best.speed, "p99": None, "sim_s": best.sim_s,
                                      "wall_s": best.wall_s, "one_cpu": one_cpu,
                                      "scenario": sc.name, "engine": "tools.fastloop",
                                      "runs_s": [round(f.wall_s, 4) for f in fast],
                                      "load_s": round(load_s, 2),
                                      "same_diagnoses_as_python_loop": same},
            "inprocess_python_x_real_time": {"median": res.speed, "p99": None,
                                             "sim_s": res.sim_s, "wall_s": res.wall_s,
                                             "one_cpu": one_cpu, "scenario": sc.name,
                                             "engine": "tools.inprocess (wire)"},
            "inprocess_direct_x_real_time": {"median": direct.speed, "p99": None,
                                             "sim_s": direct.sim_s, "wall_s": direct.wall_s,
                                             "one_cpu": one_cpu, "scenario": sc.name,
                                             "engine": "tools.inprocess (direct)"},
            "_inprocess_notes": {"clamped_commands": res.clamped, "rejected": res.rejected,
                                 "estimates_finite": res.finite}}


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
    return {"lockstep_x_real_time": {"median": x, "p99": None, "ticks_per_s": tps,
                                     "ticks": stats.get("ticks_done"),
                                     "wall_s": stats.get("wall_time_s"), "zenoh": zenoh,
                                     "companion_compute_median_ms": lt.get("compute_median_ms"),
                                     "companion_compute_p99_ms": lt.get("compute_p99_ms"),
                                     "companion_step_p99_ms": lt.get("step_p99_ms")}}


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
    specs = [("step_compute_us", "us", "p99 <= 300", met.get("step_compute_us")),
             ("step_compute_cpu_us", "us", "(CPU time)", None),
             ("loopback_latency_ms", "ms", "med <= 0.5, p99 <= 2",
              None if met.get("loopback_latency_ms") is None
              else bool(met["loopback_latency_ms"] and met.get("loopback_latency_ms.p99"))),
             ("lockstep_x_real_time", "x", ">= 10", met.get("lockstep_x_real_time")),
             ("inprocess_x_real_time", "x", ">= 200", met.get("inprocess_x_real_time")),
             ("inprocess_python_x_real_time", "x", "(Python loop)", None),
             ("inprocess_direct_x_real_time", "x", "(Python, no bytes)", None)]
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
        description="Benchmarks: design time per LMI (clarabel vs SCS), companion step "
                    "compute, UDP loopback latency, lockstep and in-process throughput.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--gains", type=Path, default=REPO_ROOT / "gains" / "paper.json",
                    help="gains file (python -m design)")
    ap.add_argument("--airframe", default="paper", help="airframe of the design benchmark")
    ap.add_argument("--scenario", default="paper", help="scenario of the loop benchmarks")
    ap.add_argument("--steps", type=int, default=20000,
                    help="in-process steps for step compute and throughput")
    ap.add_argument("--latency-ticks", type=int, default=5000,
                    help="loopback ticks measured (after 250 warm-up ticks)")
    ap.add_argument("--design-repeat", type=int, default=1, help="design runs per solver")
    ap.add_argument("--skip-design", action="store_true", help="no design benchmark")
    ap.add_argument("--skip-processes", action="store_true",
                    help="no process benchmarks (loopback latency, lockstep)")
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
    log.info("in-process: %d steps of %s", args.steps, args.scenario)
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
