"""The companion's receive path: datagram bytes -> the assembly kernel -> measurement sets.

``Decoder.feed_sets`` takes a plain datagram's payload tuples (``shared.mavlink_wire.scan``)
straight into the kernel and anything else through pymavlink (``Decoder.feed``, then
``Assembler.ingest`` per message).  Tested here:

* hostile datagrams (random bytes, bit flips, cuts, bad CRC, unknown ids, MAVLink 1, other
  sources, signed frames, replays, duplicates, reordering, several sets in one datagram,
  missing marker, strings) never raise, are counted by reason, and never reach a set:
  every set's valid channels come from accepted messages, y is finite;
* invariants after every datagram: messages received = accepted + rejected, the
  message-level rejections equal the per-where counts of steps 1-5;
* exact counters for a hand-built datagram holding one of each rejection;
* the two entries (payload tuples, pymavlink objects) give the same sets and counters --
  both feed the one kernel; the check is on the decoding in front of it;
* determinism: the same hostile stream twice, the same outputs bit for bit.
"""

from __future__ import annotations

import random
import struct
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import common as mavlink2

from companion.assembly import Assembler, AssemblyConfig, MeasurementSet, RejectCounters
from companion.assembly_kernels import K_OTHER, KINDS, N_MESSAGE_WHERE
from companion.link import Decoder, new_mavlink
from design.measurements import CHANNEL_NAMES, output_matrix
from plant_sim.physics import hover_command
from plant_sim.session import PlantSession
from plant_sim.testing import scenario_text
from shared import mavlink_wire as wire
from shared.scenario import Scenario, load_scenario, parse_scenario
from tools.inprocess import pack_messages, tick_messages, tick_packets

KEY = bytes(range(32))
STATE = "[0.3, -0.4, 2.0, 0.7, 0.05, -0.04, 0.2, -0.1, 0.1, 0.02, -0.03, 0.04]"


def set_key(ms: MeasurementSet) -> tuple:
    """Everything a MeasurementSet carries, y as its float64 bits."""
    return (ms.t_us, ms.t_s, ms.key_ms, ms.y.tobytes(), ms.valid.tobytes(), ms.messages,
            ms.closed_by, ms.invalid_sensors)


class Receiver:
    """A decoder and assembler as the companion builds them (shared counters)."""

    def __init__(self, sc: Scenario, key: bytes | None = None, **changes: Any) -> None:
        acfg = AssemblyConfig(home_alt_m=float(sc.home_alt_m),
                              earth_field_enu_g=tuple(sc.earth_field_enu_gauss), **changes)
        y0 = output_matrix() @ np.asarray(sc.initial_estimate, dtype=float)
        self.counters = RejectCounters()
        self.asm = Assembler(acfg, self.counters, y0)
        self.dec = Decoder(new_mavlink(key=key), self.counters)

    def feed_sets(self, data: bytes) -> list[MeasurementSet]:
        return self.dec.feed_sets(data, self.asm)

    def feed_objects(self, data: bytes) -> list[MeasurementSet]:
        return [ms for m in self.dec.feed(data) for ms in self.asm.ingest(m)]

    def assert_invariants(self, where: str) -> None:
        t = self.asm.tally
        accepted = sum(t[f"accepted.{k}"] for k in KINDS[:K_OTHER])
        assert t["received"] == accepted + t["rejected_messages"], (where, t)
        # Steps 1-5 are counted by where in the first N_MESSAGE_WHERE rows (message, stamp).
        assert t["rejected_messages"] == int(self.counters.detail[:N_MESSAGE_WHERE].sum()), where


def plant_packets(sc: Scenario, ticks: int, hb_every: int = 40) -> list[list[bytes]]:
    """Per tick, the plant's packets (not joined), from a hovering PlantSession."""
    s = PlantSession(sc, record=False)
    enc = new_mavlink(None, 1, 1)
    hover = hover_command(sc.airframe)
    out = []
    for _ in range(ticks):
        out.append(tick_packets(enc, s.tick(), hb_every))
        s.apply(hover)
    return out


def faulty(extra: str = "", duration_s: float = 1.2) -> Scenario:
    return parse_scenario(scenario_text(extra=extra, duration_s=duration_s, state=STATE))


