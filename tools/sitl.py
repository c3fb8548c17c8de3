"""Two-process SITL runner: ``python -m tools.sitl --scenario paper``.

Starts ``python -m companion`` and ``python -m plant_sim`` as two processes talking MAVLink
over loopback UDP (a free port picked at run time), captures the companion's Zenoh payloads
with its own peer session, stops both cleanly, and leaves a run folder with the logs of both
sides, the .tlog, the captured diagnoses, the figures and ``summary.json``.

Order of work (each step awaited on an event, with a deadline and a clear error):

1. gains: ``--gains FILE``, else ``python -m design --airframe .. --noise-std ..
   --channel-rates .. --disturbance-matrix ..`` with the scenario's airframe, sensor noise,
   channel rates and disturbance matrix (:func:`design_inputs`; cached in
   ``<out>/../.gains-cache`` keyed by those and the design sources);
2. companion (``--zenoh-listen tcp/127.0.0.1:<free>``, ``--mavlink udpout:127.0.0.1:<free>``);
3. the runner's Zenoh session connects to that endpoint; the first ``status`` payload proves
   the path works (``before_plant`` hooks, e.g. a test's own subscriber, run here);
4. plant (``--mavlink udpin:...``, ``--peer-timeout-s``): it ends at the scenario duration;
5. SIGINT to the companion (then SIGTERM, SIGKILL of its process group on a timeout);
6. metrics (:mod:`tools.metrics`) -> ``summary.json``; figures (:mod:`tools.plot`).

Every child runs in its own process group and gets SIGTERM if this process dies
(``PR_SET_PDEATHSIG``); on any failure the groups are killed, so no orphan is left.
"""

from __future__ import annotations

import argparse
import ctypes
import hashlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Callable, Sequence
from companion.detectors import DETECTORS
from shared.net import free_tcp_port, free_udp_port

log = logging.getLogger("tools.sitl")

ROOT = Path(__file__).resolve().parents[1]
LOOPBACK = "127.0.0.1"

#: Wall-clock limits (s).
COMPANION_READY_TIMEOUT_S = 60.0     # companion start (calibration ~1-3 s) + Zenoh connect
PEER_TIMEOUT_S = 30.0                # plant: wait for the companion's HEARTBEAT
COMPANION_STOP_TIMEOUT_S = 20.0      # SIGINT -> exit (flushes companion.csv)
COMPANION_SILENCE_S = 60.0           # companion exits by itself if orphaned
LINK_LOST_WAIT_S = 5.0               # a dead plant: the companion's link-lost diagnosis
PLANT_STOP_TIMEOUT_S = 15.0          # an orphaned plant: its own timeout + writing its logs
LOCKSTEP_WALL_PER_SIM = 6.0          # default run deadline: 6 s wall per s sim, +60 s
DESIGN_TIMEOUT_S = 600.0

PLANT_EXIT = {0: "ok", 1: "unexpected error", 2: "invalid input", 3: "lockstep timeout "
              "(the companion did not answer a tick)", 4: "no peer (no companion HEARTBEAT)"}


class SitlError(RuntimeError):
    """The SITL run could not be completed (the message says which step and why)."""


