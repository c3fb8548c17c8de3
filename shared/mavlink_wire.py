"""Unsigned MAVLink 2 fast paths shared by the plant and the companion.

pymavlink builds a message object and walks generic code for every packet it packs or
parses (about 15 us to encode and pack, 25 us to parse one HIL_ACTUATOR_CONTROLS); at
lockstep rates that is most of a tick.  This module owns the two shortcuts both
processes use for the plain case, as :mod:`shared.mavlink_signing` owns signing:

* :class:`FixedFrame` packs one message type from its field values, unsigned, without
  building a message object.  Its output is *byte-identical* to pymavlink's: for an
  unsigned MAVLink 2 ``mav``, ``frame.pack(mav.seq, mav.srcSystem, mav.srcComponent,
  values)`` returns exactly the bytes ``mav.<name>_encode(*values).pack(mav)`` returns
  (same header, same payload with MAVLink 2's trailing zeros stripped, same CRC), and it
  raises the exception class pymavlink's ``pack`` raises for a value that does not fit
  (e.g. ``OverflowError`` for a float past float32).
* :func:`fast_parse` decodes a datagram of well-formed unsigned MAVLink 2 packets of the
  :data:`FAST_DECODE` types into exactly the message objects ``mav.parse_buffer`` would
  return, leaving ``mav`` in the state ``parse_buffer`` leaves it; for anything else it
  returns None without touching ``mav`` and the caller hands the datagram to pymavlink,
  which classifies bad input (BAD_DATA reasons, counters) as it always did.  It is
  :func:`scan` (framing and CRC checked, payloads unpacked, no objects), then
  :func:`messages` (the objects) and :func:`commit` (the parser state); a consumer that
  needs only the field values (the companion's assembler, ``companion.link.Decoder.
  feed_sets``) takes :func:`scan`'s tuples, reading fields by :func:`wire_index`.

Both handle scalar fields and fixed-length numeric arrays (e.g. HIL_ACTUATOR_CONTROLS
``controls``: float[16]); strings (char arrays) are left to pymavlink.  Signing is never
done here: a signed link uses pymavlink for everything.

Wire layout, as pymavlink's generated code lays it out (``pymavlink/dialects/v20/
common.py``): the payload holds the fields in ``ordered_fieldnames`` order (sorted by
type size, extensions last), an array as its elements in a row; ``*_encode`` and the
message constructor take them in ``fieldnames`` (XML) order, an array as one sequence;
``orders[i]`` is the wire position of ``fieldnames[i]`` and ``lengths`` (wire order) the
element count of each wire field.
"""

from __future__ import annotations

import socket
import struct
from collections.abc import Callable, Sequence
from operator import itemgetter
from typing import Any, Final, NamedTuple

from pymavlink.dialects.v20 import common as mavlink2

_V2_MAGIC: Final[int] = 253
_V2_HEADER = struct.Struct("<BBBBBBBHB")   # magic len incompat compat seq sys comp id_lo16 id_hi8
_CRC16 = struct.Struct("<H")
_FRAME_OVERHEAD: Final[int] = 12           # header + CRC (no signature: unsigned only)


def _mcrf4xx_python(buf: bytes, crc: int) -> int:
    """CRC-16/MCRF4XX of ``buf`` from ``crc`` with pymavlink's pure-Python x25crc."""
    c = mavlink2.x25crc()
    c.crc = crc
    c.accumulate(buf)
    return c.crc


# The CRC pymavlink itself uses (fastcrc's mcrf4xx when installed, else its pure-Python
# loop), called directly: building an x25crc object per packet costs more than the CRC.
_mcrf4xx: Callable[[bytes, int], int] = (mavlink2.mcrf4xx if mavlink2.mcrf4xx is not None
                                         else _mcrf4xx_python)


