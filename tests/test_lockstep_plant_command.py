"""The plant's lockstep command read (``MavlinkLink.poll_command``) against its reference.

Reference: ``poll()`` then ``_accept_command`` on each message in turn until one answers the
tick (what ``run_lockstep`` did before).  Two plant links receive the same datagrams, one
at a time; after each, both must have returned the same command and agree on every
``LinkStats`` counter, the tlog bytes, the peer and the pymavlink parser state.  Datagrams:
the companion's plain command (right tick, stale tick, invalid motor values), with a
HEARTBEAT, two commands in one datagram, garbage, a cut packet, a bad CRC, an unknown id,
a signed packet, and a signing plant (never the plain path); and the plant's direct
read of its udpin socket against pymavlink's.
"""

from __future__ import annotations

import math
import random
import select
import socket
import struct
from dataclasses import asdict
from pathlib import Path
from typing import Any

import pytest

from companion.link import new_mavlink
from shared import mavlink_wire as wire
from plant_sim import link as plink
from plant_sim.logs import TlogWriter
from plant_sim.physics import hover_command
from shared.scenario import load_scenario
from plant_sim.session import PlantSession
from shared.net import free_udp_port

KEY = bytes(range(1, 33))
_PARSER_STATE = ("buf", "buf_index", "expected_length", "have_prefix_error",
                 "total_packets_received", "total_bytes_received")


def reference_poll_command(link: plink.MavlinkLink, session: PlantSession,
                           t_us: int) -> Any:
    for m in link.poll(0.5):
        c = plink._accept_command(m, session, link.stats, t_us)
        if c is not None:
            return c
    return None


class Twins:
    """Two plant links on their own ports, fed the same datagrams by one sender."""

    def __init__(self, tmp: Path, key: bytes | None = None) -> None:
        self.ports = (free_udp_port(), free_udp_port())
        self.links = [plink.MavlinkLink(f"udpin:127.0.0.1:{p}", signing_key=key,
                                        tlog=TlogWriter(tmp / f"plant{i}.tlog"))
                      for i, p in enumerate(self.ports)]
        self.tlogs = [tmp / f"plant{i}.tlog" for i in range(2)]
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.session = PlantSession(load_scenario("paper"), record=False)
        self.plain = 0          # commands poll_command took without a message object
        new_poll = self.links[1]._poll

        def counted(timeout_s: float, plain: bool) -> list[Any]:
            out = new_poll(timeout_s, plain)
            self.plain += sum(type(m) is tuple for m in out)
            return out

        self.links[1]._poll = counted  # type: ignore[method-assign]

    def close(self) -> None:
        self.tx.close()
        for lk in self.links:
            lk.close()
            if lk.tlog is not None:
                lk.tlog.close()

    def send(self, data: bytes, t_us: int) -> Any:
        for p in self.ports:
            self.tx.sendto(data, ("127.0.0.1", p))
        ref, new = self.links
        ref.stamp_us = new.stamp_us = t_us
        got_ref = reference_poll_command(ref, self.session, t_us)
        before = new.stats.rx_packets
        got_new = new.poll_command(0.5, self.session, t_us)
        assert new.stats.rx_packets >= before
        assert got_new == got_ref, data.hex()
        assert asdict(new.stats) == asdict(ref.stats), data.hex()
        assert new.peer == ref.peer
        for name in _PARSER_STATE:
            assert getattr(new.mav, name) == getattr(ref.mav, name), name
        return got_new

    def same_tlogs(self) -> bool:
        for lk in self.links:
            lk.tlog._fh.flush()          # noqa: SLF001 - flush to compare the files
        return self.tlogs[0].read_bytes() == self.tlogs[1].read_bytes()


def command(enc: Any, t_us: int, motors: tuple[float, ...], flags: int = 1) -> bytes:
    buf = wire.FRAME_HIL_ACTUATOR_CONTROLS.pack(enc.seq, enc.srcSystem, enc.srcComponent,
                                                (t_us, motors + (0.0,) * 12, 0, flags))
    enc.seq = (enc.seq + 1) % 256
    return buf


