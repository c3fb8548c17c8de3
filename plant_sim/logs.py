"""Run logs: ground truth (truth.csv + run_meta.json) and the MAVLink .tlog.

truth.csv has one row per control tick k, everything in simulation time, nothing from the
wall clock, so the same scenario and seed in lockstep give byte-identical files.  Columns
(:func:`truth_columns`; units in the names; ENU/FLU unless the name says FRD):

* ``tick``, ``t_us`` -- tick index and its simulation time (us).
* ``true_<state>`` -- true state at t_k, STATE_NAMES order (psi unwrapped).
* ``thrust_<i>_N`` -- actual motor thrusts at t_k (after the lag), MOTOR_NAMES order.
* ``U1_N, U2_N, U3_N, U4_Nm`` -- generalised input from those thrusts at t_k.
* ``d_<j>`` -- disturbance sample(s) in effect at t_k (units of R's column j; NaN when none).
* ``cmd_<i>`` -- normalised command applied over [t_k, t_k+1); ``cmd_thrust_<i>_N`` the
  commanded thrust after the motor limits; ``cmd_source`` (0 fresh, 1 held, 2 failsafe
  hold, 3 failsafe descend, 4 failsafe cut).  NaN if the tick was never answered.
* ``sent_<msg>`` -- 1 if the message was sent this tick; ``imu_fields_updated`` its bitmask.
* ``meas_<channel>`` -- raw channels as sent (internal frame/unit of
  :mod:`shared.channels`; NaN if not sent or dropped), then ``meas_pressure_alt_m``.
* ``ideal_<channel>`` -- the same channel without noise, bias or fault.
* ``fault_<n>_active`` -- 1 inside the window of scenario fault n (1-based, file order).

Streaming (:meth:`TruthRecorder.open_stream`, what ``python -m plant_sim`` does): the
header is written at once and complete rows (state *and* the command that answered the
tick) are appended in blocks of :attr:`TruthRecorder.flush_ticks` ticks (0.1 s of sim time)
and flushed to the OS, so a process killed with SIGKILL leaves a file complete up to its
last block (at most 0.1 s of sim time lost, never a torn row: a block is one ``write``).
:meth:`TruthRecorder.close_stream` appends the rest (the last, possibly unanswered, tick
included) -- the same bytes as :meth:`TruthRecorder.write_csv` of the whole table.  The
table stays in memory either way (``data``).
"""

from __future__ import annotations

import io
import json
import os
import struct
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from design.conventions import STATE_NAMES, STATE_UNITS, altitude_from_pressure
from design.vehicle import MOTOR_NAMES
from shared.channels import MESSAGES, RAW_CHANNELS, RPRESSURE
from shared.scenario import Scenario
from plant_sim.sensors import SensorSet

TRUTH_SCHEMA_VERSION = 1
_UNIT_SUFFIX = {"m": "m", "m/s": "m_s", "rad": "rad", "rad/s": "rad_s", "m/s^2": "m_s2",
                "gauss": "gauss", "Pa": "Pa", "degC": "degC"}


def _chan_col(prefix: str, c: Any) -> str:
    return f"{prefix}_{c.name}_{_UNIT_SUFFIX[c.unit]}"


def truth_columns(scenario: Scenario) -> list[str]:
    """Column names of truth.csv for ``scenario`` (see the module docstring)."""
    cols = ["tick", "t_us"]
    cols += [f"true_{n}_{_UNIT_SUFFIX[u]}" for n, u in zip(STATE_NAMES, STATE_UNITS)]
    cols += [f"thrust_{i + 1}_N" for i in range(4)]
    cols += ["U1_N", "U2_N", "U3_N", "U4_Nm"]
    cols += [f"d_{j + 1}" for j in range(scenario.disturbance.n_d)]
    cols += [f"cmd_{i + 1}" for i in range(4)]
    cols += [f"cmd_thrust_{i + 1}_N" for i in range(4)]
    cols += ["cmd_source"]
    cols += [f"sent_{m}" for m in MESSAGES] + ["imu_fields_updated"]
    cols += [_chan_col("meas", c) for c in RAW_CHANNELS] + ["meas_pressure_alt_m"]
    cols += [_chan_col("ideal", c) for c in RAW_CHANNELS]
    cols += [f"fault_{f.index}_active" for f in scenario.faults]
    return cols


