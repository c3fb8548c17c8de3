"""The direct datagram -> MeasurementSet path against the per-message reference, exactly.

Reference: ``Decoder.feed(data)`` then ``Assembler.ingest`` per message (what the companion
did before the direct path, and what ``tools.inprocess`` wire mode does).  Under test:
``Decoder.feed_sets(data, assembler)``, which takes the plant's usual datagram through
``Assembler.ingest_plain`` and everything else through the reference path.  After every
datagram both sides must agree on the sets (y bits, valid, invalid_sensors, t_us, t_s,
key_ms, messages, closed_by), the rejection counters (by reason and by detail, in the same
order), the assembler's stats/accepted/statustext/plant_finished/home altitude, the
decoder's datagram and byte counts and the pymavlink parser state and counters.

Inputs: real plant datagrams (PlantSession, the paper scenario and garbage / scale /
dropout faults, with HEARTBEATs), the same datagrams mutated in every hostile way the
reliability tests use (random bytes, bit flips, truncation, bad CRC, unknown ids, MAVLink 1,
other sources, signed frames, replays, duplicates, reordering, several sets in one
datagram, missing marker, strings) and a signing receiver.  Each case also asserts that the
direct path and the fall-back were both taken, so neither side of the comparison is empty.
"""

from __future__ import annotations

import random
import struct
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import common as mavlink2

from companion.assembly import Assembler, AssemblyConfig, MeasurementSet, RejectCounters
from companion.link import Decoder, new_mavlink
from shared import mavlink_wire as wire
from design.measurements import output_matrix
from plant_sim.link import set_frames
from plant_sim.physics import hover_command
from shared.scenario import Scenario, load_scenario, parse_scenario
from plant_sim.session import PlantSession
from plant_sim.testing import scenario_text
from tools.inprocess import pack_messages, tick_messages, tick_packets

KEY = bytes(range(32))
#: pymavlink parser attributes a datagram may change (the two sides must match on them).
_PARSER_STATE = ("buf", "buf_index", "expected_length", "have_prefix_error",
                 "total_packets_received", "total_bytes_received", "total_receive_errors")


def set_key(ms: MeasurementSet) -> tuple:
    """Everything a MeasurementSet carries, y as its float64 bits."""
    return (ms.t_us, ms.t_s, ms.key_ms, ms.y.tobytes(), ms.valid.tobytes(), ms.messages,
            ms.closed_by, ms.invalid_sensors)


class Pair:
    """Reference (feed + ingest) and direct (feed_sets) receivers side by side."""

    def __init__(self, acfg: AssemblyConfig, y_init: np.ndarray | None,
                 key: bytes | None = None) -> None:
        self.ref_c, self.dir_c = RejectCounters(), RejectCounters()
        self.ref_asm = Assembler(acfg, self.ref_c, y_init)
        self.dir_asm = Assembler(acfg, self.dir_c, y_init)
        self.ref_dec = Decoder(new_mavlink(key=key), self.ref_c)
        self.dir_dec = Decoder(new_mavlink(key=key), self.dir_c)
        self.direct = 0        # datagrams ingest_plain took
        self.fallback = 0      # datagrams it declined (or that never reached it)
        self.sets = 0
        plain = self.dir_asm.ingest_plain

        def counted(frames: Any) -> list[MeasurementSet] | None:
            out = plain(frames)
            self.direct += out is not None
            return out

        self.dir_asm.ingest_plain = counted  # type: ignore[method-assign]

    def feed(self, data: bytes, where: str = "") -> list[MeasurementSet]:
        ref = [ms for m in self.ref_dec.feed(data) for ms in self.ref_asm.ingest(m)]
        before = self.direct
        got = self.dir_dec.feed_sets(data, self.dir_asm)
        self.fallback += self.direct == before
        self.sets += len(got)
        assert [set_key(m) for m in got] == [set_key(m) for m in ref], where
        self.assert_same_state(where)
        return got

    def assert_same_state(self, where: str) -> None:
        r, d = self.ref_asm, self.dir_asm
        assert list(self.dir_c.by_reason.items()) == list(self.ref_c.by_reason.items()), where
        assert list(self.dir_c.by_detail.items()) == list(self.ref_c.by_detail.items()), where
        assert list(d.stats.items()) == list(r.stats.items()), where
        assert list(d.accepted.items()) == list(r.accepted.items()), where
        assert (d.plant_statustext, d.plant_finished, d.home_alt_m) == (
            r.plant_statustext, r.plant_finished, r.home_alt_m), where
        assert (self.dir_dec.datagrams, self.dir_dec.bytes) == (
            self.ref_dec.datagrams, self.ref_dec.bytes), where
        for name in _PARSER_STATE:
            assert getattr(self.dir_dec.mav, name) == getattr(self.ref_dec.mav, name), \
                (where, name)
        sr, sd = self.ref_dec.mav.signing, self.dir_dec.mav.signing
        assert (sd.goodsig_count, sd.badsig_count, sd.reject_count) == (
            sr.goodsig_count, sr.badsig_count, sr.reject_count), where