def _check_layout(cls: Any) -> None:
    """Refuse what the fast paths do not reproduce exactly: strings, 1-element arrays."""
    fmt = cls.unpacker.format
    if "s" in fmt or "c" in fmt:
        raise ValueError(f"{cls.msgname}: has string fields (left to pymavlink)")
    if any(n == 1 for n in cls.array_lengths):
        # pymavlink packs element [0] but decodes a scalar: no single behaviour to copy.
        raise ValueError(f"{cls.msgname}: has a 1-element array")


class FixedFrame:
    """Unsigned MAVLink 2 packer of one message type (scalar and fixed-length array fields).

    Parameters
    ----------
    cls : the pymavlink message class, e.g. ``mavlink2.MAVLink_attitude_message``.
    defaults : values of the last ``len(defaults)`` fields (``*_encode`` order): what
        ``*_encode`` uses for omitted trailing extension fields.

    ``pack(seq, sysid, compid, values)`` is byte-identical to
    ``mav.<name>_encode(*values).pack(mav)`` for an unsigned ``mav`` with that ``seq``,
    ``srcSystem`` and ``srcComponent`` (module docstring); ``values`` are in ``*_encode``
    argument order, an array field as one sequence of at least its length (only the first
    elements are packed, as pymavlink does; a shorter one raises IndexError like
    pymavlink).  It does not advance any sequence number: the caller does, as
    ``MAVLink.send`` would.
    """

    def __init__(self, cls: Any, defaults: tuple = ()) -> None:
        _check_layout(cls)
        self.name: str = cls.msgname
        self.msgid: int = cls.id
        self.payload: struct.Struct = cls.unpacker
        self.extra: bytes = bytes((cls.crc_extra,))
        self.defaults: tuple = tuple(defaults)
        self.n_fields: int = len(cls.fieldnames)
        self._id_lo, self._id_hi = cls.id & 0xFFFF, cls.id >> 16
        names = list(cls.fieldnames)
        wire = list(cls.ordered_fieldnames)
        lengths = list(cls.array_lengths)   # wire order, 0 = scalar
        # One step per wire field: (index into values, element getter or None for a scalar).
        # itemgetter(0..L-1) indexes an array the way the generated pack does (x[0], x[1]...),
        # so short sequences and non-sequences fail with pymavlink's exception classes.
        self._steps: tuple[tuple[int, Callable[[Any], tuple] | None], ...] = tuple(
            (names.index(name), itemgetter(*range(n)) if n else None)
            for name, n in zip(wire, lengths))
        self._plain = names == wire and not any(lengths)   # values are the struct's args

    def wire_values(self, values: Sequence[Any]) -> list[Any]:
        """The payload struct's arguments (wire order, arrays spread) from ``*_encode`` values."""
        out: list[Any] = []
        for i, get in self._steps:
            if get is None:
                out.append(values[i])
            else:
                out.extend(get(values[i]))
        return out

    def pack(self, seq: int, sysid: int, compid: int, values: Sequence[Any]) -> bytes:
        """One unsigned MAVLink 2 packet (bytes) of ``values``; see the class docstring."""
        if len(values) < self.n_fields:
            values = tuple(values) + self.defaults[len(values) - self.n_fields:]
        if self._plain:
            payload = self.payload.pack(*values)
        else:
            payload = self.payload.pack(*self.wire_values(values))
        # MAVLink 2 zero truncation; at least one payload byte stays (as pymavlink keeps).
        payload = payload.rstrip(b"\x00") or payload[:1]
        frame = _V2_HEADER.pack(_V2_MAGIC, len(payload), 0, 0, seq, sysid, compid,
                                self._id_lo, self._id_hi) + payload
        return frame + _CRC16.pack(_mcrf4xx(frame[1:] + self.extra, 0xFFFF))


# The plant's sensor messages and end-of-set marker, and the companion's command.
FRAME_LOCAL_POSITION_NED: Final = FixedFrame(mavlink2.MAVLink_local_position_ned_message)
FRAME_ATTITUDE: Final = FixedFrame(mavlink2.MAVLink_attitude_message)
FRAME_HIGHRES_IMU: Final = FixedFrame(mavlink2.MAVLink_highres_imu_message, (0,))   # id = 0
FRAME_SYSTEM_TIME: Final = FixedFrame(mavlink2.MAVLink_system_time_message)
FRAME_HIL_ACTUATOR_CONTROLS: Final = FixedFrame(mavlink2.MAVLink_hil_actuator_controls_message)