# --------------------------------------------------------------------------- plain datagrams
def test_paper_datagrams_one_set_each_and_both_entries_agree() -> None:
    sc = load_scenario("paper").with_overrides(duration_s=2.0)
    ticks = plant_packets(sc, 500, hb_every=50)
    fast, slow = Receiver(sc), Receiver(sc)
    for k, pk in enumerate(ticks):
        data = b"".join(pk)
        got = fast.feed_sets(data)
        assert [set_key(m) for m in got] == [set_key(m) for m in slow.feed_objects(data)], k
        assert len(got) == 1 and got[0].valid.all() and got[0].closed_by == "marker", k
    assert fast.asm.stats == slow.asm.stats == {
        "sets": 500, "empty_sets": 0, "heartbeats": 10, "statustext": 0, "not_updated": 0}
    assert fast.counters.total == slow.counters.total == 0
    assert fast.dec.mav.total_packets_received == slow.dec.mav.total_packets_received == 2010
    fast.assert_invariants("end")


# --------------------------------------------------------------------------- hostile datagrams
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


def statustext(text: bytes, sysid: int = 1) -> bytes:
    mav = new_mavlink(None, sysid, 1)
    return mav.statustext_encode(mavlink2.MAV_SEVERITY_INFO, text).pack(mav)


def mutation(rng: random.Random, ticks: list[list[bytes]], k: int) -> bytes:
    """One hostile (or, a quarter of the time, plain) datagram made of tick ``k``'s packets."""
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
    i = rng.randrange(len(pk))
    if choice == 4:                                    # one packet from elsewhere
        pk[i] = repack(pk[i], sysid=rng.choice((2, 255)))
    elif choice == 5:
        pk[i] = repack(pk[i], compid=rng.choice((0, 191)))
    elif choice == 6:                                  # unknown id, valid CRC
        pk[i] = repack(pk[i], msgid=0x0ABCDE, crc_extra=0)
    elif choice == 7:                                  # a known id the assembler does not use
        pk[i] = repack(pk[i], msgid=mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS)
    elif choice == 8:                                  # MAVLink 1 marker
        pk[-1] = v1_marker(k * 4)
    elif choice == 9:                                  # a STATUSTEXT (string: pymavlink)
        pk.insert(i, statustext(b"hello"))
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


#: The channels each sensor message feeds (SPEC section 2).
FEEDS = {"LOCAL_POSITION_NED": ("x", "y", "z", "u", "v", "w"),
         "ATTITUDE": ("psi", "theta", "phi"),
         "HIGHRES_IMU": ("p", "q", "r", "z_baro", "psi_mag")}


def hostile_run(seed: int, entry: str = "feed_sets") -> tuple[Receiver, list[tuple]]:
    """300 ticks of a spiky-gyro plant, each datagram mutated; every set and invariant
    checked as it comes; the receiver and every set (set_key) in order."""
    rng = random.Random(seed)
    sc = faulty('[[fault]]\nsensor = "gyro_z"\nkind = "spikes"\nstart_s = 0.1\n'
                "probability = 0.2\nmagnitude = 50.0\n")
    ticks = plant_packets(sc, 300)
    r = Receiver(sc)
    feed = getattr(r, entry)
    out = []
    for k in range(len(ticks)):
        sets = feed(mutation(rng, ticks, k))
        where = f"seed {seed} datagram {k}"
        r.assert_invariants(where)
        for ms in sets:
            assert np.isfinite(ms.y).all(), where
            # A set's valid channels come from the messages accepted into it only.
            fed = {c for m in ms.messages for c in FEEDS[m]}
            assert {c for c, v in zip(CHANNEL_NAMES, ms.valid) if v} <= fed, where
        out.extend(set_key(ms) for ms in sets)
    return r, out


@pytest.mark.parametrize("seed", [1, 2])
def test_hostile_datagrams_counted_and_kept_out(seed: int) -> None:
    r, sets = hostile_run(seed)
    assert 150 < len(sets) < 400
    for reason in ("parse_error", "bad_crc", "mavlink1", "unknown_message",
                   "unexpected_message", "wrong_sysid", "wrong_compid", "duplicate",
                   "backwards", "stale"):
        assert r.counters.by_reason[reason] > 0, reason
    # The same stream through the pymavlink-object entry: the same sets and counters.
    slow, slow_sets = hostile_run(seed, "feed_objects")
    assert slow_sets == sets
    assert slow.counters.by_reason == r.counters.by_reason
    assert slow.asm.tally == r.asm.tally


