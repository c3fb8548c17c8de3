"""shared.mavlink_wire against pymavlink, differentially (no mocks, real pymavlink objects).

* ``FixedFrame.pack`` must give the bytes of ``mav.<name>_encode(*values).pack(mav)`` for an
  unsigned MAVLink 2 ``mav`` (byte-identical), and raise the same exception class when
  pymavlink's pack raises.
* ``fast_parse`` must give what ``parse_buffer`` gives on a twin parser -- message classes,
  every attribute and its order, the header, ``get_srcSystem``/``get_srcComponent``/``get_seq``
  -- and leave the parser counters and buffer state as ``parse_buffer`` leaves them; for
  anything it does not handle it must return None and leave the parser untouched.
"""

from __future__ import annotations

import math
import random
import socket
import struct
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

import companion.link as clink
import plant_sim.link as plink
from companion.assembly import RejectCounters
from shared import mavlink_wire as wire
from shared.mavlink_signing import configure_signing

KEY = bytes(range(32))
F32_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]
F32_TINY = struct.unpack("<f", b"\x01\x00\x00\x00")[0]        # smallest subnormal
#: Parser state parse_buffer changes (what fast_parse must reproduce or leave alone).
STATE = ("buf", "buf_index", "expected_length", "have_prefix_error", "total_bytes_received",
         "total_packets_received", "total_receive_errors", "seq")


def new_mav(sysid: int = 1, compid: int = 1, key: bytes | None = None) -> mavlink2.MAVLink:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.robust_parsing = True
    if key is not None:
        configure_signing(mav, key)
    return mav


def state(mav: mavlink2.MAVLink) -> dict:
    return {k: (bytes(v) if isinstance(v, bytearray) else v)
            for k, v in ((k, getattr(mav, k)) for k in STATE)}


def msg_state(m) -> tuple:
    """Everything of a decoded message: attributes in order, the header's, the accessors."""
    d = dict(vars(m))
    header = vars(d.pop("_header"))
    return (type(m), list(vars(m)), d, header, m.get_srcSystem(), m.get_srcComponent(),
            m.get_seq(), m.get_type(), bytes(m.get_msgbuf()))


def assert_same_parse(data: bytes, fast_mav=None, ref_mav=None) -> list:
    """fast_parse on one parser, parse_buffer on a twin: same messages, same state after."""
    fast_mav = fast_mav or new_mav()
    ref_mav = ref_mav or new_mav()
    assert state(fast_mav) == state(ref_mav)
    fast = wire.fast_parse(fast_mav, data)
    ref = ref_mav.parse_buffer(data) or []
    assert fast is not None
    assert [msg_state(m) for m in fast] == [msg_state(m) for m in ref]
    assert state(fast_mav) == state(ref_mav)
    return fast


def random_controls(rng: random.Random) -> list[float]:
    pool = (0.0, 0.0, 0.0, -0.0, 1.0, -1.0, F32_MAX, -F32_MAX, F32_TINY, math.inf, -math.inf,
            1e-40, 0.5)
    return [rng.choice(pool) if rng.random() < 0.5 else rng.uniform(-2.0, 2.0)
            for _ in range(16)]


def random_hil_args(rng: random.Random) -> tuple:
    t = rng.choice((0, 1, 2 ** 64 - 1, rng.randrange(2 ** 64), rng.randrange(2 ** 40)))
    flags = rng.choice((0, 1, 2 ** 64 - 1, rng.randrange(2 ** 64)))
    mode = rng.choice((0, 255, rng.randrange(256)))
    return t, random_controls(rng), mode, flags


# --------------------------------------------------------------------------- packer
def test_hil_actuator_controls_pack_is_byte_identical_to_pymavlink() -> None:
    rng = random.Random(1)
    frame = wire.FRAME_HIL_ACTUATOR_CONTROLS
    for k in range(5000):
        mav = new_mav(rng.randrange(256), rng.randrange(256))
        mav.seq = rng.randrange(256)
        args = random_hil_args(rng)
        if k % 7 == 0:                      # all zeros but one: MAVLink 2 truncates hard
            args = (0, [0.0] * 16, 0, rng.choice((0, 1)))
        ref = mav.hil_actuator_controls_encode(*args).pack(mav)
        got = frame.pack(mav.seq, mav.srcSystem, mav.srcComponent, args)
        assert got == ref, args
        # controls as a tuple (what the companion passes) gives the same bytes
        assert frame.pack(mav.seq, mav.srcSystem, mav.srcComponent,
                          (args[0], tuple(args[1]), args[2], args[3])) == ref