# --------------------------------------------------------------------------- decoder
#: Messages :func:`fast_parse` decodes (anything else goes to pymavlink): what the plant
#: sends the companion and what the companion sends the plant, bar STATUSTEXT (a string).
FAST_DECODE: Final[tuple[str, ...]] = ("HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE",
                                       "HIGHRES_IMU", "SYSTEM_TIME", "HIL_ACTUATOR_CONTROLS")

# Attributes pymavlink's ``decode`` sets on a message after constructing it, from the packet.
_PER_PACKET: Final[frozenset[str]] = frozenset(
    ("_signed", "_msgbuf", "_payload", "_crc", "_header"))
_IMMUTABLE = (type(None), bool, int, float, str, bytes, tuple)
#: _ZEROS[k]: k zero bytes, what decode pads a truncated payload with (k <= 255).
_ZEROS: Final[tuple[bytes, ...]] = tuple(bytes(k) for k in range(256))


def _template(cls: Any) -> dict[str, Any] | None:
    """The attribute dict a real ``cls(...)`` call gives (placeholder field values), or None.

    None unless rebuilding instances from it is provably what the constructor does: no
    ``__slots__``, every field stored as passed (checked by identity), every other
    attribute immutable or a shared class attribute (``_fieldnames`` is ``cls.fieldnames``).
    """
    if any("__slots__" in vars(k) for k in cls.__mro__):
        return None
    probe = [[object() for _ in range(n)] if n > 1 else object()
             for n in (cls.lengths[o] for o in cls.orders)]
    try:
        d = dict(vars(cls(*probe)))
    except Exception:  # noqa: BLE001 - a constructor that refuses placeholders: no template
        return None
    if any(d.get(name) is not arg for name, arg in zip(cls.fieldnames, probe)):
        return None
    for key, value in d.items():
        if key in cls.fieldnames or key in _PER_PACKET:
            continue
        if not (isinstance(value, _IMMUTABLE) or value is getattr(cls, key.lstrip("_"), None)):
            return None
    return d


#: One well-formed unsigned MAVLink 2 packet of a datagram, as :func:`scan` finds it:
#: (msgid, sysid, compid, fields, seq, compat, mlen, i, end, crc) -- ``fields`` the payload
#: unpacked by the message's struct (wire order, arrays spread, MAVLink 2 truncation
#: padded), the packet at ``data[i:end]``, ``mlen`` its payload length on the wire.
Frame = tuple[int, int, int, tuple, int, int, int, int, int, int]

#: decode(data, frame) -> message: the pymavlink object of one frame of ``data``.
_Decoder = Callable[[bytes, Frame], Any]


