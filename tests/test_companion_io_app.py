"""Companion main loop over real UDP sockets, against a scripted mini plant.

The mini plant (in the test thread) listens like plant_sim (``udpin``), waits for the
companion's HEARTBEAT, then sends ticks of hand-made packets and collects the answers.  The
core is either a scripted stand-in (I/O behaviour: link loss, STATUSTEXT, logs) or the real
numerical core with the test-scaffolding gains (wiring).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion.app import AppConfig, CompanionApp, StepResult, build_app
from companion.assembly import Assembler, AssemblyConfig, RejectCounters
from companion.link import MavlinkEndpoint, new_mavlink
from design.conventions import N_STATE
from test_companion_io import TRUTH, Plant
from shared.net import free_udp_port

ROOT = Path(__file__).resolve().parents[1]


class MiniPlant:
    """UDP plant stand-in: ``udpin`` socket, decodes what the companion sends."""

    def __init__(self, key: bytes | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.sock.settimeout(0.05)
        self.packer = Plant(key=key)
        self.parser = new_mavlink(None, 1, 1, key)
        self.peer: tuple[str, int] | None = None
        self.received: list = []

    def recv(self, timeout_s: float = 2.0, want: str | None = None):
        """Next message (of type ``want``) from the companion, or None at timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data, addr = self.sock.recvfrom(4096)
            except socket.timeout:
                continue
            self.peer = addr
            for m in self.parser.parse_buffer(data) or []:
                self.received.append(m)
                if want is None or m.get_type() == want:
                    return m
        return None

    def send(self, datagrams) -> None:
        assert self.peer is not None, "companion has not announced itself"
        for d in datagrams:
            self.sock.sendto(d, self.peer)

    def tick(self, t_ms: int, truth=TRUTH):
        self.send(self.packer.tick(t_ms, truth))
        return self.recv(2.0, want="HIL_ACTUATOR_CONTROLS")

    def close(self) -> None:
        self.sock.close()


class ScriptedCore:
    """Stand-in core: state from a script of (t_from_s, state, sensor)."""

    observer_names = ("nominal", "no_x", "no_y", "no_z", "no_psi")
    monitored_sensors = ("x", "y", "z", "psi")

    def __init__(self, script=((0.0, "nominal", None),)) -> None:
        self.script = script
        self.resets: list = []
        self.link_lost_calls: list[bool] = []
        self.propagated = 0
        self.steps = 0

    def reset(self, x0) -> None:
        self.resets.append(x0)

    def set_link_lost(self, lost: bool) -> None:
        self.link_lost_calls.append(lost)

    def step(self, t_s, y, valid, reference, invalid_sensors) -> StepResult:
        self.steps += 1
        state, sensor = "nominal", None
        for t0, st, se in self.script:
            if t_s >= t0:
                state, sensor = st, se
        if invalid_sensors:
            state, sensor = "sensor-invalid", invalid_sensors[0]
        source = f"no_{sensor}" if state == "isolated" else "nominal"
        n = len(self.observer_names)
        return StepResult(
            xhat_source=np.zeros(N_STATE), xhat_nominal=np.zeros(N_STATE),
            residual_norm=np.full(n, 0.5), statistic=np.full(n, 0.4),
            threshold=np.array([np.nan, 2.0, 2.0, 2.0, 2.0]), state=state, sensor=sensor,
            onset_t_s=None if state == "nominal" else 0.1,
            signature={s: state != "nominal" and s != sensor for s in self.monitored_sensors},
            candidates=(sensor,) if sensor else (), source=source,
            U=np.array([6.867, 0.0, 0.0, 0.0]), motors=np.full(4, 0.3), saturated=False,
            du=np.zeros(4))

    def propagate(self, du) -> None:
        self.propagated += 1


class RecordingPublisher:
    def __init__(self) -> None:
        self.items: list[tuple[str, dict]] = []

    def publish(self, topic, payload) -> None:
        self.items.append((topic, payload))

    def counters(self) -> dict:
        return {"enqueued": len(self.items)}

    def close(self, timeout_s: float = 2.0) -> None:
        pass

    def of(self, topic: str) -> list[dict]:
        return [p for t, p in self.items if t == topic]