def test_all_zero_payload_keeps_one_byte_like_pymavlink() -> None:
    mav = new_mav()
    ref = mav.hil_actuator_controls_encode(0, [0.0] * 16, 0, 0).pack(mav)
    assert ref[1] == 1
    assert wire.FRAME_HIL_ACTUATOR_CONTROLS.pack(0, 1, 1, (0, [0.0] * 16, 0, 0)) == ref


@pytest.mark.parametrize("args", [
    (0, [1e39] + [0.0] * 15, 0, 0),          # float32 overflow
    (0, [0.0] * 15 + [-1e300], 0, 0),
    (-1, [0.0] * 16, 0, 0),                  # uint64 out of range
    (2 ** 64, [0.0] * 16, 0, 0),
    (0, [0.0] * 16, 256, 0),                 # uint8 out of range
    (0, [0.0] * 15, 0, 0),                   # short array
    (0, 3.0, 0, 0),                          # not a sequence
    (0, [0.0] * 16, 0, "x"),                 # wrong type
])
def test_pack_raises_what_pymavlink_raises(args) -> None:
    mav = new_mav()
    with pytest.raises(Exception) as ref:
        mav.hil_actuator_controls_encode(*args).pack(mav)
    with pytest.raises(Exception) as got:
        wire.FRAME_HIL_ACTUATOR_CONTROLS.pack(0, 1, 1, args)
    assert type(got.value) is type(ref.value)


def test_sensor_frames_stay_byte_identical() -> None:
    rng = random.Random(2)
    f = lambda: rng.choice((0.0, rng.uniform(-1e3, 1e3), F32_MAX))
    for _ in range(1000):
        mav = new_mav()
        mav.seq = rng.randrange(256)
        cases = [
            (wire.FRAME_LOCAL_POSITION_NED, mav.local_position_ned_encode,
             (rng.randrange(2 ** 32),) + tuple(f() for _ in range(6))),
            (wire.FRAME_ATTITUDE, mav.attitude_encode,
             (rng.randrange(2 ** 32),) + tuple(f() for _ in range(6))),
            (wire.FRAME_HIGHRES_IMU, mav.highres_imu_encode,
             (rng.randrange(2 ** 64),) + tuple(f() for _ in range(13)) + (rng.randrange(2 ** 16),)),
            (wire.FRAME_SYSTEM_TIME, mav.system_time_encode, (0, rng.randrange(2 ** 32))),
        ]
        for frame, encode, values in cases:
            assert frame.pack(mav.seq, 1, 1, values) == encode(*values).pack(mav)


def test_string_messages_are_refused() -> None:
    with pytest.raises(ValueError):
        wire.FixedFrame(mavlink2.MAVLink_statustext_message)


def test_companion_sends_the_pymavlink_bytes_with_the_same_sequence() -> None:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    ep = clink.MavlinkEndpoint(f"udpout:127.0.0.1:{rx.getsockname()[1]}", RejectCounters())
    try:
        twin = new_mav(clink.COMPANION_SYSID, clink.COMPANION_COMPID)
        rng = random.Random(3)
        for k in range(300):
            motors = [rng.choice((0.0, 1.0, rng.random())) for _ in range(4)]
            t_us, lockstep = rng.randrange(2 ** 40), bool(k % 2)
            ep.send_actuator_controls(t_us, motors, lockstep)
            ref = twin.hil_actuator_controls_encode(t_us, motors + [0.0] * 12, 0,
                                                    int(lockstep)).pack(twin)
            twin.seq = (twin.seq + 1) % 256
            assert rx.recv(4096) == ref
        assert ep.mav.seq == twin.seq == 300 % 256
        assert ep.mav.total_packets_sent == 300
        assert ep.sent["HIL_ACTUATOR_CONTROLS"] == 300
    finally:
        ep.close()
        rx.close()


