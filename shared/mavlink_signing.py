"""MAVLink 2 signing as both processes use it: the key file format and the signature check.

Key file: exactly 32 bytes is the raw key; otherwise the stripped UTF-8 text is either 64 hex
digits (the key) or a passphrase whose SHA-256 is the key (as MAVProxy's ``signing setup``).

:func:`configure_signing` signs every outgoing packet and accepts only packets signed with
the key.  It replaces pymavlink's ``check_signature``: pymavlink 2.4 records a stream's
timestamp *before* comparing the HMAC, so one wrongly signed packet with a future timestamp
would make every genuine packet of that stream look like a replay; here only a correctly
signed packet moves the replay window.
"""

from __future__ import annotations

import hashlib
import os
import re
import time
import types
from pathlib import Path
from typing import Any

from design.errors import SigningKeyError

_HEX_KEY = re.compile(r"^[0-9a-fA-F]{64}$")
#: Seconds from the Unix epoch to the MAVLink signing epoch (2015-01-01 UTC).
_SIGNING_EPOCH_S = 1420070400


def parse_signing_key(data: bytes) -> bytes:
    """32-byte key from the bytes of a key file (format in the module docstring)."""
    if len(data) == 32:
        return bytes(data)
    try:
        text = data.decode("utf-8").strip()
    except UnicodeDecodeError as exc:
        raise SigningKeyError("signing key file is neither 32 raw bytes nor UTF-8 text") from exc
    if not text:
        raise SigningKeyError("empty signing key file")
    if _HEX_KEY.match(text):
        return bytes.fromhex(text)
    return hashlib.sha256(text.encode("utf-8")).digest()


def load_signing_key(path: str | Path) -> bytes:
    """Read a signing key file; errors name the file."""
    try:
        return parse_signing_key(Path(path).read_bytes())
    except FileNotFoundError as exc:
        raise SigningKeyError(f"{path}: signing key file not found") from exc
    except OSError as exc:
        raise SigningKeyError(f"{path}: cannot read signing key file: {exc}") from exc
    except SigningKeyError as exc:
        raise SigningKeyError(f"{path}: {exc}") from exc


def write_signing_key(path: str | Path, key: bytes | None = None) -> bytes:
    """Write ``key`` (32 bytes; random if None) as 64 hex digits, mode 0600; return it."""
    key = os.urandom(32) if key is None else bytes(key)
    if len(key) != 32:
        raise SigningKeyError("a MAVLink 2 signing key has 32 bytes")
    fd = os.open(Path(path), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return key


def signing_timestamp_now() -> int:
    """MAVLink signing timestamp: 10 us units since 2015-01-01 UTC (the pymavlink rule)."""
    return int(max(time.time() - _SIGNING_EPOCH_S, 0.0) * 100_000)


def check_signature_first(mav: Any, msgbuf: bytearray, src_system: int,
                          src_component: int) -> bool:
    """pymavlink's ``check_signature`` with the HMAC checked before the replay window."""
    s = mav.signing
    h = hashlib.sha256()
    h.update(s.secret_key)
    h.update(msgbuf[:-6])
    if h.digest()[:6] != bytes(msgbuf[-6:]):
        return False
    tlow, thigh = mav.mav_sign_unpacker.unpack(msgbuf[-12:-6])
    timestamp = tlow + (thigh << 32)
    stream_key = (msgbuf[-13], src_system, src_component)
    last = s.stream_timestamps.get(stream_key)
    if last is not None and timestamp <= last:
        return False  # replayed or reordered
    if last is None and timestamp + 6000 * 1000 < s.timestamp:
        return False  # a new stream more than a minute behind us
    s.stream_timestamps[stream_key] = timestamp
    s.timestamp = max(s.timestamp, timestamp)
    return True


def configure_signing(mav: Any, key: bytes | None, link_id: int = 0,
                      count_unsigned: bool = False) -> None:
    """Sign outgoing and require signed incoming packets on ``mav`` (key None: signing off).

    ``count_unsigned`` routes unsigned packets through pymavlink's callback so that its
    ``reject_count`` counts them (the callback always refuses).
    """
    if key is None:
        mav.signing.secret_key = None
        mav.signing.sign_outgoing = False
        mav.signing.allow_unsigned_callback = None
        return
    mav.signing.secret_key = bytes(key)
    mav.signing.sign_outgoing = True
    mav.signing.allow_unsigned_callback = (lambda _mav, _msgid: False) if count_unsigned else None
    mav.signing.link_id = int(link_id)
    mav.signing.timestamp = signing_timestamp_now()
    mav.check_signature = types.MethodType(check_signature_first, mav)