# --------------------------------------------------------------------------- ports
# --------------------------------------------------------------------------- processes
def _child_setup() -> None:  # pragma: no cover - runs in the child
    """preexec: own process group (via start_new_session) + SIGTERM when the parent dies."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:
        pass


class Child:
    """A child process in its own process group, output to a log file."""

    def __init__(self, name: str, argv: list[str], log_path: Path, cwd: Path = ROOT) -> None:
        self.name = name
        self.argv = argv
        self.log_path = log_path
        self._fh: IO[bytes] = open(log_path, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        log.debug("%s: %s", name, " ".join(argv))
        self.proc = subprocess.Popen(argv, cwd=cwd, stdout=self._fh, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True,
                                     preexec_fn=_child_setup, env=env)
        self.t_start = time.monotonic()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll(self) -> int | None:
        return self.proc.poll()

    def tail(self, n: int = 15) -> str:
        """The last ``n`` lines of the child's log (for error messages)."""
        if not self._fh.closed:
            self._fh.flush()
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join("    " + ln for ln in lines[-n:])

    def describe_exit(self) -> str:
        """``exit code N`` or ``killed by SIGKILL`` (a negative return code is a signal)."""
        rc = self.proc.returncode
        if rc is None:
            return "still running"
        if rc < 0:
            try:
                return f"killed by {signal.Signals(-rc).name}"
            except ValueError:
                return f"killed by signal {-rc}"
        return f"exit code {rc}"

    def signal_group(self, sig: int) -> None:
        """Send ``sig`` to the child's process group (ignored if it is gone)."""
        try:
            os.killpg(self.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def stop(self, sig: int | None = signal.SIGINT, timeout_s: float = 10.0) -> int | None:
        """``sig`` (None: none, let it end by itself), wait ``timeout_s``; then SIGTERM (5 s)
        and SIGKILL.  Returns the exit code."""
        if self.proc.poll() is None:
            if sig is not None:
                self.signal_group(sig)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                log.error("%s (pid %d) did not exit %.0f s after %s; SIGTERM",
                          self.name, self.pid, timeout_s,
                          f"signal {sig}" if sig is not None else "its peer died")
                self.signal_group(signal.SIGTERM)
                try:
                    self.proc.wait(5.0)
                except subprocess.TimeoutExpired:
                    log.error("%s (pid %d): SIGKILL", self.name, self.pid)
                    self.signal_group(signal.SIGKILL)
                    self.proc.wait(5.0)
        self.close_log()
        return self.proc.returncode

    def kill(self) -> None:
        """Kill the whole process group now (teardown after a failure)."""
        if self.proc.poll() is None:
            self.signal_group(signal.SIGKILL)
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                pass
        self.close_log()

    def close_log(self) -> None:
        if not self._fh.closed:
            self._fh.close()


# --------------------------------------------------------------------------- gains
def _design_sources_digest() -> str:
    h = hashlib.sha256()
    for p in sorted((ROOT / "design").rglob("*")):
        if p.is_file() and p.suffix in (".py", ".toml"):
            h.update(p.relative_to(ROOT).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def design_inputs(scenario) -> tuple[list[str], str]:
    """(``python -m design`` arguments, cache key material) for a scenario's gains.

    The design takes the scenario's airframe, sensor noise (mapped onto the measured channels
    by :func:`shared.scenario.measurement_noise_std`), each channel's refresh rate
    (:func:`shared.scenario.measurement_rates_hz`: the 50 Hz barometer and magnetometer of
    ``realistic``), disturbance matrix and disturbance process (kind, amplitude, rate,
    correlation time), the rates and the process for the companion's calibration, passed as
    arguments (design sits below plant_sim and reads no scenario); two scenarios that agree
    on those share the gains.
    """
    from shared.scenario import measurement_noise_std, measurement_rates_hz

    noise = measurement_noise_std(scenario)
    rates = measurement_rates_hz(scenario)
    R = [list(c) for c in scenario.disturbance.matrix]
    ds = scenario.disturbance
    process = {"kind": ds.kind, "amplitude": float(ds.amplitude), "rate_hz": int(ds.rate_hz),
               "correlation_time_s": float(ds.correlation_time_s)}
    airframe = scenario.airframe_name
    if airframe.endswith(".toml") and (Path(scenario.source).parent / airframe).is_file():
        airframe = str(Path(scenario.source).parent / airframe)   # relative to the scenario
    material = json.dumps([scenario.airframe.digest(), noise, R, process, rates],
                          sort_keys=True)
    args = ["--airframe", airframe,
            "--noise-std", ",".join(f"{k}={v!r}" for k, v in noise.items()),
            "--channel-rates", ",".join(f"{k}={v!r}" for k, v in rates.items()),
            "--disturbance-matrix", json.dumps(R), "--disturbance", json.dumps(process)]
    return args, material


def ensure_gains(scenario, run_dir: Path, gains: Path | None = None,
                 cache_dir: Path | None = None) -> Path:
    """Put a gains file at ``run_dir/gains.json`` and return its path.

    ``gains`` given: copied.  Otherwise ``python -m design`` is run (:func:`design_inputs`),
    unless ``cache_dir`` (default ``run_dir/../.gains-cache``) already holds a file for the
    same airframe, sensor noise, disturbance matrix and design sources.
    """
    airframe = scenario.airframe_name
    design_args, material = design_inputs(scenario)
    run_dir.mkdir(parents=True, exist_ok=True)
    dst = run_dir / "gains.json"
    if gains is not None:
        if not Path(gains).is_file():
            raise SitlError(f"gains file {gains} does not exist")
        shutil.copyfile(gains, dst)
        return dst
    cache_dir = cache_dir or run_dir.parent / ".gains-cache"
    key = hashlib.sha256((material + _design_sources_digest()).encode()).hexdigest()[:16]
    cached = cache_dir / f"{Path(airframe).stem}-{key}.json"
    if cached.is_file():
        log.info("gains: cached %s (airframe %s, digest %s)", cached, airframe, key)
    else:
        cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = cached.with_suffix(".tmp.json")
        argv = [sys.executable, "-m", "design", *design_args, "--out", str(tmp)]
        log.info("gains: designing for airframe %s (%s)", airframe, " ".join(argv[1:]))
        t0 = time.monotonic()
        try:
            r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True,
                               timeout=DESIGN_TIMEOUT_S)
        except subprocess.TimeoutExpired as exc:
            raise SitlError(f"design did not finish within {DESIGN_TIMEOUT_S:.0f} s") from exc
        (run_dir / "design.log").write_text(r.stdout + r.stderr)
        if r.returncode != 0 or not tmp.is_file():
            raise SitlError(f"design failed (exit {r.returncode}: "
                            f"{ {1: 'not certified', 2: 'bad input or infeasible'}.get(r.returncode, 'error')}); "
                            f"see {run_dir / 'design.log'}:\n{(r.stdout + r.stderr)[-1500:]}")
        tmp.replace(cached)
        log.info("gains: designed in %.1f s -> %s", time.monotonic() - t0, cached)
    shutil.copyfile(cached, dst)
    return dst


# --------------------------------------------------------------------------- Zenoh capture
#: Captured topic -> file in the run folder (one validated JSON payload per line).
CAPTURE_FILES: dict[str, str] = {"diagnosis": "diagnoses.jsonl", "residuals": "residuals.jsonl",
                                 "status": "status.jsonl"}

class ZenohCapture:
    """The runner's own Zenoh peer session: writes every payload of ``quadfdi/<vehicle>/*``.

    Diagnoses go to ``diagnoses.jsonl``, residuals to ``residuals.jsonl``, status to
    ``status.jsonl`` (one validated JSON object per line, in arrival order).  ``t_sim_s``
    is the latest simulation time seen (for the progress bar).
    """

    def __init__(self, vehicle: str, connect: list[str], out_dir: Path,
                 config_file: str | None = None) -> None:
        from companion import schema
        from companion.zenoh_io import ZenohSettings, build_config, loopback_endpoint
        import zenoh

        self.schema = schema
        self.vehicle = vehicle
        self._lock = threading.Lock()
        # Line-buffered: every payload reaches the file as it arrives (a few per second),
        # so a crash of any process leaves every captured line in it.
        self._files = {t: open(out_dir / f"{CAPTURE_FILES[t]}", "w", buffering=1)
                       for t in CAPTURE_FILES}
        self.counts = {t: 0 for t in self._files}
        self.invalid = 0
        self.t_sim_s: float | None = None
        self.last_rx = time.monotonic()
        self.first_status = threading.Event()
        self.first_diagnosis = threading.Event()
        self.link_lost = threading.Event()      # a link-lost diagnosis arrived
        self.listen = [loopback_endpoint()] if config_file is None else []
        settings = ZenohSettings(listen=self.listen, connect=list(connect),
                                 config_file=config_file)
        self.session = zenoh.open(build_config(settings))
        self.subscribers = [self.session.declare_subscriber(schema.key_expr(vehicle, t),
                                                            self._on_sample)
                            for t in CAPTURE_FILES]

    def _on_sample(self, sample: Any) -> None:
        try:
            _, topic = self.schema.topic_of(str(sample.key_expr))
            payload = self.schema.decode(sample.payload.to_bytes())
        except self.schema.SchemaError as exc:
            with self._lock:
                self.invalid += 1
            log.warning("Zenoh payload on %s rejected: %s", sample.key_expr, exc)
            return
        with self._lock:
            fh = self._files.get(topic)
            if fh is None or fh.closed:
                return
            fh.write(json.dumps(payload, separators=(",", ":")) + "\n")
            self.counts[topic] += 1
            self.last_rx = time.monotonic()
            t = payload.get("t_sim_s")
            if isinstance(t, (int, float)) and (self.t_sim_s is None or t > self.t_sim_s):
                self.t_sim_s = float(t)
        if topic == "status":
            self.first_status.set()
        elif topic == "diagnosis":
            self.first_diagnosis.set()
            if payload.get("state") == "link-lost":
                self.link_lost.set()

    def drain(self, quiet_s: float = 0.3, timeout_s: float = 2.0) -> None:
        """Return once no payload arrived for ``quiet_s`` (at most ``timeout_s``)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                idle = time.monotonic() - self.last_rx
            if idle >= quiet_s:
                return
            time.sleep(0.05)

    def flush(self) -> None:
        """Write what was captured so far to the files."""
        with self._lock:
            for fh in self._files.values():
                if not fh.closed:
                    fh.flush()

    def close(self) -> None:
        from companion.zenoh_io import close_quietly

        close_quietly([*self.subscribers, self.session])
        with self._lock:
            for fh in self._files.values():
                fh.close()


# --------------------------------------------------------------------------- the run
@dataclass
class SitlConfig:
    """Options of one SITL run (the CLI's options; times in s)."""

    scenario: str = "paper"
    run_dir: Path | None = None
    gains: Path | None = None
    realtime: bool = False
    speed: float = 1.0
    ftc: str = "on"
    duration_s: float | None = None
    seed: int | None = None
    vehicle: str = "quad1"
    zenoh_config: str | None = None
    timeout_s: float | None = None
    progress: bool = True
    figures: bool = True
    gcs: str | None = None
    companion_args: list[str] = field(default_factory=list)
    plant_args: list[str] = field(default_factory=list)
    detector: str = "gos"        # python -m companion --detector (companion.detectors)


def default_run_dir(scenario: str, root: Path = Path("runs")) -> Path:
    """``runs/<scenario>-<UTC stamp>`` (scenario stem when a file is given)."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    return root / f"{Path(scenario).stem}-{stamp}"


class SitlRun:
    """One plant + companion run.  Use as a context manager (teardown on any exit).

    After :meth:`start_companion`, :attr:`zenoh_endpoint` is the companion's listen
    endpoint (a test may connect its own subscriber there) and :attr:`udp_port` the
    MAVLink port.  :meth:`run` does everything: companion, capture, ``before_plant``
    hooks, plant, stop, and returns the wall time (s).
    """

    def __init__(self, cfg: SitlConfig) -> None:
        from shared.scenario import load_scenario

        self.cfg = cfg
        if cfg.ftc not in ("on", "off"):
            raise SitlError(f"--ftc must be on or off, not {cfg.ftc!r}")
        try:
            self.scenario = load_scenario(cfg.scenario).with_overrides(cfg.duration_s, cfg.seed)
        except Exception as exc:
            raise SitlError(f"scenario {cfg.scenario!r}: {exc}") from exc
        self.run_dir = Path(cfg.run_dir or default_run_dir(cfg.scenario))
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.udp_port = free_udp_port()
        # With a Zenoh config file both sessions use it as it is (a client of a router, or
        # peers that scout): the runner adds no endpoint of its own.
        self.zenoh_endpoint: str | None = (None if cfg.zenoh_config
                                           else f"tcp/{LOOPBACK}:{free_tcp_port()}")
        self.companion: Child | None = None
        self.plant: Child | None = None
        self.capture: ZenohCapture | None = None
        self.gains_path: Path | None = None
        self.wall_s: float | None = None
        self.exit_codes: dict[str, int | None] = {}

    # ------------------------------------------------------------------ steps
    def prepare_gains(self) -> Path:
        """Step 1 (see the module docstring)."""
        self.gains_path = ensure_gains(self.scenario,
                                       self.run_dir, self.cfg.gains)
        return self.gains_path

    def companion_argv(self) -> list[str]:
        assert self.gains_path is not None
        argv = [sys.executable, "-m", "companion", "--gains", str(self.gains_path.resolve()),
                "--scenario", self._scenario_arg(),
                "--mavlink", f"udpout:{LOOPBACK}:{self.udp_port}",
                "--vehicle", self.cfg.vehicle, "--ftc", self.cfg.ftc,
                *(["--zenoh-listen", self.zenoh_endpoint] if self.zenoh_endpoint else []),
                *[a for ep in (self.capture.listen if self.capture else [])
                  for a in ("--zenoh-connect", ep)],
                "--exit-after-silence-s", str(COMPANION_SILENCE_S),
                "--first-set-timeout-s", str(COMPANION_SILENCE_S),
                "--log-dir", str(self.run_dir.resolve())]
        if self.cfg.zenoh_config:
            argv += ["--zenoh-config", str(Path(self.cfg.zenoh_config).resolve())]
        argv.append("--realtime" if self.cfg.realtime else "--lockstep")
        if self.cfg.detector != "gos":
            argv += ["--detector", self.cfg.detector]
        return argv + list(self.cfg.companion_args)

    def plant_argv(self) -> list[str]:
        argv = [sys.executable, "-m", "plant_sim", "--scenario", self._scenario_arg(),
                "--mavlink", f"udpin:{LOOPBACK}:{self.udp_port}",
                "--log-dir", str(self.run_dir.resolve()),
                "--peer-timeout-s", str(PEER_TIMEOUT_S)]
        if self.cfg.realtime:
            argv += ["--realtime", "--speed", str(self.cfg.speed)]
        else:
            argv += ["--lockstep"]
        if self.cfg.duration_s is not None:
            argv += ["--duration-s", str(self.cfg.duration_s)]
        if self.cfg.seed is not None:
            argv += ["--seed", str(self.cfg.seed)]
        if self.cfg.gcs:
            argv += ["--gcs", self.cfg.gcs]
        return argv + list(self.cfg.plant_args)

    def _scenario_arg(self) -> str:
        p = Path(self.cfg.scenario)
        return str(p.resolve()) if p.suffix == ".toml" and p.exists() else self.cfg.scenario

    def start_companion(self) -> None:
        """Step 2 + 3: companion process, runner's Zenoh session, first status payload."""
        if self.gains_path is None:
            self.prepare_gains()
        # The capture listens first and the companion also connects to it, so the Zenoh link
        # comes up as soon as the companion's session opens (no connect-retry back-off).
        self.capture = ZenohCapture(self.cfg.vehicle,
                                    [self.zenoh_endpoint] if self.zenoh_endpoint else [],
                                    self.run_dir, self.cfg.zenoh_config)
        self.companion = Child("companion", self.companion_argv(), self.run_dir / "companion.log")
        log.info("companion pid %d, MAVLink udpout:%s:%d, Zenoh %s, FTC %s",
                 self.companion.pid, LOOPBACK, self.udp_port,
                 f"listen {self.zenoh_endpoint}" if self.zenoh_endpoint
                 else f"config {self.cfg.zenoh_config}", self.cfg.ftc)
        self._await(self.capture.first_status, COMPANION_READY_TIMEOUT_S,
                    "the companion's first Zenoh status payload", [self.companion])
        log.info("Zenoh capture connected to %s (listen %s)",
                 self.zenoh_endpoint or f"the companion through {self.cfg.zenoh_config}",
                 self.capture.listen)

    def start_plant(self) -> None:
        """Step 4."""
        self.plant = Child("plant", self.plant_argv(), self.run_dir / "plant.log")
        log.info("plant pid %d, scenario %s, %.1f s sim, %s", self.plant.pid, self.scenario.name,
                 self.scenario.duration_s, "real time" if self.cfg.realtime else "lockstep")

    def _await(self, event: threading.Event, timeout_s: float, what: str,
               watch: list[Child]) -> None:
        deadline = time.monotonic() + timeout_s
        while not event.wait(0.1):
            for ch in watch:
                rc = ch.poll()
                if rc is not None:
                    raise SitlError(f"{ch.name} exited (code {rc}) while waiting for {what}; "
                                    f"{ch.log_path}:\n{ch.tail()}")
            if time.monotonic() > deadline:
                raise SitlError(f"no {what} within {timeout_s:.0f} s; "
                                + "; ".join(f"{c.name} log {c.log_path}:\n{c.tail()}"
                                            for c in watch))

    def run_deadline_s(self) -> float:
        """Wall-time limit for the plant (s): ``--timeout-s``, else from the mode and duration."""
        if self.cfg.timeout_s is not None:
            return self.cfg.timeout_s
        d = self.scenario.duration_s
        if self.cfg.realtime:
            return d / self.cfg.speed + 60.0
        return LOCKSTEP_WALL_PER_SIM * d + 60.0

    def wait_plant(self) -> int:
        """Until the plant exits (progress bar on sim time); error on deadline/companion death."""
        assert self.plant is not None and self.companion is not None
        from tqdm import tqdm

        total = self.scenario.duration_s
        deadline = time.monotonic() + self.run_deadline_s()
        bar = tqdm(total=round(total, 3), unit="s", desc=f"{self.scenario.name} sim",
                   disable=not self.cfg.progress, leave=False, file=sys.stderr,
                   bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} s sim "
                              "[{elapsed} wall, {rate_fmt}]")
        try:
            while True:
                rc = self.plant.poll()
                t = self.capture.t_sim_s if self.capture else None
                if t is not None and t > bar.n:
                    bar.update(min(t, total) - bar.n)
                if rc is not None:
                    break
                crc = self.companion.poll()
                if crc is not None:
                    self._companion_died(t)
                if time.monotonic() > deadline:
                    raise SitlError(f"the plant did not finish {total:.1f} s of simulation "
                                    f"within {self.run_deadline_s():.0f} s wall (reached "
                                    f"t = {t} s); {self.plant.log_path}:\n{self.plant.tail()}")
                try:
                    self.plant.proc.wait(0.2)
                except subprocess.TimeoutExpired:
                    pass
        finally:
            bar.close()
        self.plant.close_log()
        self.exit_codes["plant"] = rc
        if rc != 0:
            # The companion is still running and writing its logs: let it see the link go
            # (it publishes link-lost after its link timeout), then stop it as at the end of
            # a run (SIGINT: it flushes companion.csv and writes its summary).
            if self.capture is not None:
                self.capture.link_lost.wait(LINK_LOST_WAIT_S)
            crc = self.stop_companion(check=False)
            how = self.plant.describe_exit() + (f": {PLANT_EXIT.get(rc, '?')}" if rc > 0 else "")
            raise SitlError(f"the plant died ({how}) before the end of the run; the "
                            f"companion was stopped "
                            f"(exit code {crc}); files: {self._file_report()}; "
                            f"{self.plant.log_path}:\n{self.plant.tail()}")
        return rc

    def _companion_died(self, t_sim: float | None) -> None:
        """The companion is gone before the plant finished: let the plant end on its own
        command timeout (it writes its logs), stop it gently if it does not, and report."""
        assert self.plant is not None and self.companion is not None
        self.exit_codes["companion"] = self.companion.poll()
        self.companion.close_log()
        log.error("the companion died (%s) at t = %s s sim; waiting for the plant to end "
                  "and write its logs", self.companion.describe_exit(), t_sim)
        prc = self.plant.stop(None, PLANT_STOP_TIMEOUT_S)
        self.exit_codes["plant"] = prc
        raise SitlError(f"the companion died ({self.companion.describe_exit()}) at t = {t_sim} "
                        f"s sim; the plant then ended ({self.plant.describe_exit()}); files: "
                        f"{self._file_report()}; {self.companion.log_path}:\n"
                        f"{self.companion.tail()}")

    def _file_report(self) -> str:
        """What each process left in the run folder: CSV rows (a torn last line, which a
        SIGKILL in the middle of a write can leave, is named), JSON lines, JSON files (bytes,
        ``partial`` when the writer was killed before its final write)."""
        if self.capture is not None:
            self.capture.flush()
        return ", ".join(f"{name} {what}" for name, what in file_report(self.run_dir).items())

    def stop_companion(self, check: bool = True) -> int | None:
        """Step 5: SIGINT, wait, escalate; error on an unclean exit (``check``)."""
        assert self.companion is not None
        rc = self.companion.stop(signal.SIGINT, COMPANION_STOP_TIMEOUT_S)
        self.exit_codes["companion"] = rc
        if self.capture is not None:
            self.capture.drain()
        if check and rc != 0:
            raise SitlError(f"the companion exited with code {rc} after SIGINT; "
                            f"{self.companion.log_path}:\n{self.companion.tail()}")
        return rc

    def run(self, before_plant: Sequence[Callable[["SitlRun"], None]] = ()) -> float:
        """Steps 1-5; returns the wall time of the run (s, plant start to companion stop)."""
        self.prepare_gains()
        from tools.compile import compile_all   # every kernel once, before either process
        compile_all(self.gains_path)
        try:
            self.start_companion()
            for hook in before_plant:
                hook(self)
            t0 = time.monotonic()
            self.start_plant()
            self.wait_plant()
            self.stop_companion()
            self.wall_s = time.monotonic() - t0
        finally:
            self.write_info()      # also after a failure: which process ended how
        return self.wall_s

    def write_info(self) -> Path:
        """run_info.json: what the runner did (scenario, FTC, endpoints, exit codes, wall time)."""
        info = {
            "schema": "quadfdi.tools.run_info", "version": 1,
            "scenario": self.scenario.name, "scenario_arg": self.cfg.scenario,
            "airframe": self.scenario.airframe_name, "duration_s": self.scenario.duration_s,
            "ftc": self.cfg.ftc, "mode": "realtime" if self.cfg.realtime else "lockstep",
            "speed": self.cfg.speed if self.cfg.realtime else None,
            "vehicle": self.cfg.vehicle, "udp_port": self.udp_port,
            "zenoh_endpoint": self.zenoh_endpoint,
            "zenoh_capture": dict(self.capture.counts, invalid=self.capture.invalid)
            if self.capture else None,
            "exit_codes": self.exit_codes, "wall_s": self.wall_s,
            "gains": str(self.gains_path) if self.gains_path else None,
            "companion_argv": self.companion.argv if self.companion else None,
            "plant_argv": self.plant.argv if self.plant else None,
        }
        path = self.run_dir / "run_info.json"
        path.write_text(json.dumps(info, indent=2) + "\n")
        return path

    # ------------------------------------------------------------------ teardown
    def close(self) -> None:
        """Kill whatever is still running (process groups), close the capture."""
        for ch in (self.plant, self.companion):
            if ch is not None and ch.poll() is None:
                # SIGINT first: both processes flush and close their logs on it; SIGTERM and
                # SIGKILL only if they do not exit (Child.stop escalates).
                log.warning("stopping %s (pid %d, process group)", ch.name, ch.pid)
                ch.stop(signal.SIGINT, 10.0)
            elif ch is not None:
                ch.close_log()
        if self.capture is not None:
            self.capture.close()
            self.capture = None

    def __enter__(self) -> "SitlRun":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- files left
#: What the processes write into a run folder, in the order the crash report names them.
RUN_FILES = ("truth.csv", "companion.csv", "diagnoses.jsonl", "run_meta.json",
             "link_stats.json", "summary.json", "companion_summary.json")


def file_report(run_dir: Path) -> dict[str, str]:
    """name -> what is in it: ``missing``; CSV ``N rows`` (header not counted) with
    ``+ a torn last line`` when the file does not end with a newline; JSON lines ``N lines``;
    JSON ``N bytes`` (``partial`` if it says so, ``unreadable`` if it does not parse)."""
    out: dict[str, str] = {}
    for name in RUN_FILES:
        f = Path(run_dir) / name
        if not f.exists():
            out[name] = "missing"
            continue
        data = f.read_bytes()
        n = data.count(b"\n")
        torn = bool(data) and not data.endswith(b"\n")
        if f.suffix == ".csv":
            out[name] = f"{max(n - 1, 0)} rows" + (" + a torn last line" if torn else "")
        elif f.suffix == ".jsonl":
            out[name] = f"{n} lines" + (" + a torn last line" if torn else "")
        else:
            try:
                partial = bool(json.loads(data).get("partial"))
            except (ValueError, AttributeError):
                out[name] = f"{len(data)} bytes, unreadable"
                continue
            out[name] = f"{len(data)} bytes" + (", partial" if partial else "")
    return out


# --------------------------------------------------------------------------- summary
def summarize_folder(run_dir: Path, wall_s: float | None = None) -> dict[str, Any]:
    """Metrics of a finished run folder (plus the Zenoh capture check); writes summary.json."""
    import numpy as np

    from tools import metrics, runlog

    run = runlog.load_run(run_dir)
    if wall_s is None:
        wall_s = run.info.get("wall_s")
    rec = run.records()
    tr = run.truth
    if "true_theta_rad" in tr and "true_phi_rad" in tr and len(tr["t_us"]):
        tilt = np.arccos(np.clip(np.cos(tr["true_theta_rad"]) * np.cos(tr["true_phi_rad"]),
                                 -1.0, 1.0))
        rec.tilt_rad = np.interp(rec.t_s, tr["t_us"] * 1e-6, tilt)
    summary = metrics.summarize(rec, wall_s=wall_s)
    cs = run.companion_summary or {}
    summary["ftc_fallbacks"] = cs.get("ftc_fallbacks")
    summary["scenario"] = run.meta.get("scenario", {}).get("name")
    summary["run_dir"] = str(run_dir)
    summary["zenoh"] = runlog.zenoh_check(run)
    summary["zenoh"]["companion_dropped"] = (run.companion_summary.get("zenoh") or {}).get("dropped")
    from tools.setpoints import run_setpoints
    summary["setpoints"] = run_setpoints(run.truth, run.meta)   # issue 16: from truth.csv
    summary = rounded(summary)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def rounded(obj: Any, digits: int = 4) -> Any:
    """A copy with every float rounded to ``digits`` decimals (times to 0.1 ms, RMSE to 0.1 mm)."""
    if isinstance(obj, float):
        return round(obj, digits)
    if isinstance(obj, dict):
        return {k: rounded(v, digits) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [rounded(v, digits) for v in obj]
    return obj


def _f(v: Any, nd: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def format_summary(s: dict[str, Any]) -> str:
    """Human-readable table of one summary (what the CLI prints without --json)."""
    ms = s["metric_settings"]
    lines = [f"run {s.get('run_dir')}  scenario {s.get('scenario')}  FTC {s['ftc']}  "
             f"sim {_f(s['sim_s'], 2)} s  wall {_f(s['wall_s'], 1)} s", "", "faults:"]
    hdr = ("sensor", "kind", "onset s", "end s", "detected s", "delay s", "isolated",
           "correct", "cleared s")
    rows = [[f["sensor"], f["kind"], _f(f["onset_s"], 2), _f(f["end_s"], 2),
             _f(f["detected_s"], 3), _f(f["detection_delay_s"], 3), _f(f["isolated_sensor"]),
             _f(f["correct"]), _f(f["cleared_s"], 3)] for f in s["faults"]]
    lines += _table(hdr, rows) if rows else ["  none injected"]
    lines += ["", f"false alarms (after the {ms['convergence_s']:.1f} s convergence window, "
                  f"{ms['grace_s']:.1f} s grace after each fault):"]
    fa = s["false_alarms"]
    lines += _table(("t s", "state", "sensor", "duration s"),
                    [[_f(a["t_s"], 3), a["state"], _f(a["sensor"]), _f(a["duration_s"], 3)]
                     for a in fa]) if fa else ["  none"]
    w = s["tracking_window_s"]
    r = s["tracking_rmse"]
    lines += ["", f"tracking RMSE (reference - true) over [{w[0]:.1f}, {w[1]:.1f}] s: "
                  f"x {_f(r['x'])} m, y {_f(r['y'])} m, z {_f(r['z'])} m, psi {_f(r['psi'])} rad"]
    rf = s.get("tracking_rmse_fault_free")
    if rf and s["faults"]:
        ivs = ", ".join(f"[{a:.1f}, {b:.1f}]" for a, b in s["tracking_fault_free_intervals_s"])
        lines.append(f"  fault-free intervals {ivs} s: x {_f(rf['x'])} m, y {_f(rf['y'])} m, "
                     f"z {_f(rf['z'])} m, psi {_f(rf['psi'])} rad")
    for t in s["tracking_rmse_faulty_axis"]:
        val = t["rmse"] if not isinstance(t["rmse"], dict) else ", ".join(
            f"{k} {_f(v)}" for k, v in t["rmse"].items())
        settled = ""
        if t.get("settled_window_s") and not isinstance(t.get("rmse_settled"), dict):
            a, b = t["settled_window_s"]
            settled = f"; from isolation + {ms.get('ftc_settle_s', 0):.1f} s [{a:.1f}, {b:.1f}] s: " \
                      f"{_f(t['rmse_settled'])} {t['unit']}"
        lines.append(f"  during the {t['sensor']} {t['kind']} fault [{t['onset_s']:.1f}, "
                     f"{t['end_s']:.1f}] s, axis {t['axis']}, FTC {t['ftc']}: "
                     f"{_f(val) if not isinstance(val, str) else val} {t['unit']}{settled}")
    from tools.setpoints import format_setpoints
    lines += format_setpoints(s.get("setpoints") or {})
    loc = s.get("loss_of_control") or {}
    if loc:
        lines += ["", (f"LOSS OF CONTROL at {_f(loc['t_s'], 3)} s (companion diagnosis "
                       f"{_f(loc['diagnosed_s'], 3)} s)" if loc.get("lost") else
                       "control kept") +
                  f": max tilt {_f(loc.get('max_tilt_deg'), 1)} deg (bound "
                  f"{_f(loc.get('tilt_bound_deg'), 0)}), max position error "
                  f"{_f(loc.get('max_position_error_m'), 2)} m (bound "
                  f"{_f(loc.get('position_bound_m'), 0)}); FTC fall-backs "
                  f"{_f(s.get('ftc_fallbacks'))}"]
    lp = s["loop"]
    lines += ["", f"loop: companion compute median {_f(lp['median_ms'])} ms, p99 "
                  f"{_f(lp['p99_ms'])} ms; plant ticks without a fresh command: "
                  f"{_f(lp['dropped'])}"]
    z = s.get("zenoh")
    if z:
        lines.append(f"zenoh: {z['received']} diagnoses captured ({z['changes_received']} "
                     f"changes; {z['changes_logged']} in companion.csv, {z['missing_count']} "
                     f"not captured); companion queue drops {_f(z.get('companion_dropped'))}")
    return "\n".join(lines)


def _table(hdr: Sequence[str], rows: list[list[str]]) -> list[str]:
    w = [max(len(str(h)), *(len(str(r[i])) for r in rows)) for i, h in enumerate(hdr)]
    fmt = "  " + "  ".join(f"{{:<{x}}}" for x in w)
    return [fmt.format(*hdr)] + [fmt.format(*map(str, r)) for r in rows]


def format_compare(off: dict[str, Any], on: dict[str, Any]) -> str:
    """Side-by-side tracking figures of an FTC off / on pair of runs."""
    lines = ["tracking, FTC off vs on (RMSE of reference - true):",
             f"  {'window':<40} {'axis':<5} {'FTC off':>10} {'FTC on':>10}"]
    w = off["tracking_window_s"]
    for ax in ("x", "y", "z", "psi"):
        lines.append(f"  {f'[{w[0]:.1f}, {w[1]:.1f}] s (whole run)':<40} {ax:<5} "
                     f"{_f(off['tracking_rmse'][ax]):>10} {_f(on['tracking_rmse'][ax]):>10}")
    for a, b in zip(off["tracking_rmse_faulty_axis"], on["tracking_rmse_faulty_axis"]):
        label = f"{a['sensor']} {a['kind']} [{a['onset_s']:.1f}, {a['end_s']:.1f}] s"
        va = a["rmse"] if not isinstance(a["rmse"], dict) else None
        vb = b["rmse"] if not isinstance(b["rmse"], dict) else None
        lines.append(f"  {label:<40} {str(a['axis']):<5} {_f(va):>10} {_f(vb):>10}")
        sa, sb = a.get("rmse_settled"), b.get("rmse_settled")
        if not isinstance(sa, dict) and not isinstance(sb, dict) and (sa or sb) is not None:
            lines.append(f"  {'  same, from isolation + settling':<40} {str(a['axis']):<5} "
                         f"{_f(sa):>10} {_f(sb):>10}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m tools.sitl",
        description="Run plant_sim and companion as two processes over loopback UDP "
                    "(lockstep by default), capture the Zenoh diagnoses, and write a run "
                    "folder with both logs, the .tlog, diagnoses.jsonl, the paper's figures "
                    "and summary.json.",
        epilog="Exit status: 0 run complete, 1 the run failed (message says which step), "
               "2 bad option, 3 the vehicle lost control (true tilt beyond 80 deg, position "
               "off the reference by more than 20 m, or the companion's loss-of-control "
               "diagnosis; with --compare-ftc: in the FTC-on run).  Metric definitions: "
               "tools/metrics.py; files: tools/README.md.")
    p.add_argument("--scenario", default="paper",
                   help="built-in scenario name or TOML file (default: paper)")
    p.add_argument("--out", type=Path, help="run folder (default runs/<scenario>-<UTC stamp>)")
    p.add_argument("--detector", choices=DETECTORS, default="gos",
                   help="the companion's fault detector (python -m companion --detector)")
    p.add_argument("--gains", type=Path, help="gains file; default: run `python -m design` for "
                                              "the scenario's airframe (cached next to the run "
                                              "folder in .gains-cache)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="realtime", action="store_false",
                      help="the plant waits for every command (default)")
    mode.add_argument("--realtime", dest="realtime", action="store_true",
                      help="the plant runs on the wall clock (see --speed)")
    p.set_defaults(realtime=False)
    p.add_argument("--speed", type=float, default=1.0,
                   help="real time only: simulation speed, multiple of the wall clock")
    p.add_argument("--ftc", choices=("on", "off"), default="on",
                   help="fault-tolerant control of the companion (default on)")
    p.add_argument("--compare-ftc", action="store_true",
                   help="run the scenario twice, FTC off and on (sub-folders ftc-off, ftc-on), "
                        "and compare the tracking")
    p.add_argument("--with-fault-free", metavar="SCENARIO", nargs="?", const="paper-fault-free",
                   help="also run a fault-free scenario (default paper-fault-free) into "
                        "<out>/fault-free for Fig. 5")
    p.add_argument("--duration-s", type=float, help="override the scenario duration (s)")
    p.add_argument("--seed", type=int, help="override the scenario seed")
    p.add_argument("--vehicle", default="quad1", help="Zenoh vehicle id (default quad1)")
    p.add_argument("--zenoh-config", help="Zenoh JSON5 config for the companion and the capture "
                                          "(default: loopback peer, multicast scouting off)")
    p.add_argument("--gcs", help="plant's ground-station output, e.g. udpout:127.0.0.1:14550")
    p.add_argument("--timeout-s", type=float,
                   help="wall-time limit of the plant run (default: 6 s per simulated s + "
                        "60 s in lockstep, duration/speed + 60 s in real time)")
    p.add_argument("--no-figures", action="store_true", help="do not draw the figures")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true",
                   help="print the summary as one JSON object instead of a table")
    p.add_argument("--design-only", action="store_true",
                   help="only design (or find cached) the scenario's gains, print the gains "
                        "file's path and exit")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    return p


def run_one(cfg: SitlConfig, before_plant: Sequence[Callable[[SitlRun], None]] = ()
            ) -> dict[str, Any]:
    """One full run (gains, both processes, capture, metrics, figures); returns the summary."""
    with SitlRun(cfg) as run:
        wall = run.run(before_plant)
    summary = summarize_folder(run.run_dir, wall)
    if cfg.figures:
        from tools import plot
        try:
            plot.plot_run_folder(run.run_dir)
        except Exception as exc:  # a figure must never lose the run
            log.error("figures failed: %s", exc, exc_info=log.isEnabledFor(logging.DEBUG))
    log.info("run folder %s (%.1f s wall)", run.run_dir, wall)
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper()),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.speed <= 0:
        log.error("--speed must be positive")
        return 2
    if args.zenoh_config is not None and not Path(args.zenoh_config).is_file():
        log.error("--zenoh-config %s: no such file", args.zenoh_config)
        return 2
    out = args.out or default_run_dir(args.scenario)
    base = dict(scenario=args.scenario, gains=args.gains, realtime=args.realtime,
                speed=args.speed, duration_s=args.duration_s, seed=args.seed,
                vehicle=args.vehicle, zenoh_config=args.zenoh_config,
                timeout_s=args.timeout_s, progress=not args.no_progress, gcs=args.gcs,
                detector=args.detector)
    from tools import metrics
    try:
        if args.design_only:
            cfg = SitlConfig(**base, ftc=args.ftc, run_dir=out, figures=False)
            print(cfg.gains or _gains_for(out, cfg))
            return 0
        if args.with_fault_free:
            ff = SitlConfig(**{**base, "scenario": args.with_fault_free},
                            run_dir=out / "fault-free", figures=False)
            ff.gains = ff.gains or _gains_for(out, ff)
            run_one(ff)
            base["gains"] = base["gains"] or ff.gains
        if args.compare_ftc:
            summaries = {}
            for ftc in ("off", "on"):
                cfg = SitlConfig(**base, ftc=ftc, run_dir=out / f"ftc-{ftc}",
                                 figures=not args.no_figures)
                if cfg.gains is None:
                    cfg.gains = base["gains"] = _gains_for(out, cfg)
                summaries[ftc] = run_one(cfg)
            combined = {"compare_ftc": True, "run_dir": str(out), "off": summaries["off"],
                        "on": summaries["on"]}
            (out / "summary.json").write_text(json.dumps(combined, indent=2) + "\n")
            if not args.no_figures:
                from tools import plot
                plot.plot_run_folder(out)
            if args.json:
                print(json.dumps(combined))
            else:
                print(format_summary(summaries["off"]))
                print()
                print(format_summary(summaries["on"]))
                print()
                print(format_compare(summaries["off"], summaries["on"]))
            if (summaries["on"].get("loss_of_control") or {}).get("lost"):
                log.error("the vehicle lost control with FTC on: exit %d",
                          metrics.LOSS_OF_CONTROL_EXIT)
                return metrics.LOSS_OF_CONTROL_EXIT
        else:
            cfg = SitlConfig(**base, ftc=args.ftc, run_dir=out, figures=not args.no_figures)
            s = run_one(cfg)
            print(json.dumps(s) if args.json else format_summary(s))
            if (s.get("loss_of_control") or {}).get("lost"):
                log.error("the vehicle lost control (loss-of-control at %s s): exit %d",
                          s["loss_of_control"]["t_s"], metrics.LOSS_OF_CONTROL_EXIT)
                return metrics.LOSS_OF_CONTROL_EXIT
    except SitlError as exc:
        log.error("%s", exc)
        return 1
    except KeyboardInterrupt:
        log.error("interrupted; children stopped")
        return 1
    return 0


def _gains_for(out: Path, cfg: SitlConfig) -> Path:
    """Design (or reuse cached) gains once for a multi-run invocation: ``<out>/gains.json``."""
    from shared.scenario import load_scenario

    sc = load_scenario(cfg.scenario)
    return ensure_gains(sc, out, None,
                        cache_dir=out.parent / ".gains-cache")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