def loop_config(sc: Scenario, **changes: Any) -> tuple[AssemblyConfig, np.ndarray]:
    """An assembler config for ``sc`` (its site and field, plus ``changes``) and a y_init
    (the initial estimate's outputs: the holds before the first valid values)."""
    site = {"home_alt_m": float(sc.home_alt_m),
            "earth_field_enu_g": tuple(sc.earth_field_enu_gauss)}
    acfg = AssemblyConfig(**{**site, **changes})
    return acfg, output_matrix() @ np.asarray(sc.initial_estimate, dtype=float)


def plant_datagrams(sc: Scenario, hb_every: int = 50) -> list[bytes]:
    """The datagrams a plant flying ``sc`` at hover sends (one per tick, HEARTBEAT every
    ``hb_every`` ticks), packed as plant_sim.link.MavlinkLink.send_set packs them."""
    s = PlantSession(sc, record=False)
    enc = new_mavlink(None, 1, 1)
    hover = hover_command(sc.airframe)
    out = []
    while not s.done:
        out.append(b"".join(tick_packets(enc, s.tick(), hb_every)))
        s.apply(hover)
    return out


def run(sc: Scenario, datagrams: list[bytes] | None = None, key: bytes | None = None,
        **changes: Any) -> Pair:
    acfg, y0 = loop_config(sc, **changes)
    pair = Pair(acfg, y0, key)
    for k, data in enumerate(datagrams if datagrams is not None else plant_datagrams(sc)):
        pair.feed(data, f"datagram {k}")
    return pair


STATE = "[0.3, -0.4, 2.0, 0.7, 0.05, -0.04, 0.2, -0.1, 0.1, 0.02, -0.03, 0.04]"


def faulty(extra: str, duration_s: float = 0.6) -> Scenario:
    return parse_scenario(scenario_text(extra=extra, duration_s=duration_s, state=STATE))


def fault(sensor: str, kind: str, params: str = "", start: float = 0.1,
          end: float | None = 0.4) -> str:
    return (f'[[fault]]\nsensor = "{sensor}"\nkind = "{kind}"\nstart_s = {start}\n'
            + (f"end_s = {end}\n" if end is not None else "") + params)


# --------------------------------------------------------------------------- plant datagrams
def test_paper_scenario_takes_the_direct_path_for_every_tick() -> None:
    sc = load_scenario("paper").with_overrides(duration_s=2.0)
    pair = run(sc)
    assert pair.sets == pair.direct == 500 and pair.fallback == 0
    assert pair.ref_asm.stats["heartbeats"] == 10


# (id, scenario extra, assembler config changes, what the reference run must show)
CASES: list[tuple[str, str, dict, Callable[[Pair], bool]]] = [
    ("garbage-gyro-position-mag", fault("gyro_x", "garbage", "low = -100.0\nhigh = 100.0\n")
     + fault("x", "garbage", "low = -2e4\nhigh = 2e4\n")
     + fault("mag_y", "garbage", "low = -50.0\nhigh = 50.0\n"), {},
     lambda p: p.ref_c.by_reason["out_of_range"] > 0),
    ("garbage-euler-baro-velocity", fault("euler", "garbage", "low = -10.0\nhigh = 10.0\n")
     + fault("z_baro", "garbage", "low = -3000.0\nhigh = 30000.0\n")
     + fault("velocity", "garbage", "low = -500.0\nhigh = 500.0\n"), {},
     lambda p: p.ref_c.by_reason["out_of_range"] > 0),
    ("scale-overflow", fault("x", "scale", "factor = 1e300\n")
     + fault("gyro", "scale", "factor = 1e300\n", start=0.3, end=0.5), {},
     lambda p: p.ref_asm.accepted["LOCAL_POSITION_NED"] < p.sets),
    ("scale-beyond-limits", fault("u", "scale", "factor = 1e6\n")
     + fault("theta", "scale", "factor = 1e30\n") + fault("mag", "scale", "factor = 1e3\n")
     + fault("pressure", "scale", "factor = 3.0\n"), {},
     lambda p: p.ref_c.by_reason["out_of_range"] > 0),
    ("dropout-fields", fault("x", "dropout") + fault("psi", "dropout", start=0.2)
     + fault("mag", "dropout", start=0.15), {},
     lambda p: p.ref_c.by_reason["non_finite"] > 0 and p.ref_asm.stats["not_updated"] > 0),
    ("dropout-messages", fault("local_position_ned", "dropout", end=0.2)
     + fault("attitude", "dropout", start=0.25, end=0.3)
     + fault("highres_imu", "dropout", start=0.35, end=0.45), {},
     lambda p: min(p.ref_asm.accepted[m] for m in
                   ("LOCAL_POSITION_NED", "ATTITUDE", "HIGHRES_IMU")) < p.sets),
    ("slow-rates-ignore-updated", "[rates]\nmag = 25\nbaro = 10\nattitude = 10\n",
     {"respect_fields_updated": False}, lambda p: p.ref_asm.accepted["ATTITUDE"] < p.sets),
    ("slow-rates", "[rates]\nmag = 25\nbaro = 10\n", {},
     lambda p: p.ref_asm.stats["not_updated"] > 0),
    ("home-zero-at-start", "[site]\nhome_alt_m = 480.0\n", {"home_alt_m": None, "z_init_m": 2.0},
     lambda p: p.ref_asm.home_alt_m is not None),
]