def make_app(tmp_path: Path, plant: MiniPlant, core, **cfg_kw) -> CompanionApp:
    cfg = AppConfig(gains_path=Path("unused.json"), mavlink_url=f"udpout:127.0.0.1:{plant.port}",
                    zenoh=None, log_dir=tmp_path, **cfg_kw)
    counters = RejectCounters()
    asm = Assembler(AssemblyConfig(sensor_timeout_s=cfg.sensor_timeout_s), counters)
    link = MavlinkEndpoint(cfg.mavlink_url, counters)
    return CompanionApp(cfg, core, link, RecordingPublisher(), asm, counters,
                        reference=None, x0=None)


def start(app: CompanionApp) -> threading.Thread:
    th = threading.Thread(target=app.run, daemon=True)
    th.start()
    return th


def stop(app: CompanionApp, th: threading.Thread) -> dict:
    app.request_stop("test")
    th.join(5.0)
    assert not th.is_alive()
    return app.close()


def fly_ten_ticks(plant: MiniPlant) -> None:
    """The companion announced itself, then answered ticks at 4 .. 40 ms."""
    assert plant.recv(3.0, want="HEARTBEAT") is not None
    for k in range(1, 11):
        assert plant.tick(4 * k) is not None


# --------------------------------------------------------------------------- I/O behaviour
def test_heartbeat_first_then_every_tick_answered_in_lockstep(tmp_path):
    plant = MiniPlant()
    core = ScriptedCore()
    app = make_app(tmp_path, plant, core)
    th = start(app)
    try:
        hb = plant.recv(3.0, want="HEARTBEAT")
        assert hb is not None
        assert plant.received[0].get_type() == "HEARTBEAT"   # announces itself first
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 191)
        assert hb.type == 18  # MAV_TYPE_ONBOARD_CONTROLLER
        for k in range(1, 101):
            ans = plant.tick(4 * k)
            assert ans is not None, f"tick {k} not answered"
            assert ans.time_usec == 4000 * k
            assert ans.flags & 1 == 1 and ans.mode == 0
            assert ans.controls[:4] == pytest.approx([0.3] * 4)
            assert ans.controls[4:] == [0.0] * 12
    finally:
        summary = stop(app, th)
        plant.close()
    assert core.propagated == 100           # after each answer: bank.propagate(du)
    assert summary["steps"] == 100 and summary["rejected_total"] == 0
    assert summary["loop_timing"]["compute_median_ms"] is not None


def test_realtime_flag_and_garbage_between_ticks(tmp_path):
    plant = MiniPlant()
    app = make_app(tmp_path, plant, ScriptedCore(), lockstep=False)
    th = start(app)
    try:
        assert plant.recv(3.0, want="HEARTBEAT") is not None
        rng = np.random.default_rng(3)
        for k in range(1, 21):
            plant.send([rng.integers(0, 256, 64, dtype=np.uint8).tobytes()])
            ans = plant.tick(4 * k)
            assert ans is not None and ans.flags & 1 == 0
    finally:
        summary = stop(app, th)
        plant.close()
    assert summary["rejected"]["parse_error"] >= 20
    assert summary["steps"] == 20


def test_statustext_on_every_diagnosis_change(tmp_path):
    plant = MiniPlant()
    core = ScriptedCore(((0.0, "nominal", None), (0.012, "detected", None),
                         (0.02, "isolated", "y"),
                         (0.04, "ambiguous", None), (0.06, "nominal", None)))
    app = make_app(tmp_path, plant, core)
    th = start(app)
    try:
        assert plant.recv(3.0, want="HEARTBEAT") is not None
        for k in range(1, 21):
            assert plant.tick(4 * k) is not None
        time.sleep(0.1)
        plant.recv(0.2)
    finally:
        stop(app, th)
        plant.close()
    texts = [(m.severity, m.text) for m in plant.received if m.get_type() == "STATUSTEXT"]
    assert texts == [(5, "quadfdi: fault detected, isolating"),
                     (4, "quadfdi: sensor y isolated, FTC no_y"),
                     (2, "quadfdi: fault detected, ambiguous signature"),
                     (6, "quadfdi: fault cleared, nominal")]
    diag = app.pub.of("diagnosis")
    assert [d["state"] for d in diag if d["reason"] == "change"] == [
        "nominal", "detected", "isolated", "ambiguous", "nominal"]