def test_old_import_places_still_work() -> None:
    assert plink.FixedFrame is wire.FixedFrame
    assert plink.FRAME_HIGHRES_IMU is wire.FRAME_HIGHRES_IMU
    assert plink.FRAME_SYSTEM_TIME is wire.FRAME_SYSTEM_TIME
    assert clink.fast_parse is wire.fast_parse
    assert clink.FAST_DECODE == wire.FAST_DECODE


# --------------------------------------------------------------------------- decoder
def encoded_messages(mav: mavlink2.MAVLink, rng: random.Random) -> list:
    """One message of every FAST_DECODE type with random (incl. zero and extreme) fields."""
    f = lambda: rng.choice((0.0, -0.0, F32_MAX, math.inf, rng.uniform(-1e3, 1e3)))
    return [
        mav.heartbeat_encode(rng.randrange(256), rng.randrange(256), rng.randrange(256),
                             rng.choice((0, rng.randrange(2 ** 32))), rng.randrange(256)),
        mav.local_position_ned_encode(rng.randrange(2 ** 32), *(f() for _ in range(6))),
        mav.attitude_encode(rng.randrange(2 ** 32), *(f() for _ in range(6))),
        mav.highres_imu_encode(rng.randrange(2 ** 64), *(f() for _ in range(13)),
                               rng.randrange(2 ** 16), rng.randrange(256)),
        mav.system_time_encode(rng.choice((0, rng.randrange(2 ** 64))), rng.randrange(2 ** 32)),
        mav.hil_actuator_controls_encode(*random_hil_args(rng)),
    ]


def test_every_fast_type_has_a_decoder() -> None:
    names = {mavlink2.mavlink_map[i].msgname for i in wire._FAST_TYPES}
    assert names == set(wire.FAST_DECODE)


def test_decode_identity_for_hil_actuator_controls() -> None:
    rng = random.Random(4)
    fast_mav, ref_mav = new_mav(), new_mav()            # kept: counters accumulate
    for _ in range(3000):
        tx = new_mav(rng.randrange(256), rng.randrange(256))
        tx.seq = rng.randrange(256)
        data = tx.hil_actuator_controls_encode(*random_hil_args(rng)).pack(tx)
        (m,) = assert_same_parse(data, fast_mav, ref_mav)
        assert type(m.controls) is list and len(m.controls) == 16
    assert fast_mav.total_packets_received == 3000


def test_decode_identity_for_mixed_datagrams_of_all_types() -> None:
    rng = random.Random(5)
    fast_mav, ref_mav = new_mav(), new_mav()
    for _ in range(1000):
        tx = new_mav(rng.randrange(256), rng.randrange(256))
        msgs = encoded_messages(tx, rng)
        rng.shuffle(msgs)
        packets = []
        for m in msgs[:rng.randrange(1, len(msgs) + 1)]:
            packets.append(m.pack(tx))
            tx.seq = (tx.seq + 1) % 256
        assert_same_parse(b"".join(packets), fast_mav, ref_mav)


def test_decode_after_pymavlink_handled_bad_input_matches() -> None:
    # A garbage datagram through parse_buffer first (both parsers), then a good one fast.
    fast_mav, ref_mav = new_mav(), new_mav()
    for m in (fast_mav, ref_mav):
        m.parse_buffer(b"\x00garbage\x01")
        m.buf, m.buf_index = bytearray(), 0       # what the callers do for a datagram
    tx = new_mav()
    assert_same_parse(tx.hil_actuator_controls_encode(7, [0.5] * 16, 0, 1).pack(tx),
                      fast_mav, ref_mav)


def assert_declined(data: bytes, mav=None) -> None:
    mav = mav or new_mav()
    before = state(mav)
    assert wire.fast_parse(mav, data) is None
    assert state(mav) == before


def good_packet(tx=None) -> bytes:
    tx = tx or new_mav(1, 191)
    return tx.hil_actuator_controls_encode(123, [0.25, 0.5, 0.75, 1.0] + [0.0] * 12, 0,
                                           1).pack(tx)


