"""``companion.csv``: one row per measurement set (columns in companion/README.md).

Floats are written with ``%.12g`` (12 significant digits; ``t_s`` keeps ``repr``): a third
of the cost of ``repr`` on this machine (about 30 against 80 us for a row's 75 floats).
Even so a row costs as much as the control step it records (~60 us), so :meth:`StepLog.write` only snapshots the
row's values (one ``numpy.concatenate``, a few us: the step's arrays may be reused by
the next step) and queues them; :meth:`StepLog.drain` formats and writes queued rows.  The loop
calls ``drain`` when no input is waiting (in lockstep the companion is idle while the plant
integrates, in real time for most of every tick), so the formatting stays off the path from
a sensor set to its command.  The queue is bounded (:attr:`StepLog.max_pending` rows): past
that, :meth:`write` formats the oldest rows itself, so a machine too slow to keep up loses
throughput, never rows.  :meth:`close` writes everything left (SIGTERM and SIGINT end the
loop and close).  Nothing older than :data:`FLUSH_EVERY_S` of sensor time is held back:
once a row is that much later than the last flush, :meth:`write` formats every queued row
and hands the file buffer to the OS (after the step's command is out, off the round trip),
so a process killed with SIGKILL leaves ``companion.csv`` complete up to its last flush --
at most 0.1 s of sensor time lost (25 rows at 250 Hz).  A SIGKILL in the middle of that
one ``write`` can leave a torn last line (no newline): readers drop it
(:func:`complete_rows`).
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from design.conventions import STATE_NAMES
from design.measurements import CHANNEL_NAMES

__all__ = ["StepLog", "columns", "complete_rows", "FLOAT_FORMAT", "FLUSH_EVERY_S"]

#: printf format of every float column except ``t_s`` (repr) and ``compute_us`` (0.1 us).
FLOAT_FORMAT = ".12g"

#: sensor time between two flushes of companion.csv to the OS (s)
FLUSH_EVERY_S = 0.1


def complete_rows(path: Path) -> tuple[int, bool]:
    """(complete data rows, whether a torn last line follows) of a CSV with a header line:
    what is left of a log whose writer was killed."""
    data = Path(path).read_bytes()
    n = data.count(b"\n")
    torn = bool(data) and not data.endswith(b"\n")
    return max(n - 1, 0), torn


def columns(observer_names: Sequence[str]) -> list[str]:
    """The CSV header of a bank with these observers (companion/README.md)."""
    cols = ["t_s", "t_us"]
    cols += [f"xhat_{s}" for s in STATE_NAMES]
    cols += [f"xnom_{s}" for s in STATE_NAMES]
    cols += [f"y_{c}" for c in CHANNEL_NAMES]
    cols += ["valid_mask"]
    for o in observer_names:
        cols += [f"res_{o}", f"stat_{o}", f"thr_{o}"]
    cols += ["state", "sensor", "fired", "invalid_sensors", "source"]
    cols += ["ref_x", "ref_y", "ref_z", "ref_psi"]
    cols += ["U1", "U2", "U3", "U4", "m1", "m2", "m3", "m4", "saturated", "compute_us"]
    return cols


class StepLog:
    """Queued writer of ``companion.csv`` rows (see the module docstring).

    Parameters
    ----------
    path : the CSV file (created, truncated).
    observer_names : the bank's observers, gains order (one res/stat/thr triple each).
    max_pending : rows queued before :meth:`write` formats them itself.
    """

    def __init__(self, path: Path, observer_names: Sequence[str],
                 max_pending: int = 1000) -> None:
        self.path = path
        self.columns = columns(observer_names)
        self.max_pending = int(max_pending)
        self._n_obs = len(observer_names)
        n_state, n_y = len(STATE_NAMES), len(CHANNEL_NAMES)
        # Offsets inside a snapshot row (floats only): [xhat_source, xhat_nominal, y |
        # residual norms, statistics, thresholds | reference, U, motors].
        self._b = 2 * n_state + n_y
        self._c = self._b + 3 * self._n_obs
        self._f = open(path, "w", buffering=1 << 16)
        self._f.write(",".join(self.columns) + "\n")
        self._bit_list = [1 << k for k in range(n_y)]
        # %.12g, not repr: a third of the cost (one % over a whole group of floats) and a
        # relative resolution of 1e-12, far below any sensor's or estimate's noise.
        self._fmt = "%" + FLOAT_FORMAT
        self._head_fmt = ("%" + FLOAT_FORMAT + ",") * self._b
        self._tail_fmt = ",".join(["%" + FLOAT_FORMAT] * (4 + 4 + 4))  # reference, U, motors
        self._queue: deque[tuple[np.ndarray, tuple[Any, ...]]] = deque()
        self.rows = 0
        self._f.flush()                    # the header, at once
        self._flushed_t: float | None = None   # sensor time of the last flush
        self.flushes = 0

    @property
    def pending(self) -> int:
        """Rows queued, not yet formatted."""
        return len(self._queue)

    def write(self, ms: Any, r: Any, state: str, sensor: str | None,
              ref: np.ndarray, compute_us: float) -> None:
        """Queue one row: measurement set ``ms``, step result ``r`` (values copied now)."""
        # One copy of every float (the step's arrays may be reused); the rest is formatted
        # at drain: ms.valid is the set's own array (a new one per set).
        floats = np.concatenate((r.xhat_source, r.xhat_nominal, ms.y, r.residual_norm,
                                 r.statistic, r.threshold, ref, r.U, r.motors))
        meta = (ms.t_s, ms.t_us, ms.valid, state, sensor or "", tuple(r.signature.values()),
                ms.invalid_sensors, r.source, r.saturated, compute_us)
        self._queue.append((floats, meta))
        t = ms.t_s
        if self._flushed_t is None:
            self._flushed_t = t
        elif abs(t - self._flushed_t) >= FLUSH_EVERY_S - 1e-9:   # (abs: a plant restart)
            self.flush()
            self._flushed_t = t
        elif len(self._queue) > self.max_pending:
            self.drain(len(self._queue) - self.max_pending)

    def flush(self) -> None:
        """Format every queued row and hand the file's buffer to the OS."""
        self.drain()
        self._f.flush()
        self.flushes += 1

    def drain(self, max_rows: int | None = None) -> int:
        """Format and write up to ``max_rows`` queued rows (None: all); returns how many."""
        q = self._queue
        n = len(q) if max_rows is None else min(max_rows, len(q))
        b, c, n_obs = self._b, self._c, self._n_obs
        head, tail, g, bit_list = self._head_fmt, self._tail_fmt, self._fmt, self._bit_list
        lines = []
        for _ in range(n):
            floats, (t_s, t_us, valid, state, sensor, fired, invalid, source, sat,
                     compute_us) = q.popleft()
            v = floats.tolist()
            res, stat, thr = v[b:b + n_obs], v[b + n_obs:b + 2 * n_obs], v[b + 2 * n_obs:c]
            bits = sum(w for w, ok in zip(bit_list, valid.tolist()) if ok)
            lines.append(
                f"{t_s!r},{t_us}," + head % tuple(v[:b]) + f"{bits},"
                + ",".join("" if x != x else g % x                     # NaN -> empty
                           for triple in zip(res, stat, thr) for x in triple)
                + f",{state},{sensor},{''.join('1' if f else '0' for f in fired)},"
                + f"{';'.join(invalid)},{source}," + tail % tuple(v[c:])
                + f",{int(sat)},{compute_us:.1f}\n")
        if lines:
            self._f.write("".join(lines))
            self.rows += n
        return n

    def close(self) -> None:
        """Write every queued row and close the file."""
        self.drain()
        self._f.close()