def test_hostile_stream_is_deterministic() -> None:
    a, sets_a = hostile_run(3)
    b, sets_b = hostile_run(3)
    assert sets_a == sets_b
    assert a.counters.detail.tobytes() == b.counters.detail.tobytes()
    assert [x.tobytes() for x in a.asm.mem] == [x.tobytes() for x in b.asm.mem]


def test_random_bytes_never_make_a_set() -> None:
    """What pymavlink's parser lets through random bytes (ids it cannot check the CRC of,
    handed over as UNKNOWN_<id>) is rejected at step 1; nothing is accepted."""
    rng = np.random.default_rng(11)
    r = Receiver(faulty())
    for k in range(400):
        blob = rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8).tobytes()
        assert r.feed_sets(blob) == []
        r.assert_invariants(f"blob {k}")
    t = r.asm.tally
    assert t["sets"] == 0 and sum(t[f"accepted.{k}"] for k in KINDS[:K_OTHER]) == 0
    assert t["rejected_messages"] == t["received"] == r.counters.by_reason["unknown_message"]
    assert r.counters.by_reason["parse_error"] >= 400


def test_one_of_each_rejection_exactly() -> None:
    """One datagram: a good tick (LPN, ATT, IMU, marker), then an ATTITUDE from sysid 2, a
    LOCAL_POSITION_NED from compid 191, an unknown id, a HIL_ACTUATOR_CONTROLS, a MAVLink 1
    marker, a STATUSTEXT from sysid 9, a STATUSTEXT from the plant and a replay of the
    tick's IMU (its own stamp again) and marker: each counted once, one set."""
    sc = faulty()
    (tick,) = plant_packets(sc, 2, hb_every=1000)[1:]
    lpn, att, imu, marker = tick
    extra = [repack(att, sysid=2), repack(lpn, compid=191),
             repack(att, msgid=0x0ABCDE, crc_extra=0),
             repack(att, msgid=mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS),
             v1_marker(4), statustext(b"elsewhere", sysid=9), statustext(b"plant says hi"),
             imu, marker]
    r = Receiver(sc)
    sets = r.feed_sets(b"".join(tick + extra))
    assert len(sets) == 1 and sets[0].valid.all() and sets[0].messages == KINDS[:3]
    assert r.counters.as_dict() == {
        "wrong_sysid": 2, "wrong_compid": 1, "unknown_message": 1, "unexpected_message": 1,
        "mavlink1": 1, "duplicate": 2}
    assert r.counters.by_detail == {
        "ATTITUDE:wrong_sysid": 1, "STATUSTEXT:wrong_sysid": 1,
        "LOCAL_POSITION_NED:wrong_compid": 1, "unknown:unknown_message": 1,
        "other:unexpected_message": 1, "SYSTEM_TIME:mavlink1": 1,
        "HIGHRES_IMU.time:duplicate": 1, "SYSTEM_TIME.time:duplicate": 1}
    assert r.asm.plant_statustext == ["plant says hi"]
    t = r.asm.tally
    assert t["received"] == 13 and t["rejected_messages"] == 8
    r.assert_invariants("end")


def test_signing_receiver_counts_every_unsigned_packet() -> None:
    """With a key, unsigned packets are refused by the parser (never reach the kernel);
    signed ones are assembled as usual."""
    sc = faulty(duration_s=0.2)
    signed = new_mavlink(None, 1, 1, key=KEY)
    s = PlantSession(sc, record=False)
    r = Receiver(sc, key=KEY)
    for _ in range(25):
        (ms,) = r.feed_sets(b"".join(pack_messages(signed, tick_messages(signed, s.tick(), 10))))
        assert ms.valid.all()
        s.apply(hover_command(sc.airframe))
    received = r.asm.tally["received"]
    for pk in plant_packets(sc, 25, hb_every=10):
        assert r.feed_sets(b"".join(pk)) == []
    n_unsigned = sum(len(pk) for pk in plant_packets(sc, 25, hb_every=10))
    assert r.counters.by_reason["unsigned"] == n_unsigned
    assert r.asm.tally["received"] == received
