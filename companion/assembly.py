"""Measurement sets from plant messages: the Python shell around the compiled assembly.

Every rule (stamps, source, freshness, NaN and range checks, barometer home, conversions,
holds, sensor timeouts, rejection counters) is written once, in
:mod:`companion.assembly_kernels` (its docstring is the rule table).  Here:

* :class:`Assembler` owns the kernel memory and its output rows, flattens messages into
  the kernel's input -- ``shared.mavlink_wire.scan`` frames of a datagram
  (:meth:`Assembler.ingest_frames`, the live path) or decoded pymavlink messages
  (:meth:`Assembler.ingest`) -- and turns the kernel's outputs into
  :class:`MeasurementSet` objects;
* :class:`RejectCounters` owns the counters the kernel increments (by reason, and by where
  and reason), shared with the decoder (:mod:`companion.link`), which counts what the
  parser refuses (:func:`classify_bad_data`).

Pure: no sockets, no clocks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Final

import numpy as np

# The configuration and tables are re-exported: callers take them from here.
from companion.assembly_kernels import (  # noqa: F401
    _F_HOME, _P_HOLD, _S_FINISHED, _S_HOME_SET, CLOSED_BY, COUNTS, K_HEARTBEAT, K_STATUSTEXT,
    K_UNKNOWN, KINDS, N_REASON, N_WHERE, REJECT_REASONS, SENSORS, WHERE, AssemblyConfig,
    FieldLimits, assembly_memory, counts, flush, ingest_records, invalid_sensor_names,
    message_kind, message_names, part, payload_fields, reset_time_base)
from design.measurements import N_CHANNEL
from shared.mavlink_wire import Frame

_MAVLINK1_MAGIC: Final[int] = 0xFE
_MAVLINK2_MAGIC: Final[int] = 0xFD
_IFLAG_SIGNED: Final[int] = 0x01
#: Messages one kernel call takes at most (a longer datagram goes in several calls).
_BATCH: Final[int] = 64
_STATUSTEXT_KEPT: Final[int] = 20
_REASON_INDEX: Final[dict[str, int]] = {r: i for i, r in enumerate(REJECT_REASONS)}
_WHERE_INDEX: Final[dict[str, int]] = {w: i for i, w in enumerate(WHERE)}


class RejectCounters:
    """Rejected input: ``reasons`` (N_REASON,) by :data:`REJECT_REASONS`, ``detail``
    (N_WHERE, N_REASON) by :data:`WHERE` and reason (int64 arrays the kernel counts in)."""

    def __init__(self) -> None:
        self.reasons = np.zeros(N_REASON, dtype=np.int64)
        self.detail = np.zeros((N_WHERE, N_REASON), dtype=np.int64)

    def count(self, reason: str, where: str | None = None) -> None:
        """Count one item the parser refused (a packet, a datagram's leftover bytes)."""
        r = _REASON_INDEX[reason]
        self.reasons[r] += 1
        if where is not None:
            self.detail[_WHERE_INDEX[where], r] += 1

    @property
    def by_reason(self) -> dict[str, int]:
        """Every reason with its count, :data:`REJECT_REASONS` order."""
        return dict(zip(REJECT_REASONS, self.reasons.tolist()))

    @property
    def by_detail(self) -> dict[str, int]:
        """``<where>:<reason>`` -> count, non-zero entries only."""
        w, r = np.nonzero(self.detail)
        return {f"{WHERE[i]}:{REJECT_REASONS[j]}": int(self.detail[i, j])
                for i, j in zip(w.tolist(), r.tolist())}

    @property
    def total(self) -> int:
        return int(self.reasons.sum())

    def as_dict(self) -> dict[str, int]:
        """Non-zero reasons only (what status payloads and summaries carry)."""
        return {k: v for k, v in self.by_reason.items() if v}


@dataclass
class MeasurementSet:
    """One measurement set: everything the plant sent for one sensor time stamp.

    ``y`` (14,) in CHANNEL_NAMES order, ENU/FLU, SI units (m, rad, m/s, rad/s), angles
    wrapped to [-pi, pi) (the caller unwraps them near its estimate); ``valid`` (14,) bool.
    """

    t_us: int                  # sensor time of the set, us (the answer's time_usec)
    t_s: float                 # the same in s
    key_ms: int                # set key (ms)
    y: np.ndarray
    valid: np.ndarray
    messages: tuple[str, ...]  # sensor message types accepted into this set (KINDS order)
    closed_by: str             # "marker" | "later" | "flush"
    invalid_sensors: tuple[str, ...] = ()


def classify_bad_data(reason: str, data: bytes | bytearray) -> str:
    """Rejection reason of a pymavlink BAD_DATA record (its ``reason`` text and raw bytes)."""
    text = reason.lower()
    if "signature" in text:
        signed = (len(data) > 2 and data[0] == _MAVLINK2_MAGIC
                  and bool(data[2] & _IFLAG_SIGNED))
        return "bad_signature" if signed else "unsigned"
    if "crc" in text:
        return "bad_crc"
    return "parse_error"


_invalid_names = lru_cache(maxsize=None)(invalid_sensor_names)
_message_names = lru_cache(maxsize=None)(message_names)


class Assembler:
    """Validate messages and assemble measurement sets (rules: :mod:`companion.assembly_kernels`).

    Parameters
    ----------
    config : the assembly's tunables (plant ids, barometer home, limits, timeouts).
    counters : where rejections are counted (shared with the decoder); new if None.
    y_init : (14,) ENU/FLU SI, what invalid channels carry before their first valid value
        (zeros if None).
    """

    def __init__(self, config: AssemblyConfig | None = None,
                 counters: RejectCounters | None = None,
                 y_init: np.ndarray | None = None) -> None:
        self.cfg = config or AssemblyConfig()
        self.counters = counters if counters is not None else RejectCounters()
        y0 = np.zeros(N_CHANNEL) if y_init is None else y_init
        self.mem = assembly_memory(self.cfg, y0, self.counters.detail, rows=_BATCH + 1)
        self.plant_statustext: list[str] = []
        self._ingest = self._compiled()
        # What the kernel reads of a pymavlink message, per kind: its payload field names.
        self._fields = tuple(payload_fields(k) for k in range(len(KINDS)))

    # ------------------------------------------------------------------ state
    def reset_time_base(self) -> None:
        """Forget stamps and the pending set (after a link loss: accept a restarted plant)."""
        reset_time_base(self.mem)

    @property
    def home_alt_m(self) -> float | None:
        """Barometer home altitude (m AMSL) in use; None until zeroed (zero-at-start mode)."""
        return float(self.mem.fstate[_F_HOME]) if self.mem.state[_S_HOME_SET] else None

    @property
    def plant_finished(self) -> bool:
        """True after a plant HEARTBEAT with MAV_STATE_POWEROFF, until its next set."""
        return bool(self.mem.state[_S_FINISHED])

    @property
    def tally(self) -> dict[str, int]:
        """The kernel's counts (:data:`companion.assembly_kernels.COUNTS`)."""
        return dict(zip(COUNTS, counts(self.mem).tolist()))

    @property
    def stats(self) -> dict[str, int]:
        """Sets emitted, sets with no valid channel, HEARTBEATs and STATUSTEXTs accepted,
        HIGHRES_IMU field groups not fresh."""
        c = self.tally
        return {"sets": c["sets"], "empty_sets": c["empty_sets"],
                "heartbeats": c["accepted.HEARTBEAT"], "statustext": c["accepted.STATUSTEXT"],
                "not_updated": c["not_updated"]}

    @property
    def accepted(self) -> dict[str, int]:
        """Accepted sensor messages and markers, by type."""
        c = self.tally
        return {k: c[f"accepted.{k}"] for k in KINDS[:K_HEARTBEAT]}

    # ------------------------------------------------------------------ entry points
    def ingest_frames(self, frames: Sequence[Frame]) -> list[MeasurementSet]:
        """The packets of one datagram (:func:`shared.mavlink_wire.scan`: framing, CRC and
        MAVLink 2 already checked, unsigned) -> the sets they complete."""
        out: list[MeasurementSet] = []
        for start in range(0, len(frames), _BATCH):
            flat: list[float] = []
            chunk = frames[start:start + _BATCH]
            for f in chunk:
                kind = message_kind(f[0])
                flat += (kind, f[1], f[2], 2)
                if kind <= K_HEARTBEAT:
                    flat += f[3]
            out += self._run(flat, len(chunk))
        return out

    def ingest(self, msg: Any) -> list[MeasurementSet]:
        """One decoded pymavlink message -> the sets it completes (0, 1 or 2)."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counters.count(classify_bad_data(str(getattr(msg, "reason", "")),
                                                  bytes(getattr(msg, "data", b""))))
            return []
        kind = K_UNKNOWN if mtype.startswith("UNKNOWN") else message_kind(msg.get_msgId())
        buf = getattr(msg, "_msgbuf", None)
        version = 1 if buf and buf[0] == _MAVLINK1_MAGIC else 2
        flat = [kind, msg.get_srcSystem(), msg.get_srcComponent(), version]
        flat += [getattr(msg, n) for n in self._fields[kind]]
        sets = self._run(flat, 1)
        if kind == K_STATUSTEXT and self.mem.status[0] < 0:
            text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(
                "utf-8", "replace")
            self.plant_statustext.append(text[:50])
            del self.plant_statustext[:-_STATUSTEXT_KEPT]  # keep the last few only
        return sets

    def flush(self) -> MeasurementSet | None:
        """Close the pending set without a marker (e.g. at shutdown); None if there is none."""
        n = flush(self.mem)
        return self._sets(n)[0] if n else None

    # ------------------------------------------------------------------ kernel calls
    def _compiled(self) -> Any:
        """Compile (or load from numba's cache) the kernels now, on a scratch memory: no
        compile may fall on the first datagram or on a link loss (a lockstep plant waits a
        few seconds at most).  Returns ingest_records' compiled entry point for our
        argument types, called without the dispatcher's type resolution (the arguments are
        ours: a float64 vector we build, an int, our memory, our counters)."""
        from numba import typeof

        scratch = assembly_memory(self.cfg, part(self.mem, _P_HOLD), rows=_BATCH + 1)
        args = (np.zeros(0), 0, scratch, np.zeros(N_REASON, dtype=np.int64))
        ingest_records(*args)
        flush(scratch)
        reset_time_base(scratch)
        ov = ingest_records.overloads.get(tuple(typeof(a) for a in args))
        ep = getattr(ov, "entry_point", None)
        return ep if callable(ep) else ingest_records

    def _run(self, flat: list[float], n_msgs: int) -> list[MeasurementSet]:
        n = self._ingest(np.array(flat, dtype=np.float64), n_msgs, self.mem,
                         self.counters.reasons)
        return self._sets(n) if n else []

    def _sets(self, n: int) -> list[MeasurementSet]:
        """MeasurementSet objects of the kernel's first ``n`` output rows."""
        out = []
        m = self.mem
        for k in range(n):
            t_us, key, mask, bits, closed = m.out_i[k].tolist()
            out.append(MeasurementSet(t_us, t_us / 1e6, key, m.out_y[k].copy(),
                                      m.out_valid[k].copy(), _message_names(bits),
                                      CLOSED_BY[closed], _invalid_names(mask)))
        return out