def test_poll_command_matches_poll_and_accept(tmp_path: Path) -> None:
    tw = Twins(tmp_path)
    rng = random.Random(11)
    enc = new_mavlink()
    signed = new_mavlink(key=KEY)
    hover = hover_command(tw.session.scenario.airframe)
    try:
        # The companion announces itself first (the plant learns its address from it).
        hb = enc.heartbeat_encode(18, 8, 0, 0, 4).pack(enc)
        assert tw.send(hb, 0) is None
        accepted = 0
        for k in range(1, 400):
            t_us = 4000 * k
            good = command(enc, t_us, hover)
            kind = rng.randrange(12)
            if kind == 0:
                data = command(enc, t_us - 4000, hover)                 # stale
            elif kind == 1:
                data = command(enc, t_us, (math.nan, 0.5, 0.5, 0.5))  # invalid
            elif kind == 2:
                data = command(enc, t_us, (-0.2, 0.5, 0.5, 0.5))
            elif kind == 3:
                data = hb + good                                        # two packets
            elif kind == 4:
                data = command(enc, t_us - 4000, hover) + good          # stale, then good
            elif kind == 5:
                data = good + command(enc, t_us, hover)                 # good twice
            elif kind == 6:
                data = good[:rng.randrange(1, len(good))]               # cut
            elif kind == 7:
                b = bytearray(good)
                b[rng.randrange(10, len(b))] ^= 0x40                    # bad CRC
                data = bytes(b)
            elif kind == 8:
                data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60)))
            elif kind == 9:
                b = bytearray(good)                                     # unknown id
                b[7:10] = b"\xde\xbc\x0a"
                crc = wire._mcrf4xx(bytes(b[1:-2]) + b"\x00", 0xFFFF)
                data = bytes(b[:-2]) + struct.pack("<H", crc)
            elif kind == 10:
                data = signed.hil_actuator_controls_encode(
                    t_us, list(hover) + [0.0] * 12, 0, 1).pack(signed)
            else:
                data = good
            accepted += tw.send(data, t_us) is not None
        s = tw.links[0].stats
        assert accepted > 100 and s.rx_commands_stale > 0 and s.rx_commands_invalid > 0
        assert 100 < tw.plain < 399
        assert s.rx_bad_data > 0 and s.rx_unknown_id > 0
        assert tw.same_tlogs()
    finally:
        tw.close()


@pytest.mark.parametrize("signed_commands", [True, False], ids=["signed", "unsigned"])
def test_signing_plant_matches_too(tmp_path: Path, signed_commands: bool) -> None:
    tw = Twins(tmp_path, key=KEY)
    enc = new_mavlink(key=KEY if signed_commands else None)
    hover = hover_command(tw.session.scenario.airframe)
    try:
        tw.send(enc.heartbeat_encode(18, 8, 0, 0, 4).pack(enc), 0)
        got = [tw.send(enc.hil_actuator_controls_encode(4000 * k, list(hover) + [0.0] * 12,
                                                        0, 1).pack(enc), 4000 * k)
               for k in range(1, 30)]
        assert all(g is not None for g in got) == signed_commands
        assert tw.plain == 0
        assert tw.same_tlogs()
    finally:
        tw.close()


def test_udp_server_recv_is_pymavlinks_recv() -> None:
    """The plant's direct read of its udpin socket gives what mavudp.recv gives: the
    datagram, the sender recorded as a client, "" when nothing is waiting."""
    from pymavlink import mavutil

    conns = [mavutil.mavlink_connection(f"udpin:127.0.0.1:{free_udp_port()}")
             for _ in range(2)]
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        reads = (conns[0].recv, lambda: plink._udp_server_recv(conns[1]))
        for payload in (b"\xfd\x01abc", b"", bytes(range(256)) * 4):
            got = []
            for conn, read in zip(conns, reads):
                tx.sendto(payload, ("127.0.0.1", conn.port.getsockname()[1]))
                select.select([conn.port], [], [], 2.0)
                got.append((read(), read()))
            assert got[0] == got[1] == (payload, "")
        assert conns[0].clients == conns[1].clients == {("127.0.0.1", tx.getsockname()[1])}
        assert set(conns[1].clients_last_alive) == conns[1].clients
    finally:
        tx.close()
        for c in conns:
            c.close()
