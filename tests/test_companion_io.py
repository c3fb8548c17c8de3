"""Companion I/O: measurement assembly and validation from hand-made MAVLink packets.

No sockets: packets are packed with pymavlink's MAVLink 2 encoder as the plant would
(system 1, component 1) and fed through the companion's decoder and assembler.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.assembly import (REJECT_REASONS, Assembler, AssemblyConfig, RejectCounters,
                                classify_bad_data)
from companion.link import (Decoder, load_signing_key, new_mavlink, parse_signing_key,
                            write_signing_key)
from design.conventions import (DEFAULT_EARTH_FIELD_ENU_G, attitude_enu_to_ned, enu_to_ned,
                                flu_to_frd, rates_flu_to_frd, rotation_world_body)
from design.measurements import CHANNEL_INDEX, CHANNEL_NAMES, N_CHANNEL

ALL_FIELDS = 0x1FFF  # every HIGHRES_IMU.fields_updated bit


class Plant:
    """Packs plant -> companion messages (MAVLink 2, sysid 1, compid 1) from an ENU truth."""

    def __init__(self, sysid: int = 1, compid: int = 1, key: bytes | None = None) -> None:
        self.mav = new_mavlink(None, sysid, compid, key)

    def pack(self, msg) -> bytes:
        return bytes(msg.pack(self.mav))

    def local_position(self, t_ms: int, pos_enu, vel_enu) -> bytes:
        n, e, d = enu_to_ned(np.asarray(pos_enu, float))
        vn, ve, vd = enu_to_ned(np.asarray(vel_enu, float))
        return self.pack(self.mav.local_position_ned_encode(t_ms, n, e, d, vn, ve, vd))

    def attitude(self, t_ms: int, psi: float, theta: float, phi: float,
                 rates_flu=(0.0, 0.0, 0.0)) -> bytes:
        roll, pitch, yaw = attitude_enu_to_ned(psi, theta, phi)
        p, q, r = rates_flu_to_frd(*rates_flu)
        return self.pack(self.mav.attitude_encode(t_ms, roll, pitch, yaw, p, q, r))

    def imu(self, t_us: int, psi: float, theta: float, phi: float, rates_flu=(0, 0, 0),
            pressure_alt: float = 0.0, fields: int = ALL_FIELDS, mag_frd=None) -> bytes:
        if mag_frd is None:
            rot = rotation_world_body(psi, theta, phi)
            mag_frd = flu_to_frd(rot.T @ np.asarray(DEFAULT_EARTH_FIELD_ENU_G))
        gx, gy, gz = rates_flu_to_frd(*rates_flu)
        return self.pack(self.mav.highres_imu_encode(
            t_us, 0.0, 0.0, -9.81, gx, gy, gz, mag_frd[0], mag_frd[1], mag_frd[2],
            1013.25, 0.0, pressure_alt, 15.0, fields))

    def marker(self, t_ms: int) -> bytes:
        return self.pack(self.mav.system_time_encode(0, t_ms))

    def tick(self, t_ms: int, truth: dict, pressure_alt: float | None = None) -> list[bytes]:
        """One full tick: LOCAL_POSITION_NED, ATTITUDE, HIGHRES_IMU, SYSTEM_TIME."""
        a = (truth["psi"], truth["theta"], truth["phi"])
        return [self.local_position(t_ms, truth["pos"], truth["vel"]),
                self.attitude(t_ms, *a, truth["rates"]),
                self.imu(t_ms * 1000, *a, truth["rates"],
                         truth["pos"][2] if pressure_alt is None else pressure_alt),
                self.marker(t_ms)]


TRUTH = {"pos": (1.5, -2.0, 3.25), "vel": (0.3, -0.4, 0.5), "psi": 1.2217, "theta": 0.05,
         "phi": -0.08, "rates": (0.11, -0.22, 0.33)}


def make(config: AssemblyConfig | None = None, key: bytes | None = None):
    counters = RejectCounters()
    dec = Decoder(new_mavlink(key=key), counters)
    asm = Assembler(config, counters)
    return dec, asm, counters


def feed(dec: Decoder, asm: Assembler, datagrams) -> list:
    sets = []
    for d in datagrams:
        for m in dec.feed(d):
            sets.extend(asm.ingest(m))
    return sets


def y_of(s, name: str) -> float:
    return float(s.y[CHANNEL_INDEX[name]])


# --------------------------------------------------------------------------- conversions
def test_one_tick_gives_one_full_set_in_channel_order():
    dec, asm, counters = make()
    sets = feed(dec, asm, Plant().tick(4, TRUTH))
    assert len(sets) == 1
    s = sets[0]
    assert s.y.shape == (N_CHANNEL,) and s.valid.shape == (N_CHANNEL,)
    assert s.valid.all(), [n for n, v in zip(CHANNEL_NAMES, s.valid) if not v]
    assert s.t_us == 4000 and s.t_s == pytest.approx(0.004) and s.closed_by == "marker"
    expect = {"x": 1.5, "y": -2.0, "z": 3.25, "psi": 1.2217, "theta": 0.05, "phi": -0.08,
              "u": 0.3, "v": -0.4, "w": 0.5, "p": 0.11, "q": -0.22, "r": 0.33,
              "z_baro": 3.25, "psi_mag": 1.2217}
    for name, v in expect.items():
        assert y_of(s, name) == pytest.approx(v, abs=1e-5), name
    assert counters.total == 0


def test_wire_fields_one_by_one():
    """Literal NED/FRD wire values -> ENU/FLU channels (SPEC section 2), no helper in between."""
    p = Plant()
    dec, asm, _ = make()
    msgs = [p.pack(p.mav.local_position_ned_encode(8, 1.0, 2.0, 3.0, 0.1, 0.2, 0.3)),
            p.pack(p.mav.attitude_encode(8, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0)),
            p.pack(p.mav.highres_imu_encode(8000, 0, 0, 0, 0.4, 0.5, 0.6, 0.2, 0.0, 0.43,
                                            1000.0, 0.0, 7.5, 20.0, ALL_FIELDS)),
            p.marker(8)]
    (s,) = feed(dec, asm, msgs)
    assert y_of(s, "y") == pytest.approx(1.0)     # north -> y
    assert y_of(s, "x") == pytest.approx(2.0)     # east -> x
    assert y_of(s, "z") == pytest.approx(-3.0)    # down -> -z
    assert y_of(s, "v") == pytest.approx(0.1) and y_of(s, "u") == pytest.approx(0.2)
    assert y_of(s, "w") == pytest.approx(-0.3)
    assert y_of(s, "phi") == pytest.approx(0.1)   # roll_frd = phi
    assert y_of(s, "theta") == pytest.approx(-0.2)  # pitch_frd = -theta
    assert y_of(s, "psi") == pytest.approx(math.pi / 2 - 0.3)  # yaw_ned = pi/2 - psi
    assert y_of(s, "p") == pytest.approx(0.4)     # p_frd = p
    assert y_of(s, "q") == pytest.approx(-0.5)    # q_frd = -q
    assert y_of(s, "r") == pytest.approx(-0.6)    # r_frd = -r
    assert y_of(s, "z_baro") == pytest.approx(7.5)  # home 0 m
    assert s.valid.all()


def test_yaw_across_pi_is_wrapped_and_mag_heading_follows():
    for psi in (-3.1, -1.0, 0.0, 2.0, 3.1):
        dec, asm, _ = make()
        truth = dict(TRUTH, psi=psi)
        (s,) = feed(dec, asm, Plant().tick(4, truth))
        assert y_of(s, "psi") == pytest.approx(psi, abs=1e-5)
        assert y_of(s, "psi_mag") == pytest.approx(psi, abs=1e-5)


def test_baro_home_from_scenario_and_zeroed_at_start():
    dec, asm, _ = make(AssemblyConfig(home_alt_m=250.0))
    (s,) = feed(dec, asm, Plant().tick(4, TRUTH, pressure_alt=251.5))
    assert y_of(s, "z_baro") == pytest.approx(1.5)
    dec, asm, _ = make(AssemblyConfig(home_alt_m=None, z_init_m=0.0))
    p = Plant()
    (s1,) = feed(dec, asm, p.tick(4, TRUTH, pressure_alt=480.0))
    (s2,) = feed(dec, asm, p.tick(8, TRUTH, pressure_alt=482.0))
    assert y_of(s1, "z_baro") == pytest.approx(0.0) and y_of(s2, "z_baro") == pytest.approx(2.0)
    assert asm.home_alt_m == pytest.approx(480.0)


# --------------------------------------------------------------------------- rejection
def test_nan_and_inf_fields_invalidate_only_their_channels():
    p = Plant()
    dec, asm, counters = make()
    msgs = [p.pack(p.mav.local_position_ned_encode(4, float("nan"), 2.0, 3.0, 0, 0,
                                                   float("inf"))),
            p.attitude(4, 0.5, 0.0, 0.0),
            p.imu(4000, 0.5, 0.0, 0.0, mag_frd=(float("nan"), 0.0, 0.4)),
            p.marker(4)]
    (s,) = feed(dec, asm, msgs)
    bad = {n for n, v in zip(CHANNEL_NAMES, s.valid) if not v}
    assert bad == {"y", "w", "psi_mag"}             # north -> y, vz -> w, mag -> psi_mag
    assert np.isfinite(s.y).all()                   # held values, never NaN
    assert counters.by_reason["non_finite"] == 3
    assert counters.by_detail["LOCAL_POSITION_NED.x:non_finite"] == 1
    assert counters.by_detail["LOCAL_POSITION_NED.vz:non_finite"] == 1
    assert counters.by_detail["HIGHRES_IMU.xmag:non_finite"] == 1


def test_out_of_range_fields_are_rejected_before_wrapping():
    p = Plant()
    dec, asm, counters = make()
    msgs = [p.pack(p.mav.local_position_ned_encode(4, 1e6, 0.0, 0.0, 500.0, 0.0, 0.0)),
            p.pack(p.mav.attitude_encode(4, 0.0, 2.0, 7.0, 0, 0, 0)),   # pitch > pi/2, yaw > pi
            p.imu(4000, 0.0, 0.0, 0.0, rates_flu=(100.0, 0.0, 0.0), pressure_alt=1e5),
            p.marker(4)]
    (s,) = feed(dec, asm, msgs)
    bad = {n for n, v in zip(CHANNEL_NAMES, s.valid) if not v}
    # psi_mag has no valid pitch/roll to tilt-compensate with (pitch rejected, no earlier one).
    assert bad == {"y", "v", "theta", "psi", "p", "z_baro", "psi_mag"}
    assert counters.by_reason["out_of_range"] == 6


def test_duplicate_backwards_and_stale_packets_are_counted():
    p = Plant()
    dec, asm, counters = make()
    feed(dec, asm, p.tick(8, TRUTH))
    att8 = p.attitude(8, 0.1, 0.0, 0.0)
    att4 = p.attitude(4, 0.1, 0.0, 0.0)
    assert feed(dec, asm, [att8]) == []      # same stamp again: duplicate
    assert feed(dec, asm, [att4]) == []      # older stamp: backwards
    assert counters.by_reason["duplicate"] == 1 and counters.by_reason["backwards"] == 1
    # A message for a set already answered (another type, so not its own duplicate): stale.
    lp = Plant()
    dec2, asm2, c2 = make()
    feed(dec2, asm2, [lp.attitude(8, 0.1, 0, 0), lp.marker(8)])
    assert feed(dec2, asm2, [lp.local_position(8, (0, 0, 0), (0, 0, 0))]) == []
    assert c2.by_reason["stale"] == 1
    # A jump far into the future is out of range (and does not poison later stamps).
    assert feed(dec2, asm2, [lp.attitude(8 + 3_600_000, 0, 0, 0)]) == []
    assert c2.by_detail["ATTITUDE.time:out_of_range"] == 1
    (s,) = feed(dec2, asm2, lp.tick(12, TRUTH))
    assert s.valid.all()


def test_later_stamp_closes_a_set_whose_marker_was_lost():
    p = Plant()
    dec, asm, _ = make()
    first = p.tick(4, TRUTH)[:-1]          # no marker
    sets = feed(dec, asm, first + p.tick(8, TRUTH))
    assert [s.t_us for s in sets] == [4000, 8000]
    assert [s.closed_by for s in sets] == ["later", "marker"]


def test_marker_alone_gives_an_all_invalid_set_so_lockstep_gets_an_answer():
    p = Plant()
    dec, asm, _ = make()
    (s,) = feed(dec, asm, [p.marker(4)])
    assert s.t_us == 4000 and not s.valid.any()


def test_fields_updated_bits_are_respected():
    p = Plant()
    dec, asm, _ = make()
    msgs = [p.imu(4000, 0.3, 0, 0, fields=0x08 | 0x10 | 0x20), p.marker(4)]  # gyro only
    (s,) = feed(dec, asm, msgs)
    valid = {n for n, v in zip(CHANNEL_NAMES, s.valid) if v}
    assert valid == {"p", "q", "r"}
    assert asm.stats["not_updated"] == 2  # mag group + pressure_alt


def test_wrong_source_unknown_and_unexpected_messages():
    dec, asm, counters = make()
    gcs = Plant(sysid=255, compid=190)
    other = Plant(sysid=1, compid=42)
    p = Plant()
    feed(dec, asm, [gcs.attitude(4, 0, 0, 0), other.attitude(4, 0, 0, 0),
                    p.pack(p.mav.sys_status_encode(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))])
    assert counters.by_reason["wrong_sysid"] == 1
    assert counters.by_reason["wrong_compid"] == 1
    assert counters.by_reason["unexpected_message"] == 1
    # A message id the dialect does not know: valid framing and CRC are impossible to check,
    # pymavlink hands it over as UNKNOWN_<id>.
    raw = bytearray(p.pack(p.mav.heartbeat_encode(2, 0, 0, 0, 0)))
    raw[7:10] = (60000).to_bytes(3, "little")
    feed(dec, asm, [bytes(raw)])
    assert counters.by_reason["unknown_message"] == 1


def test_garbage_bytes_are_counted_as_parse_errors_and_never_raise():
    rng = np.random.default_rng(1)
    dec, asm, counters = make()
    for _ in range(200):
        blob = rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        feed(dec, asm, [blob])
    # Corrupted CRC of an otherwise good packet.
    good = bytearray(Plant().attitude(4, 0, 0, 0))
    good[-1] ^= 0xFF
    feed(dec, asm, [bytes(good)])
    assert counters.by_reason["bad_crc"] >= 1
    assert counters.by_reason["parse_error"] > 0
    # The decoder is still usable afterwards.
    (s,) = feed(dec, asm, Plant().tick(4, TRUTH))
    assert s.valid.all()


def test_mavlink1_packets_are_rejected():
    p = Plant()
    dec, asm, counters = make()
    v1 = bytes(p.mav.attitude_encode(4, 0, 0, 0, 0, 0, 0).pack(p.mav, force_mavlink1=True))
    assert v1[0] == 0xFE
    assert feed(dec, asm, [v1]) == []
    assert counters.by_reason["mavlink1"] == 1


def test_classify_bad_data_reasons():
    assert classify_bad_data("invalid MAVLink CRC in msgID 30", b"\xfd\x00\x00") == "bad_crc"
    assert classify_bad_data("Invalid signature", b"\xfd\x1c\x00") == "unsigned"
    assert classify_bad_data("Invalid signature", b"\xfd\x1c\x01") == "bad_signature"
    assert classify_bad_data("Bad prefix", b"\x00") == "parse_error"
    assert set(REJECT_REASONS) >= {"parse_error", "bad_crc", "unsigned", "non_finite",
                                   "out_of_range", "stale", "duplicate", "wrong_sysid"}


def test_sensor_that_stops_is_reported_invalid():
    p = Plant()
    dec, asm, _ = make(AssemblyConfig(sensor_timeout_s=0.05))
    sets = []
    for k in range(1, 40):  # 4 ms ticks; ATTITUDE stops after 40 ms
        t = 4 * k
        msgs = p.tick(t, TRUTH)
        if t > 40:
            msgs = [msgs[0], msgs[2], msgs[3]]
        sets.extend(feed(dec, asm, msgs))
    assert sets[5].invalid_sensors == ()
    assert "psi" in sets[-1].invalid_sensors and "attitude" in sets[-1].invalid_sensors
    assert "x" not in sets[-1].invalid_sensors
    assert not sets[-1].valid[CHANNEL_INDEX["psi_mag"]]  # no recent attitude to tilt with


# --------------------------------------------------------------------------- signing
def test_signing_rejects_unsigned_and_wrongly_signed_packets(tmp_path):
    key = write_signing_key(tmp_path / "key.txt")
    assert load_signing_key(tmp_path / "key.txt") == key
    dec, asm, counters = make(key=key)
    signed = Plant(key=key)
    unsigned = Plant()
    wrong = Plant(key=bytes(32))
    assert feed(dec, asm, unsigned.tick(4, TRUTH)) == []
    assert counters.by_reason["unsigned"] == 4
    assert feed(dec, asm, wrong.tick(4, TRUTH)) == []
    assert counters.by_reason["bad_signature"] == 4
    (s,) = feed(dec, asm, signed.tick(4, TRUTH))
    assert s.valid.all()


def test_key_file_formats_match_the_plant(tmp_path):
    import hashlib
    assert parse_signing_key(b"ab" * 32 + b"\n") == bytes.fromhex("ab" * 32)
    assert parse_signing_key(b"  my passphrase\n") == hashlib.sha256(b"my passphrase").digest()
    raw = bytes(range(32))
    assert parse_signing_key(raw) == raw
    with pytest.raises(ValueError):
        parse_signing_key(b" \n")
    with pytest.raises(ValueError):
        load_signing_key(tmp_path / "missing.key")
    try:
        from plant_sim.link import load_signing_key as plant_load
    except ImportError:
        return
    for k, content in enumerate((b"ab" * 32 + b"\n", b"pass phrase\n", raw, b"x" * 33)):
        f = tmp_path / f"k{k}"
        f.write_bytes(content)
        assert load_signing_key(f) == plant_load(f), content
    write_signing_key(tmp_path / "w.key")
    assert load_signing_key(tmp_path / "w.key") == plant_load(tmp_path / "w.key")


def test_companion_does_not_import_cvxpy():
    import subprocess
    import sys
    code = "import companion.app, sys; assert 'cvxpy' not in sys.modules, 'cvxpy imported'"
    r = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


# --------------------------------------------------------------------------- more known answers
def test_mag_heading_known_answer_and_norm_rule():
    """Level attitude, FRD field (0, 0.3, 0.4) G -> FLU (0, -0.3, -0.4): levelled
    (l_x, l_y) = (0, -0.3), psi_mag = wrap(beta + pi/2) with beta = atan2(E_n, E_e)."""
    p = Plant()
    dec, asm, counters = make()
    e, n, _ = DEFAULT_EARTH_FIELD_ENU_G
    want = (math.atan2(n, e) + math.pi / 2 + math.pi) % (2 * math.pi) - math.pi
    (s,) = feed(dec, asm, [p.attitude(4, 0.0, 0.0, 0.0), p.imu(4000, 0.0, 0.0, 0.0,
                                                                mag_frd=(0.0, 0.3, 0.4)),
                           p.marker(4)])
    assert y_of(s, "psi_mag") == pytest.approx(want, abs=1e-6)
    # A field below mag_min_norm_gauss (0.02 G) has no direction: psi_mag invalid (held).
    (s2,) = feed(dec, asm, [p.attitude(8, 0.0, 0.0, 0.0), p.imu(8000, 0.0, 0.0, 0.0,
                                                                 mag_frd=(0.01, 0.0, 0.01)),
                            p.marker(8)])
    assert not s2.valid[CHANNEL_INDEX["psi_mag"]]
    assert y_of(s2, "psi_mag") == y_of(s, "psi_mag")
    assert counters.by_detail == {"HIGHRES_IMU.mag_norm:out_of_range": 1}


def test_mag_uses_an_attitude_no_older_than_its_limit():
    """attitude_max_age_s = 0.05: a set without ATTITUDE takes the last one 40 ms old, not
    one 60 ms old."""
    p = Plant()
    dec, asm, _ = make()
    feed(dec, asm, p.tick(4, TRUTH))
    (s44,) = feed(dec, asm, [p.imu(44000, TRUTH["psi"], TRUTH["theta"], TRUTH["phi"]),
                             p.marker(44)])
    (s64,) = feed(dec, asm, [p.imu(64000, TRUTH["psi"], TRUTH["theta"], TRUTH["phi"]),
                             p.marker(64)])
    im = CHANNEL_INDEX["psi_mag"]
    assert s44.valid[im] and y_of(s44, "psi_mag") == pytest.approx(TRUTH["psi"], abs=1e-5)
    assert not s64.valid[im] and not s64.valid[CHANNEL_INDEX["psi"]]


def test_baro_zeroed_at_start_reads_the_initial_height():
    dec, asm, _ = make(AssemblyConfig(home_alt_m=None, z_init_m=2.0))
    p = Plant()
    (s1,) = feed(dec, asm, p.tick(4, TRUTH, pressure_alt=480.0))
    (s2,) = feed(dec, asm, p.tick(8, TRUTH, pressure_alt=479.5))
    assert asm.home_alt_m == pytest.approx(478.0)
    assert y_of(s1, "z_baro") == pytest.approx(2.0) and y_of(s2, "z_baro") == pytest.approx(1.5)


def test_holds_start_at_y_init_and_keep_the_last_valid_value():
    p = Plant()
    counters = RejectCounters()
    y0 = np.arange(N_CHANNEL, dtype=float)
    dec, asm = Decoder(new_mavlink(), counters), Assembler(None, counters, y0)
    (s,) = feed(dec, asm, [p.marker(4)])
    assert s.y.tolist() == y0.tolist() and not s.valid.any()
    (s,) = feed(dec, asm, p.tick(8, TRUTH))
    (s2,) = feed(dec, asm, [p.local_position(12, (9.0, 9.0, 9.0), (0, 0, 0)), p.marker(12)])
    assert y_of(s2, "x") == pytest.approx(9.0)
    assert y_of(s2, "psi") == y_of(s, "psi") and not s2.valid[CHANNEL_INDEX["psi"]]
    assert s2.messages == ("LOCAL_POSITION_NED",)


def test_heartbeat_poweroff_flush_and_reset_time_base():
    p = Plant()
    dec, asm, counters = make()
    feed(dec, asm, p.tick(8, TRUTH))
    feed(dec, asm, [p.pack(p.mav.heartbeat_encode(2, 0, 0, 0, 7))])     # MAV_STATE_POWEROFF
    assert asm.plant_finished and asm.stats["heartbeats"] == 1
    feed(dec, asm, p.tick(12, TRUTH)[:-1])                                 # no marker yet
    assert asm.plant_finished
    s = asm.flush()
    assert s.closed_by == "flush" and s.t_us == 12000 and not asm.plant_finished
    assert asm.flush() is None
    # A restarted plant (time back at 4 ms) goes backwards until the time base is reset.
    assert feed(dec, asm, p.tick(4, TRUTH)) == []
    assert counters.as_dict() == {"backwards": 4}
    asm.reset_time_base()
    (s,) = feed(dec, asm, p.tick(4, TRUTH))
    assert s.t_us == 4000 and s.valid.all()


def test_accepted_plus_rejected_is_received():
    p = Plant()
    dec, asm, counters = make()
    gcs = Plant(sysid=255)
    stream = (p.tick(4, TRUTH) + [gcs.attitude(8, 0, 0, 0), p.attitude(4, 0, 0, 0)]
              + p.tick(8, TRUTH) + [p.imu(8500, 0, 0, 0)] + p.tick(12, TRUTH))
    feed(dec, asm, stream)
    t = asm.tally
    assert t["received"] == 15
    assert sum(t[f"accepted.{k}"] for k in ("LOCAL_POSITION_NED", "ATTITUDE", "HIGHRES_IMU",
                                            "SYSTEM_TIME")) == 12
    assert t["rejected_messages"] == 3 == counters.total
    # sysid 255; ATTITUDE at 4 ms again (its own last stamp); IMU at 8.5 ms, after set 8.
    assert counters.as_dict() == {"wrong_sysid": 1, "duplicate": 1, "stale": 1}