def test_signed_packets_are_declined() -> None:
    tx = new_mav(1, 191, key=KEY)
    signed = good_packet(tx)
    assert signed[2] & mavlink2.MAVLINK_IFLAG_SIGNED
    assert_declined(signed)                          # unsigned receiver, signed packet
    assert_declined(good_packet(), new_mav(key=KEY))  # receiver with a key: never fast


def test_bad_crc_is_declined() -> None:
    data = bytearray(good_packet())
    for pos in (1 + 2, 12, len(data) - 1, len(data) - 2):     # header, payload, CRC bytes
        bad = bytearray(data)
        bad[pos] ^= 0x01
        assert_declined(bytes(bad))


def test_truncated_datagrams_are_declined() -> None:
    data = good_packet()
    for cut in range(1, len(data)):
        assert_declined(data[:cut])
        assert_declined(data + data[:cut])           # a whole packet, then a cut one


def test_unknown_and_unhandled_ids_are_declined() -> None:
    tx = new_mav()
    sys_status = tx.sys_status_encode(*([0] * 13)).pack(tx)          # known, not fast
    statustext = tx.statustext_encode(6, b"hello").pack(tx)          # has a string
    assert_declined(sys_status)
    assert_declined(statustext)
    assert_declined(good_packet() + statustext)
    # An id no dialect message has, with a valid CRC for a made-up CRC extra.
    payload = b"\x01\x02"
    header = struct.pack("<BBBBBBBHB", 253, len(payload), 0, 0, 0, 1, 1, 0xBEEF, 0x7F)
    crc = mavlink2.x25crc(header[1:] + payload + b"\x00").crc
    assert_declined(header + payload + struct.pack("<H", crc))


def test_v1_frames_and_garbage_are_declined() -> None:
    tx = new_mav()
    v1 = tx.hil_actuator_controls_encode(5, [0.5] * 16, 0, 1).pack(tx, force_mavlink1=True)
    assert v1[0] == 0xFE
    assert_declined(v1)
    assert_declined(b"\x00" + good_packet())
    assert_declined(good_packet() + b"\x00")
    assert_declined(b"\xfd" + bytes(20))


def test_payload_longer_than_the_message_is_declined() -> None:
    msg = good_packet()
    payload = msg[10:-2] + bytes(90 - (len(msg) - 12))              # 90 > 81 bytes
    header = struct.pack("<BBBBBBBHB", 253, len(payload), 0, 0, 0, 1, 191, 93, 0)
    crc = mavlink2.x25crc(header[1:] + payload + bytes((47,))).crc
    assert_declined(header + payload + struct.pack("<H", crc))


def test_leftover_parser_bytes_are_declined() -> None:
    mav = new_mav()
    data = good_packet()
    mav.parse_buffer(data[:7])                       # half a packet waiting in the parser
    assert mav.buf_len() > 0
    assert_declined(good_packet(), mav)


def test_a_parser_callback_is_declined() -> None:
    mav = new_mav()
    mav.set_callback(lambda m: None)
    assert_declined(good_packet(), mav)


# --------------------------------------------------------------------------- the plant link
def test_plant_link_takes_the_companion_command_through_the_fast_path() -> None:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    link = plink.MavlinkLink(f"udpin:127.0.0.1:{port}")
    ep = clink.MavlinkEndpoint(f"udpout:127.0.0.1:{port}", RejectCounters())
    try:
        ep.heartbeat(0.0)
        ep.send_actuator_controls(4000, [0.25, 0.5, 0.75, 1.0], True)
        got: list = []
        deadline = time.monotonic() + 5.0
        while len(got) < 1 and time.monotonic() < deadline:
            got.extend(link.poll(0.2))
        (m,) = got
        assert m.get_type() == "HIL_ACTUATOR_CONTROLS"
        assert (m.time_usec, m.controls[:4], m.flags) == (4000, [0.25, 0.5, 0.75, 1.0], 1)
        assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)
        s = link.stats
        assert (s.rx_packets, s.rx_heartbeats, s.rx_bad_data, s.rx_other) == (2, 1, 0, 0)
        assert link.peer == (1, 191)
        assert link.mav.total_packets_received == 2
        assert link.mav.buf_len() == 0
    finally:
        ep.close()
        link.close()