class TruthRecorder:
    """Preallocated ground-truth table (one row per tick), written at the end
    (:meth:`write_csv`) or as the run goes (:meth:`open_stream`, module docstring).

    ``record_tick`` / ``record_command`` only queue their arguments; the row values are
    written by :meth:`catch_up` -- which the lockstep loop calls once the tick's datagram
    is out, so that the table work overlaps the companion's computation instead of
    lengthening the round trip --, or when :data:`MAX_QUEUED` records are waiting, and
    always before :meth:`write_csv` or :attr:`data` is read.  The queued arrays must not
    change afterwards (``PlantSession`` passes the plant's copies; ``d`` is copied here).
    """

    #: queued records beyond which recording catches up by itself (callers that never call
    #: :meth:`catch_up` keep a short queue, at most this many ticks of references)
    MAX_QUEUED = 64

    #: sim time between two flushes of a streamed truth.csv (s)
    FLUSH_EVERY_S = 0.1

    def __init__(self, scenario: Scenario) -> None:
        self.columns = truth_columns(scenario)
        #: ticks per block of a streamed truth.csv (:data:`FLUSH_EVERY_S` of sim time)
        self.flush_ticks = max(1, int(self.FLUSH_EVERY_S * 1e6 // scenario.rates.tick_us))
        self._max_queued = self.MAX_QUEUED
        self._fh: io.TextIOBase | None = None
        self._flushed = 0          # rows written to the stream
        self._complete = 0         # rows whose command is recorded too
        #: called after each block is written, with the rows written so far
        self.on_flush: list[Callable[[int], None]] = []
        n = scenario.n_ticks
        self._data = np.full((n, len(self.columns)), np.nan)
        self._rows = 0
        self._queue: list[tuple[Any, tuple]] = []
        nd = scenario.disturbance.n_d
        self._c_d = 2 + 12 + 4 + 4
        self._c_cmd = self._c_d + nd
        self._c_sent = self._c_cmd + 9
        self._c_meas = self._c_sent + len(MESSAGES) + 1
        self._c_ideal = self._c_meas + len(RAW_CHANNELS) + 1
        self._c_fault = self._c_ideal + len(RAW_CHANNELS)
        self._int_cols = ({0, 1, self._c_cmd + 8}
                          | set(range(self._c_sent, self._c_meas))
                          | set(range(self._c_fault, len(self.columns))))

    @property
    def data(self) -> np.ndarray:
        """The table (ticks x columns; NaN where nothing was recorded), up to date."""
        self.catch_up()
        return self._data

    @property
    def rows(self) -> int:
        """Rows recorded so far (ticks measured)."""
        self.catch_up()
        return self._rows

    def record_tick(self, k: int, t_us: int, x: np.ndarray, thrust: np.ndarray, U: np.ndarray,
                    sset: SensorSet) -> None:
        """Row k: state, motors and what was sent at t_k (queued, see the class docstring)."""
        self._queue.append((self._write_tick, (k, t_us, x, thrust, U, sset)))
        if len(self._queue) >= self._max_queued:
            self.catch_up()

    def record_command(self, cmd: Sequence[float], thrust_cmd: np.ndarray, source: int,
                       d: np.ndarray | None) -> None:
        """Command applied over the tick last recorded, and the disturbance at its start."""
        self._queue.append((self._write_command,
                            (cmd, thrust_cmd, source, None if d is None else np.array(d))))
        if len(self._queue) >= self._max_queued:
            self.catch_up()

    def catch_up(self) -> None:
        """Write the queued records into the table (in the order they were recorded)."""
        queue = self._queue
        if queue:
            for write, args in queue:
                write(*args)
            queue.clear()

    def _write_tick(self, k: int, t_us: int, x: np.ndarray, thrust: np.ndarray,
                    U: np.ndarray, sset: SensorSet) -> None:
        row = self._data[k]
        row[0], row[1] = k, t_us
        row[2:14] = x
        row[14:18] = thrust
        row[18:22] = U
        c = self._c_sent
        row[c] = sset.local_position_ned is not None
        row[c + 1] = sset.attitude is not None
        row[c + 2] = sset.highres_imu is not None
        row[c + 3] = sset.highres_imu.fields_updated if sset.highres_imu is not None else 0
        m = self._c_meas
        row[m:m + len(RAW_CHANNELS)] = sset.sent
        p = sset.sent[RPRESSURE]
        row[m + len(RAW_CHANNELS)] = altitude_from_pressure(p) if p > 0 else np.nan
        row[self._c_ideal:self._c_fault] = sset.ideal
        if sset.faults_active:
            row[self._c_fault:] = sset.faults_active
        self._rows = k + 1
        self._k = k

    def _write_command(self, cmd: Sequence[float], thrust_cmd: np.ndarray, source: int,
                       d: np.ndarray | None) -> None:
        row = self._data[self._k]
        c = self._c_cmd
        row[c:c + 4] = cmd
        row[c + 4:c + 8] = thrust_cmd
        row[c + 8] = source
        if d is not None:
            row[self._c_d:self._c_cmd] = d
        self._complete = self._k + 1
        if self._fh is not None and self._complete - self._flushed >= self.flush_ticks:
            self._write_block(self._complete)

    # ------------------------------------------------------------------ CSV
    def _fmt(self) -> list[str]:
        return ["%d" if j in self._int_cols else "%.10g" for j in range(len(self.columns))]

    def _rows_text(self, lo: int, hi: int) -> str:
        """Rows [lo, hi) formatted as in truth.csv (deterministic: %.10g, integers as such)."""
        data = self._data[lo:hi].copy()
        # An unanswered last tick leaves NaN in cmd_source; -1 keeps the column integer.
        cs = self._c_cmd + 8
        data[np.isnan(data[:, cs]), cs] = -1
        buf = io.StringIO()
        if len(data):
            np.savetxt(buf, data, fmt=self._fmt(), delimiter=",")
        return buf.getvalue()

    def write_csv(self, path: str | Path) -> None:
        """Write the rows recorded so far (deterministic formatting: %.10g, integers as such)."""
        n = self.rows                            # (catches up first)
        with open(path, "w", newline="\n") as fh:
            fh.write(",".join(self.columns) + "\n")
            fh.write(self._rows_text(0, n))

    @property
    def streaming(self) -> bool:
        """True between :meth:`open_stream` and :meth:`close_stream`."""
        return self._fh is not None

    @property
    def stream_path(self) -> Path | None:
        return Path(self._fh.name) if self._fh is not None else None

    def open_stream(self, path: str | Path) -> None:
        """Write truth.csv as the run goes (see the module docstring): header now, rows
        recorded so far and then every :attr:`flush_ticks` complete ticks."""
        if self._fh is not None:
            raise RuntimeError(f"already streaming to {self._fh.name}")
        self._fh = open(path, "w", newline="\n")  # noqa: SIM115 - open for the run
        self._fh.write(",".join(self.columns) + "\n")
        self._fh.flush()
        self._flushed = 0
        # Catch up at least once per block even if nobody calls catch_up (real time):
        # two queued records per tick.
        self._max_queued = min(self.MAX_QUEUED, 2 * self.flush_ticks)
        self.catch_up()
        if self._complete > 0:
            self._write_block(self._complete)

    def _write_block(self, hi: int) -> None:
        """Append rows [flushed, hi) in one write and hand them to the OS."""
        fh = self._fh
        fh.write(self._rows_text(self._flushed, hi))
        fh.flush()
        self._flushed = hi
        for hook in self.on_flush:
            hook(hi)

    def close_stream(self) -> Path | None:
        """Append every row not yet written (the last tick even if unanswered) and close;
        the file then holds the same bytes as :meth:`write_csv`.  Returns its path."""
        if self._fh is None:
            return None
        n = self.rows
        path = Path(self._fh.name)
        if n > self._flushed:
            self._fh.write(self._rows_text(self._flushed, n))
            self._flushed = n
        self._fh.close()
        self._fh = None
        self._max_queued = self.MAX_QUEUED
        return path


def write_json_atomic(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as JSON (indent 2, sorted keys) to ``path`` through a temporary file and
    a rename: a reader -- or a SIGKILL -- never sees half a file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)
    return path


def run_meta(scenario: Scenario, ticks_done: int, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """run_meta.json: scenario, seed, airframe, fault windows, columns (no wall-clock values)."""
    af = scenario.airframe
    meta: dict[str, Any] = {
        "schema": "quadfdi.plant_sim.run_meta", "schema_version": TRUTH_SCHEMA_VERSION,
        "scenario": scenario.to_dict(),
        "seed": scenario.seed,
        "ticks": {"planned": scenario.n_ticks, "done": ticks_done,
                  "tick_us": scenario.rates.tick_us},
        "airframe": {**{k: (list(v) if isinstance(v, tuple) else v)
                        for k, v in af.__dict__.items()}, "digest": af.digest()},
        "motor_order": list(MOTOR_NAMES),
        "fault_windows": [{"index": f.index, "sensor": f.sensor, "kind": f.kind,
                           "start_s": f.start_s,
                           "end_s": scenario.duration_s if f.end_s is None else f.end_s,
                           "label": f.label} for f in scenario.faults],
        "columns": truth_columns(scenario),
        "frames": {"meas_x..w, psi/theta/phi": "ENU/FLU internal", "meas_*speed, accel, gyro, mag": "FRD"},
    }
    if extra:
        meta.update(extra)
    return meta


class TlogWriter:
    """A .tlog: each record is an 8-byte big-endian timestamp (us) + the raw MAVLink packet.

    This is the format pymavlink's ``mavlogdump.py`` reads.  In lockstep the stamp is
    simulation time (deterministic); in real-time mode it is wall-clock UNIX time.
    """

    _HDR = struct.Struct(">Q")

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._fh: BinaryIO | None = open(self.path, "wb")  # noqa: SIM115 - open for the run
        self.records = 0

    def write(self, t_us: int, packet: bytes | bytearray) -> None:
        if self._fh is not None:
            self._fh.write(self._HDR.pack(t_us))
            self._fh.write(packet)
            self.records += 1

    def flush(self) -> None:
        """Hand what is buffered to the OS (a SIGKILL then loses nothing written before)."""
        if self._fh is not None:
            self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
