"""Companion Zenoh output: schema helpers, a real subscriber, and a publisher that never blocks."""

from __future__ import annotations

import json
import math
import re
import threading
import time
from pathlib import Path

import pytest

from companion import schema
from companion.zenoh_io import (LatestValue, ZenohPublisher, ZenohSettings, build_config,
                                loopback_endpoint, parse_setpoint, subscribe)

ROOT = Path(__file__).resolve().parents[1]


def diagnosis(seq: int = 1, state: str = "isolated", sensor: str | None = "y") -> dict:
    return schema.diagnosis_payload(
        vehicle="quad1", seq=seq, t_sim_s=20.5, t_wall_unix_s=time.time(), state=state,
        sensor=sensor, onset_t_s=20.2, signature={"x": True, "y": False, "z": True, "psi": True},
        residuals={"nominal": 3.0, "no_x": 4.0, "no_y": 0.5, "no_z": 3.5, "no_psi": 3.9},
        thresholds={"nominal": float("nan"), "no_x": 2.0, "no_y": 2.0, "no_z": 2.0,
                    "no_psi": 2.0},
        ftc_enabled=True, ftc_source="no_y", invalid_sensors=[], candidates=["y"])


# --------------------------------------------------------------------------- schema
def test_key_expressions():
    assert schema.key_expr("quad1", "diagnosis") == "quadfdi/quad1/diagnosis"
    assert schema.key_expr("*", "status") == "quadfdi/*/status"
    assert schema.topic_of("quadfdi/uav-7/residuals") == ("uav-7", "residuals")
    for bad in ("a/b", "", "x*", "$v"):
        with pytest.raises(schema.SchemaError):
            schema.key_expr(bad, "diagnosis")
    with pytest.raises(schema.SchemaError):
        schema.key_expr("quad1", "nope")


def test_encode_decode_validate_round_trip():
    d = diagnosis()
    raw = schema.encode(d)
    back = schema.decode(raw)              # validates
    assert back["thresholds"]["nominal"] is None   # NaN -> null (JSON has no NaN)
    assert back["schema"] == "quadfdi.diagnosis" and back["version"] == schema.VERSION
    assert back["state"] == "isolated" and back["signature"]["y"] is False


def test_validate_reports_every_error():
    d = json.loads(schema.encode(diagnosis()))
    d["state"] = "on-fire"
    d["seq"] = "one"
    errs = schema.errors(d)
    assert any("state" in e for e in errs) and any("seq" in e for e in errs)
    with pytest.raises(schema.SchemaError):
        schema.validate({**d, "version": 99})
    with pytest.raises(schema.SchemaError):
        schema.decode(b"not json")
    bad_iso = json.loads(schema.encode(diagnosis()))
    bad_iso["sensor"] = None
    assert any("needs a 'sensor'" in e for e in schema.errors(bad_iso))


def test_readme_examples_validate():
    text = (ROOT / "companion" / "README.md").read_text()
    blocks = re.findall(r"```json\n(.*?)```", text, flags=re.S)
    payloads = [json.loads(b) for b in blocks]
    kinds = {p.get("schema") for p in payloads}
    assert {"quadfdi.diagnosis", "quadfdi.residuals", "quadfdi.status"} <= kinds
    for p in payloads:
        if "schema" in p:
            schema.validate(p)
        else:
            assert parse_setpoint(json.dumps(p)) == (1.0, 1.5, 2.0, 0.9)


def test_setpoint_parsing():
    assert parse_setpoint(b'{"x_m": 1, "y_m": 2, "z_m": 3, "psi_rad": 0.5}') == (1, 2, 3, 0.5)
    full = schema.encode(schema.setpoint_payload(x_m=1, y_m=2, z_m=3, psi_rad=0.5))
    assert parse_setpoint(full) == (1, 2, 3, 0.5)
    for bad in (b'{"x_m": 1}', b'{"x_m": 1, "y_m": 2, "z_m": 3, "psi_rad": null}', b"[]"):
        with pytest.raises(schema.SchemaError):
            parse_setpoint(bad)