def test_link_loss_then_resume_reinitialises_after_a_long_gap(tmp_path):
    plant = MiniPlant()
    core = ScriptedCore()
    app = make_app(tmp_path, plant, core, link_timeout_s=0.3, reinit_gap_s=0.5)
    th = start(app)
    try:
        fly_ten_ticks(plant)
        time.sleep(0.8)                      # plant silent: link lost
        assert app.link_state == "lost"
        lost = [d for d in app.pub.of("diagnosis") if d["state"] == "link-lost"]
        assert lost and lost[0]["reason"] == "change"
        assert core.link_lost_calls == [True]
        # The plant comes back 2 s later in sensor time: answered, bank re-initialised.
        assert plant.tick(2040) is not None
        assert app.link_state == "up" and core.resets == [None]
        assert core.link_lost_calls == [True, False]
        # Restarted plant (time back at 0) after another loss is accepted too.
        time.sleep(0.8)
        assert plant.tick(4) is not None
        assert len(core.resets) == 2
    finally:
        summary = stop(app, th)
        plant.close()
    events = [e["event"] for e in summary["link_events"]]
    assert events == ["lost", "restored", "lost", "restored"]
    status = app.pub.of("status")
    assert any(s["link"]["state"] == "lost" for s in status)


def test_run_complete_heartbeat_ends_the_run_without_link_lost(tmp_path):
    """HEARTBEAT MAV_STATE_POWEROFF (the plant's "run complete") then silence: no link-lost
    alarm; a new run from t = 0 starts the observers again from the initial estimate."""
    from pymavlink.dialects.v20 import common as mavlink2

    plant = MiniPlant()
    core = ScriptedCore()
    app = make_app(tmp_path, plant, core, link_timeout_s=0.3, reinit_gap_s=0.5)
    th = start(app)
    try:
        fly_ten_ticks(plant)
        m = plant.packer.mav
        plant.send([plant.packer.pack(m.heartbeat_encode(
            mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_GENERIC, 0, 0,
            mavlink2.MAV_STATE_POWEROFF))])
        time.sleep(0.8)                      # silent after "run complete": not a lost link
        assert app.link_state == "waiting"
        assert not [d for d in app.pub.of("diagnosis") if d["state"] == "link-lost"]
        assert core.link_lost_calls == []
        assert plant.tick(4) is not None     # the next run, stamps from 0 again
        assert app.link_state == "up" and core.resets == [None]   # x0 None in make_app
        time.sleep(0.8)                      # silent without "run complete": lost
        assert app.link_state == "lost"
    finally:
        summary = stop(app, th)
        plant.close()
    assert [e["event"] for e in summary["link_events"]] == ["ended", "lost"]


def test_stopped_attitude_gives_sensor_invalid(tmp_path):
    plant = MiniPlant()
    app = make_app(tmp_path, plant, ScriptedCore(), sensor_timeout_s=0.05)
    th = start(app)
    try:
        assert plant.recv(3.0, want="HEARTBEAT") is not None
        for k in range(1, 41):
            msgs = plant.packer.tick(4 * k, TRUTH)
            if k > 10:
                msgs = [msgs[0], msgs[2], msgs[3]]   # ATTITUDE stops
            plant.send(msgs)
            assert plant.recv(2.0, want="HIL_ACTUATOR_CONTROLS") is not None
    finally:
        stop(app, th)
        plant.close()
    changes = [(d["state"], d["sensor"]) for d in app.pub.of("diagnosis")
               if d["reason"] == "change"]
    assert changes[0] == ("nominal", None)
    assert changes[-1][0] == "sensor-invalid" and changes[-1][1] in ("psi", "attitude")
    # psi_mag needs a recent attitude to tilt-compensate with, so mag follows.
    last = app.pub.of("diagnosis")[-1]
    assert {"psi", "attitude", "mag"} <= set(last["invalid_sensors"])