@pytest.mark.parametrize("name,extra,changes,check", CASES, ids=[c[0] for c in CASES])
def test_fault_scenarios_identical(name: str, extra: str, changes: dict,
                                   check: Callable[[Pair], bool]) -> None:
    sc = faulty(extra)
    pair = run(sc, **changes)
    assert pair.sets == 150
    assert pair.direct > 0
    assert check(pair), name


# --------------------------------------------------------------------------- hostile datagrams
def packets(enc: Any, sc: Scenario, ticks: int) -> list[list[bytes]]:
    """Per tick, the plant's packets (not joined), from a hovering PlantSession."""
    s = PlantSession(sc, record=False)
    hover = hover_command(sc.airframe)
    out = []
    for _ in range(ticks):
        out.append(tick_packets(enc, s.tick(), 40))
        s.apply(hover)
    return out


def repack(packet: bytes, sysid: int | None = None, compid: int | None = None,
           msgid: int | None = None, crc_extra: int | None = None) -> bytes:
    """``packet`` with another source / message id, the CRC made valid again."""
    p = bytearray(packet)
    if sysid is not None:
        p[5] = sysid
    if compid is not None:
        p[6] = compid
    if msgid is not None:
        p[7:10] = struct.pack("<I", msgid)[:3]
    new_id = p[7] | p[8] << 8 | p[9] << 16
    extra = crc_extra if crc_extra is not None else mavlink2.mavlink_map[new_id].crc_extra
    crc = wire._mcrf4xx(bytes(p[1:-2]) + bytes((extra,)), 0xFFFF)
    p[-2:] = struct.pack("<H", crc)
    return bytes(p)


def v1_marker(t_ms: int) -> bytes:
    mav = mavlink1.MAVLink(None, srcSystem=1, srcComponent=1)
    return mav.system_time_encode(0, t_ms).pack(mav)


def statustext(text: bytes) -> bytes:
    mav = new_mavlink(None, 1, 1)
    return mav.statustext_encode(mavlink2.MAV_SEVERITY_INFO, text).pack(mav)