# --------------------------------------------------------------------------- no peer
def test_publish_never_blocks_queue_drops_oldest_and_counts():
    pub = ZenohPublisher("quad1", queue_size=64, start=False)   # nobody drains the queue
    for k in range(1000):
        pub.publish("diagnosis", diagnosis(seq=k + 1))
    assert pub.enqueued == 1000 and pub.queued == 64 and pub.dropped == 936
    # The oldest were dropped: what is left is the newest 64.
    assert pub._q[0][1]["seq"] == 937 and pub._q[-1][1]["seq"] == 1000
    pub.close()


def test_publisher_without_any_peer_accounts_for_everything():
    pub = ZenohPublisher("quad1", ZenohSettings(connect=[loopback_endpoint()]), queue_size=32)
    for k in range(500):
        pub.publish("status", {"seq": k})  # not even schema-valid: the thread must not care
    pub.close(timeout_s=5.0)
    c = pub.counters()
    assert c["enqueued"] == 500
    assert c["published"] + c["dropped"] + c["queued"] + c["errors"] == 500


def test_bad_config_file_is_logged_not_raised(tmp_path):
    cfg = tmp_path / "bad.json5"
    cfg.write_text("{ this is not json5 ")
    pub = ZenohPublisher("quad1", ZenohSettings(config_file=str(cfg)), queue_size=8)
    for k in range(20):
        pub.publish("diagnosis", diagnosis(seq=k + 1))
    deadline = time.monotonic() + 5
    while pub.session_error is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert pub.session_error is not None
    assert pub.dropped == 12 and pub.queued == 8
    pub.close()


# --------------------------------------------------------------------------- real peer
def wait_for(cond, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False


def test_real_subscriber_receives_a_valid_diagnosis():
    ep = loopback_endpoint()
    pub = ZenohPublisher("quad1", ZenohSettings(listen=[ep]))
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on_sample(key: str, data: bytes) -> None:
        with lock:
            got.append((key, data))

    assert wait_for(lambda: pub.session_open)
    session, sub = subscribe(ZenohSettings(listen=[], connect=[ep]),
                             schema.key_expr("quad1", "diagnosis"), on_sample)
    try:
        seq = 0

        def published_and_received() -> bool:
            nonlocal seq
            seq += 1
            pub.publish("diagnosis", diagnosis(seq=seq))
            with lock:
                return bool(got)

        assert wait_for(published_and_received), "no diagnosis received over Zenoh"
        key, data = got[0]
        assert key == "quadfdi/quad1/diagnosis"
        p = schema.decode(data)            # validate: documented schema
        assert p["state"] == "isolated" and p["sensor"] == "y"
        assert p["ftc"] == {"enabled": True, "source": "no_y"}
        assert math.isfinite(p["t_wall_unix_s"])
    finally:
        sub.undeclare()
        session.close()
        pub.close()
    # The subscriber went away: publishing still returns at once and is accounted for.
    for k in range(100):
        pub.publish("diagnosis", diagnosis(seq=1000 + k))
    assert pub.enqueued == pub.published + pub.dropped + pub.queued + pub.errors


def test_setpoint_topic_reaches_the_companion():
    import zenoh

    ep = loopback_endpoint()
    slot = LatestValue()
    pub = ZenohPublisher("quad1", ZenohSettings(listen=[ep]), setpoint=slot)
    assert wait_for(lambda: pub.session_open)
    session = zenoh.open(build_config(ZenohSettings(connect=[ep])))
    try:
        def sent_and_seen() -> bool:
            session.put(schema.key_expr("quad1", "setpoint"),
                        json.dumps({"x_m": 1.0, "y_m": 2.0, "z_m": 3.0, "psi_rad": 0.25}))
            return slot.get() is not None

        assert wait_for(sent_and_seen)
        assert slot.get() == (1.0, 2.0, 3.0, 0.25)
        session.put(schema.key_expr("quad1", "setpoint"), b'{"x_m": "far"}')
        assert wait_for(lambda: pub.setpoints_rejected >= 1)
        assert slot.get() == (1.0, 2.0, 3.0, 0.25)
    finally:
        session.close()
        pub.close()