def test_step_log_and_summary_columns(tmp_path):
    plant = MiniPlant()
    app = make_app(tmp_path, plant, ScriptedCore())
    th = start(app)
    try:
        assert plant.recv(3.0, want="HEARTBEAT") is not None
        for k in range(1, 26):
            assert plant.tick(4 * k) is not None
    finally:
        stop(app, th)
        plant.close()
    with open(tmp_path / "companion.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 25
    readme = (ROOT / "companion" / "README.md").read_text()
    for col in rows[0]:
        stem = col.split("_")[0] if col.startswith(("xhat_", "xnom_", "y_", "res_", "stat_",
                                                    "thr_")) else col
        assert f"`{stem}" in readme, f"column {col} not documented in companion/README.md"
    r = rows[-1]
    assert float(r["t_s"]) == pytest.approx(0.1) and int(r["t_us"]) == 100000
    assert r["state"] == "nominal" and r["source"] == "nominal"
    assert int(r["valid_mask"]) == (1 << 14) - 1
    assert r["thr_nominal"] == "" and float(r["thr_no_x"]) == 2.0
    assert float(r["y_x"]) == pytest.approx(TRUTH["pos"][0], abs=1e-5)
    s = json.loads((tmp_path / "companion_summary.json").read_text())
    for k in ("rejected", "loop_timing", "steps", "diagnoses", "link_events", "stop_reason"):
        assert k in s
    assert s["loop_timing"]["compute_p99_ms"] >= s["loop_timing"]["compute_median_ms"]


def test_signed_link_answers_signed_plant_and_rejects_unsigned(tmp_path):
    from companion.link import write_signing_key

    key = write_signing_key(tmp_path / "k.key")
    plant = MiniPlant(key=key)
    cfg = AppConfig(gains_path=Path("unused"), mavlink_url=f"udpout:127.0.0.1:{plant.port}",
                    zenoh=None, signing_key_file=tmp_path / "k.key")
    counters = RejectCounters()
    app = CompanionApp(cfg, ScriptedCore(), MavlinkEndpoint(cfg.mavlink_url, counters, key),
                       RecordingPublisher(), Assembler(None, counters), counters, None, None)
    th = start(app)
    try:
        hb = plant.recv(3.0, want="HEARTBEAT")
        assert hb is not None and hb._signed        # our own output is signed
        plant.send(Plant().tick(4, TRUTH))          # unsigned: dropped
        assert plant.recv(0.5, want="HIL_ACTUATOR_CONTROLS") is None
        ans = plant.tick(8)                          # signed: answered
        assert ans is not None and ans.time_usec == 8000
    finally:
        summary = stop(app, th)
        plant.close()
    assert summary["rejected"]["unsigned"] == 4


# --------------------------------------------------------------------------- real core
def fixture_gains_file(tmp_path: Path) -> Path:
    """The test-scaffolding gains saved to a file (skip if the scaffolding is out of date).

    ``QUADFDI_TEST_GAINS=path`` uses that gains file instead (e.g. a real design output).
    """
    if os.environ.get("QUADFDI_TEST_GAINS"):
        return Path(os.environ["QUADFDI_TEST_GAINS"])
    try:
        from _fixture_gains import build_fixture_gains
        from design.gains import save
        g = build_fixture_gains()
    except Exception as exc:  # the scaffolding follows design.gains; say why we skip
        pytest.skip(f"tests/_fixture_gains.py cannot build a gain set now: {exc!r}")
    return save(g, tmp_path / "fixture_gains.json")


def hover_truth(x0):
    return {"pos": tuple(x0[:3]), "vel": (0.0, 0.0, 0.0), "psi": x0[3], "theta": 0.0,
            "phi": 0.0, "rates": (0.0, 0.0, 0.0)}


def test_real_core_answers_every_tick_near_hover(tmp_path):
    gains = fixture_gains_file(tmp_path)
    plant = MiniPlant()
    cfg = AppConfig(gains_path=gains, scenario="paper-fault-free", zenoh=None,
                    mavlink_url=f"udpout:127.0.0.1:{plant.port}", log_dir=tmp_path / "log")
    app = build_app(cfg)
    th = start(app)
    x0 = [0.2, 0.3, 0.0, 0.0]   # hold the scenario's initial estimate: the loop is at rest
    try:
        assert plant.recv(5.0, want="HEARTBEAT") is not None
        for k in range(1, 126):
            ans = plant.tick(4 * k, hover_truth(x0))
            assert ans is not None and ans.time_usec == 4000 * k
            # The paper airframe ignores saturation, so commands may leave [0, 1].
            assert all(np.isfinite(ans.controls[:4]))
    finally:
        summary = stop(app, th)
        plant.close()
    assert summary["steps"] == 125
    hover = 0.7 * 9.81 / 4
    # Near hover trim at the first step (integrator reset at the estimate).
    with open(tmp_path / "log" / "companion.csv") as f:
        first = next(csv.DictReader(f))
    assert float(first["U1"]) == pytest.approx(4 * hover, rel=0.2)


# --------------------------------------------------------------------------- CLI
def run_cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def test_cli_help_and_usage_errors(tmp_path):
    r = run_cli("--help")
    assert r.returncode == 0
    for opt in ("--gains", "--scenario", "--vehicle", "--mavlink", "--zenoh-config",
                "--zenoh-listen", "--zenoh-connect", "--no-zenoh", "--ftc", "--log-dir",
                "--signing-key", "--lockstep", "--realtime", "--max-duration-s",
                "--exit-after-silence-s", "--setpoint", "--log-json"):
        assert opt in r.stdout, opt
    r = run_cli("--gains", str(tmp_path / "missing.json"), "--no-zenoh")
    assert r.returncode == 2 and "gains file not found" in r.stderr
    r = run_cli("--gains", "x.json", "--setpoint", "1,2,3")
    assert r.returncode == 2 and "4 comma-separated" in r.stderr


def test_cli_exits_without_a_plant_and_on_sigterm_with_a_summary(tmp_path):
    gains = fixture_gains_file(tmp_path)
    port = free_udp_port()
    r = run_cli("--gains", str(gains), "--no-zenoh", "--mavlink", f"udpout:127.0.0.1:{port}",
                "--first-set-timeout-s", "0.5", "--log-dir", str(tmp_path / "a"), "--log-json")
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "a" / "companion_summary.json").read_text())
    assert s["stop_reason"].startswith("no measurement set within 0.5 s of start")
    assert all(json.loads(line)["level"] for line in r.stderr.splitlines() if line.strip())
    # --exit-after-silence-s counts from the last set only: with no plant yet, a companion
    # told to leave after 0.2 s of silence is still waiting 1 s later (a plant that starts
    # slower than the companion must still find its peer), and stops on SIGTERM.
    p = subprocess.Popen([sys.executable, "-m", "companion", "--gains", str(gains),
                          "--no-zenoh", "--mavlink", f"udpout:127.0.0.1:{port}",
                          "--exit-after-silence-s", "0.2",
                          "--log-dir", str(tmp_path / "b")], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # wait until it runs (thresholds calibrated)
            if (tmp_path / "b" / "companion.csv").exists():
                break
            time.sleep(0.1)
        time.sleep(1.0)
        assert p.poll() is None, p.communicate(timeout=10)[1][-2000:]
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    s = json.loads((tmp_path / "b" / "companion_summary.json").read_text())
    assert s["stop_reason"] == "SIGTERM"



def test_reference_priority_zenoh_over_cli_over_hold(tmp_path):
    from companion.app import ReferenceSchedule
    from companion.assembly import MeasurementSet
    from companion.zenoh_io import LatestValue

    plant = MiniPlant()
    app = make_app(tmp_path, plant, ScriptedCore())
    y = np.zeros(14)
    y[:4] = (1.0, 2.0, 3.0, 0.5)
    ms = MeasurementSet(t_us=4000, t_s=0.004, key_ms=4, y=y, valid=np.ones(14, bool),
                        messages=(), closed_by="marker")
    assert app._reference(ms).tolist() == [1.0, 2.0, 3.0, 0.5]   # hold the first measured
    app.reference = ReferenceSchedule([(0.0, 0, 0, 1, 0), (5.0, 1, 1, 2, 0.3)])
    assert app._reference(ms).tolist() == [0, 0, 1, 0]
    ms.t_s = 6.0
    assert app._reference(ms).tolist() == [1, 1, 2, 0.3]
    app.zenoh_setpoint = LatestValue()
    app.zenoh_setpoint.set((4.0, 5.0, 6.0, 0.1))
    assert app._reference(ms).tolist() == [4.0, 5.0, 6.0, 0.1]
    app.close()
    plant.close()


def test_wire_side_desaturation_keeps_thrust_and_gives_up_yaw_first():
    from companion.app import desaturate
    from design.vehicle import allocation_matrix, load_airframe, mixer_matrix

    af = load_airframe("paper")
    A, M = allocation_matrix(af), mixer_matrix(af)
    hover = af.hover_thrust_N
    ok = np.array([hover, 0.1, -0.1, 0.01])
    assert np.allclose(desaturate(ok, A, 4.0), A @ ok)          # feasible: untouched
    for f_max in (4.0, float("inf")):
        F = desaturate(np.array([hover, 0.99, 0.95, -0.7]), A, f_max)
        assert F.min() >= 0.0 and F.max() <= f_max
        U = M @ F
        assert U[0] == pytest.approx(hover)                       # thrust kept
        assert U[1:3] == pytest.approx([0.99, 0.95])              # roll/pitch kept
        assert abs(U[3]) < 0.7                                    # yaw given up
    F = desaturate(np.array([hover, 50.0, 0.0, 0.0]), A, 4.0)
    assert F.min() >= 0.0 and (M @ F)[0] == pytest.approx(hover)
    assert np.allclose(desaturate(np.array([-1.0, 0, 0, 0]), A, 4.0), 0.0)
    assert np.isfinite(desaturate(np.array([np.nan, 0, 0, 0]), A, 4.0)).all()