def mutations(rng: random.Random, ticks: list[list[bytes]], k: int) -> bytes:
    """One hostile (or, half the time, plain) datagram made of tick ``k``'s packets."""
    pk = list(ticks[k])
    choice = rng.randrange(24)
    data = b"".join(pk)
    if choice == 0:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200)))
    if choice == 1:                                    # a bit flipped anywhere
        b = bytearray(data)
        b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        return bytes(b)
    if choice == 2:                                    # cut anywhere
        return data[:rng.randrange(len(data))]
    if choice == 3:                                    # garbage appended
        return data + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 30)))
    if choice == 4:                                    # one packet from elsewhere
        i = rng.randrange(len(pk))
        pk[i] = repack(pk[i], sysid=rng.choice((2, 255)))
    elif choice == 5:
        i = rng.randrange(len(pk))
        pk[i] = repack(pk[i], compid=rng.choice((0, 191)))
    elif choice == 6:                                  # unknown id, valid CRC
        i = rng.randrange(len(pk))
        pk[i] = repack(pk[i], msgid=0x0ABCDE, crc_extra=0)
    elif choice == 7:                                  # a known id the assembler does not use
        i = rng.randrange(len(pk))
        pk[i] = repack(pk[i], msgid=mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS)
    elif choice == 8:                                  # MAVLink 1 marker
        pk[-1] = v1_marker(k * 4)
    elif choice == 9:                                  # a STATUSTEXT (string: not fast)
        pk.insert(rng.randrange(len(pk) + 1), statustext(b"hello"))
    elif choice == 10:                                 # replay of an old tick
        return b"".join(ticks[rng.randrange(max(k, 1))])
    elif choice == 11:                                 # this tick twice in one datagram
        return data + data
    elif choice == 12 and k + 1 < len(ticks):          # two ticks in one datagram
        return data + b"".join(ticks[k + 1])
    elif choice == 13:                                 # marker missing
        pk = pk[:-1]
    elif choice == 14:                                 # order shuffled
        rng.shuffle(pk)
    elif choice == 15:                                 # a sensor message twice
        pk.insert(len(pk) - 1, pk[-2])
    elif choice == 16 and len(pk) > 2:                 # HEARTBEAT or a sensor after the marker
        pk.append(pk.pop(0))
    elif choice == 17:                                 # the marker alone
        pk = pk[-1:]
    elif choice == 18:                                 # nothing
        return b""
    return b"".join(pk)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_hostile_datagrams_identical(seed: int) -> None:
    rng = random.Random(seed)
    sc = faulty(fault("gyro_z", "spikes", "probability = 0.2\nmagnitude = 50.0\n"), 1.2)
    ticks = packets(new_mavlink(None, 1, 1), sc, 300)
    acfg, y0 = loop_config(sc)
    pair = Pair(acfg, y0)
    for k in range(len(ticks)):
        pair.feed(mutations(rng, ticks, k), f"seed {seed} datagram {k}")
    assert pair.direct > 50 and pair.fallback > 50
    for reason in ("parse_error", "bad_crc", "mavlink1", "unknown_message",
                   "unexpected_message", "wrong_sysid", "wrong_compid", "duplicate",
                   "backwards", "stale"):
        assert pair.ref_c.by_reason[reason] > 0, reason


def test_stamps_that_the_direct_path_leaves_to_the_reference() -> None:
    """Every time-stamp rule, in datagrams that are otherwise plain: a jump forward past
    max_forward_jump_s, stamps going back, sensor messages a millisecond off the marker,
    then at the key of a set already closed, a HEARTBEAT only (POWEROFF)."""
    sc = faulty("")
    enc = new_mavlink(None, 1, 1)
    s = PlantSession(sc, record=False)
    acfg, y0 = loop_config(sc, max_forward_jump_s=0.5)
    pair = Pair(acfg, y0)
    sset = s.tick()

    def pack(t_us: int, marker_ms: int | None = None, hb: bool = False) -> bytes:
        out = [mavlink2.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3).pack(enc)] if hb else []
        for frame, values in set_frames(sset):
            if frame is wire.FRAME_SYSTEM_TIME:
                values = (0, t_us // 1000 if marker_ms is None else marker_ms)
            elif frame is wire.FRAME_HIGHRES_IMU:
                values = (t_us,) + tuple(values[1:])
            else:
                values = (t_us // 1000,) + tuple(values[1:])
            out.append(frame.pack(enc.seq, 1, 1, values))
            enc.seq = (enc.seq + 1) % 256
        return b"".join(out)

    for t_us, marker_ms, hb in ((4000, None, True), (8000, None, False), (8000, None, False),
                                (2_000_000, None, False), (12000, None, False),
                                (9000, None, False), (16000, 17, False), (17000, 17, False),
                                (20000, 20, True), (24000, None, False)):
        pair.feed(pack(t_us, marker_ms, hb), f"t_us {t_us}")
    pair.feed(mavlink2.MAVLink_heartbeat_message(2, 0, 0, 0, 7, 3).pack(enc), "heartbeat")
    assert pair.ref_asm.plant_finished
    pair.feed(pack(28000), "after POWEROFF")
    assert not pair.ref_asm.plant_finished
    assert pair.direct >= 4 and pair.fallback >= 4
    for reason in ("duplicate", "backwards", "stale", "out_of_range"):
        assert pair.ref_c.by_reason[reason] > 0, reason


def test_signing_receiver_never_takes_the_direct_path() -> None:
    """With a key the receiver rejects unsigned packets: every datagram goes to pymavlink."""
    sc = faulty("", 0.2)
    signed = new_mavlink(None, 1, 1, key=KEY)
    s = PlantSession(sc, record=False)
    datagrams = []
    for _ in range(25):
        datagrams.append(b"".join(pack_messages(signed, tick_messages(signed, s.tick(), 10))))
        s.apply(hover_command(sc.airframe))
    datagrams += [b"".join(p) for p in packets(new_mavlink(None, 1, 1), sc, 25)]
    pair = run(sc, datagrams, key=KEY)
    assert pair.direct == 0 and pair.sets == 25
    assert pair.ref_c.by_reason["unsigned"] > 0