def _decoder(cls: Any) -> _Decoder | None:
    """A decoder of one message type giving exactly what pymavlink's ``decode`` gives.

    pymavlink's ``decode`` is generic: it walks ``orders``/``lengths`` per packet, calls two
    ``__init__`` (with a throw-away MAVLink_header and 15 attribute stores), then sets the
    packet attributes -- about 2/3 of its cost on this machine.  Here that walk is done once:
    the straight-line code for this type is generated (as mavgen generates pymavlink, and
    ``dataclasses`` its ``__init__``) and builds the instance's attribute dict in one
    display, keys in the order the constructor creates them, values as ``decode`` leaves
    them: field ``i`` (``fieldnames`` order) from wire position ``orders[i]``, whose first
    element is at ``sum(lengths[:orders[i]])`` of the unpacked tuple, an array as a list;
    ``_msgbuf``/``_payload``/``_crc``/``_header``/``_signed`` from the packet; the rest as
    the constructor sets them.  None (type left to pymavlink) when :func:`_template` is.
    """
    template = _template(cls)
    if template is None:
        return None
    order_map, len_map = list(cls.orders), list(cls.lengths)
    field_expr = {}
    for name, order in zip(cls.fieldnames, order_map):
        n, tip = len_map[order], sum(len_map[:order])
        field_expr[name] = f"t[{tip}]" if n == 1 else f"list(t[{tip}:{tip + n}])"
    packet_expr = {
        "_signed": "False",
        "_msgbuf": "msgbuf",
        "_payload": "msgbuf[6:-2]",            # pymavlink's offset (6 even for v2), copied
        "_crc": "crc",
        "_header": f"_header({cls.id}, 0, compat, mlen, seq, sysid, compid)",
    }
    env: dict[str, Any] = {"_cls": cls, "_new": object.__new__,
                           "_header": mavlink2.MAVLink_header}
    items = []
    for k, (key, value) in enumerate(template.items()):
        if key in field_expr:
            expr = field_expr[key]
        elif key in packet_expr:
            expr = packet_expr[key]
        elif value is None or value.__class__ in (bool, int, str):
            expr = repr(value)                   # a literal: a constant load, not a lookup
        else:
            env[f"_c{k}"] = value                # the constructor's own value (same object)
            expr = f"_c{k}"
        items.append(f"{key!r}: {expr}")
    src = (
        "def decode(data, frame):\n"
        "    _, sysid, compid, t, seq, compat, mlen, i, end, crc = frame\n"
        "    msgbuf = bytearray(data[i:end])\n"
        "    m = _new(_cls)\n"
        f"    m.__dict__ = {{{', '.join(items)}}}\n"
        "    return m\n")
    exec(compile(src, f"<mavlink_wire decoder of {cls.msgname}>", "exec"), env)  # noqa: S102
    decode = env["decode"]
    decode.source = src                          # for reading and debugging
    return decode


class _FastType(NamedTuple):
    """What :func:`scan` and :func:`messages` need of one :data:`FAST_DECODE` type."""

    decode: _Decoder
    size: int                                  # full payload length, bytes
    extra: bytes                               # CRC extra byte
    unpack: Callable[[bytes], tuple]           # the message's payload struct
    unpack_from: Callable[[bytes, int], tuple]


def _fast_types() -> dict[int, _FastType]:
    """The type table of :func:`scan`: msgid -> :class:`_FastType`."""
    out = {}
    for msgid, cls in mavlink2.mavlink_map.items():
        if cls.msgname not in FAST_DECODE:
            continue
        _check_layout(cls)
        decode = _decoder(cls)
        if decode is not None:
            out[msgid] = _FastType(decode, cls.unpacker.size, bytes((cls.crc_extra,)),
                                   cls.unpacker.unpack, cls.unpacker.unpack_from)
    return out


_FAST_TYPES: Final = _fast_types()


def wire_index(cls: Any) -> dict[str, int]:
    """Field name -> position in the unpacked payload tuple (:data:`Frame` ``fields``).

    From pymavlink's generated layout (``ordered_fieldnames``, ``array_lengths``): an
    array field's position is that of its first element.  Consumers of :func:`scan` read
    fields through this, so the wire order is stated in pymavlink only.
    """
    out, pos = {}, 0
    for name, n in zip(cls.ordered_fieldnames, cls.array_lengths):
        out[name] = pos
        pos += max(n, 1)
    return out


def plain_ready(mav: Any) -> bool:
    """True if ``mav`` is in the state :func:`scan` results apply to: no signing key, no
    callback, no parser bytes left over (the state every datagram of a plain link starts in)."""
    return (mav.signing.secret_key is None and mav.callback is None
            and len(mav.buf) == mav.buf_index)


def scan(data: bytes) -> list[Frame] | None:
    """The packets of a datagram of well-formed unsigned MAVLink 2 :data:`FAST_DECODE` packets.

    One :data:`Frame` per packet (header and CRC checked, payload unpacked), or None as soon
    as anything is not the plain case (a bad prefix or a v1 frame, incompat flags (a
    signature), a length that does not fit, an id outside :data:`FAST_DECODE`, a payload
    longer than the message, a bad CRC).  Pure: no parser state is read or changed; see
    :func:`fast_parse` for what a parser must be like for the result to apply.
    """
    n = len(data)
    i = 0
    out = []
    types = _FAST_TYPES
    crc16 = _mcrf4xx
    unpack_header = _V2_HEADER.unpack_from
    while i < n:
        if n - i < _FRAME_OVERHEAD:
            return None
        magic, mlen, incompat, compat, seq, sysid, compid, id_lo, id_hi = unpack_header(data, i)
        if magic != _V2_MAGIC or incompat:      # v1 / garbage; signed or unknown flags
            return None
        end = i + _FRAME_OVERHEAD + mlen
        if end > n:
            return None
        msgid = id_lo | (id_hi << 16)
        t = types.get(msgid)
        if t is None or mlen > t.size:
            return None
        crc = data[end - 2] | (data[end - 1] << 8)
        if crc16(data[i + 1:end - 2] + t.extra, 0xFFFF) != crc:
            return None
        if mlen == t.size:
            fields = t.unpack_from(data, i + 10)
        else:                                   # MAVLink 2 truncation, padded as decode pads
            fields = t.unpack(data[i + 10:end - 2] + _ZEROS[t.size - mlen])
        out.append((msgid, sysid, compid, fields, seq, compat, mlen, i, end, crc))
        i = end
    return out


def messages(data: bytes, frames: list[Frame]) -> list[Any]:
    """The pymavlink message objects of ``frames`` (:func:`scan` of ``data``)."""
    types = _FAST_TYPES
    return [types[f[0]].decode(data, f) for f in frames]


def commit(mav: Any, n_bytes: int, n_packets: int) -> None:
    """Leave ``mav`` as ``parse_buffer`` leaves it after a datagram of whole v2 packets
    (``n_bytes`` long, ``n_packets`` packets), as if it had parsed them."""
    mav.total_bytes_received += n_bytes
    mav.total_packets_received += n_packets
    mav.buf = bytearray()
    mav.buf_index = 0
    if n_packets:
        mav.expected_length = mavlink2.HEADER_LEN_V2 + 2
    mav.have_prefix_error = False


def fast_parse(mav: Any, data: bytes) -> list[Any] | None:
    """Decode a datagram of well-formed, unsigned MAVLink 2 packets of :data:`FAST_DECODE`.

    Returns the message objects exactly as ``mav.parse_buffer(data)`` would (same classes,
    attributes and their order -- fields, arrays as lists, ``_msgbuf``/``_payload``/
    ``_crc``/``_header``/``_signed`` --, same parser counters and buffer state afterwards),
    or None -- without touching ``mav`` -- as soon as anything is not the plain case (a
    signing key, leftover parser bytes, a callback, or what :func:`scan` declines): the
    caller then hands the datagram to pymavlink, which classifies it as it always did.
    """
    if not plain_ready(mav):
        return None
    frames = scan(data)
    if frames is None:
        return None
    out = messages(data, frames)
    commit(mav, len(data), len(out))
    return out


#: Receive buffer the plant and the companion ask for on their UDP sockets (bytes): a
#: loopback datagram costs its truesize (about 0.8-2.3 KiB for 1-1500 bytes), so the
#: default 208 KiB holds 166-256 datagrams -- one burst of garbage drops the genuine set.
RCVBUF_BYTES: Final[int] = 8 * 1024 * 1024


def set_rcvbuf(sock: socket.socket, size: int = RCVBUF_BYTES) -> int:
    """Ask for a ``size`` receive buffer (SO_RCVBUFFORCE when allowed, else SO_RCVBUF,
    which the kernel caps at net.core.rmem_max); the size granted (getsockopt)."""
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, size)
            break
        except OSError:
            continue
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
