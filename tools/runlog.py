"""Reading a run folder (plant + companion logs, captured Zenoh payloads) into arrays.

Files of a run folder (see tools/README.md): ``truth.csv`` + ``run_meta.json`` +
``link_stats.json`` + ``plant.tlog`` (plant_sim), ``companion.csv`` +
``companion_summary.json`` (companion), ``diagnoses.jsonl`` / ``residuals.jsonl`` /
``status.jsonl`` (the runner's Zenoh capture, one payload per line), ``run_info.json`` (the
runner: scenario, FTC setting, wall time, endpoints) and ``summary.json``.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tools import metrics

TRUTH_POS_COLS: tuple[str, ...] = ("true_x_m", "true_y_m", "true_z_m", "true_psi_rad")
REF_COLS: tuple[str, ...] = ("ref_x", "ref_y", "ref_z", "ref_psi")


class RunFolderError(RuntimeError):
    """A run folder lacks a file, or a file lacks a column the tools need."""


@dataclass
class CompanionLog:
    """companion.csv as arrays: numeric columns (float, NaN for empty) and string columns."""

    num: dict[str, np.ndarray]
    text: dict[str, list[str]]

    @property
    def t_s(self) -> np.ndarray:
        return self.num["t_s"]

    def observers(self) -> list[str]:
        """Observer names in column order (``nominal``, ``no_x``, ...)."""
        return [c[4:] for c in self.num if c.startswith("res_")]


_TEXT_COLS = ("state", "sensor", "fired", "invalid_sensors", "source")


def read_companion_csv(path: str | Path) -> CompanionLog:
    """Parse companion.csv (columns in companion/README.md)."""
    path = Path(path)
    if not path.is_file():
        raise RunFolderError(f"{path} is missing (did the companion run with --log-dir?)")
    with open(path, newline="") as fh:
        rd = csv.reader(fh)
        header = next(rd)
        rows = list(rd)
    cols = list(zip(*rows)) if rows else [() for _ in header]
    num: dict[str, np.ndarray] = {}
    text: dict[str, list[str]] = {}
    for name, col in zip(header, cols):
        if name in _TEXT_COLS:
            text[name] = list(col)
        else:
            num[name] = np.array([float(v) if v not in ("", "nan") else np.nan for v in col])
    return CompanionLog(num, text)


def read_truth_csv(path: str | Path, columns: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """Columns of the plant's truth.csv (all numeric) as arrays; ``columns`` None: all."""
    path = Path(path)
    if not path.is_file():
        raise RunFolderError(f"{path} is missing (did the plant run with --log-dir?)")
    with open(path) as fh:
        header = fh.readline().strip().split(",")
    want = header if columns is None else list(columns)
    missing = [c for c in want if c not in header]
    if missing:
        raise RunFolderError(f"{path}: columns {missing} not found")
    idx = [header.index(c) for c in want]
    data = np.loadtxt(path, delimiter=",", skiprows=1, usecols=idx, ndmin=2)
    return {c: data[:, j] for j, c in enumerate(want)}


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """One JSON object per line (blank lines skipped); [] when the file does not exist."""
    path = Path(path)
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line:
            out.append(json.loads(line))
    return out


def read_json(path: str | Path, default: Any = None) -> Any:
    """A JSON file, or ``default`` when it does not exist."""
    path = Path(path)
    if not path.is_file():
        return default
    return json.loads(path.read_text())


def fault_windows(run_meta: dict[str, Any]) -> list[metrics.FaultWindow]:
    """Fault windows of run_meta.json (end_s = scenario end for an open-ended fault)."""
    return [metrics.FaultWindow(sensor=f["sensor"], kind=f["kind"], onset_s=float(f["start_s"]),
                                end_s=float(f["end_s"]), label=f.get("label") or "")
            for f in run_meta.get("fault_windows", [])]


@dataclass
class Run:
    """Everything loaded from one run folder."""

    folder: Path
    meta: dict[str, Any]
    companion: CompanionLog
    truth: dict[str, np.ndarray]
    info: dict[str, Any] = field(default_factory=dict)
    link_stats: dict[str, Any] = field(default_factory=dict)
    companion_summary: dict[str, Any] = field(default_factory=dict)
    diagnoses: list[dict[str, Any]] = field(default_factory=list)

    @property
    def faults(self) -> list[metrics.FaultWindow]:
        """Fault windows of the scenario that fall in this run (clipped to its end)."""
        t = self.truth_t_s
        t_end = float(t[-1]) if len(t) else 0.0
        return metrics.faults_in_run(fault_windows(self.meta), t_end)

    @property
    def truth_t_s(self) -> np.ndarray:
        return self.truth["t_us"] * 1e-6

    def joined(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t_s, reference (N,4), true position (N,4), companion row index) on common ticks.

        Rows are matched on the sensor time stamp (companion ``t_us`` = plant ``t_us``).
        """
        c_us = self.companion.num["t_us"].astype(np.int64)
        p_us = self.truth["t_us"].astype(np.int64)
        common, ci, pi = np.intersect1d(c_us, p_us, assume_unique=False, return_indices=True)
        ref = np.column_stack([self.companion.num[c][ci] for c in REF_COLS])
        pos = np.column_stack([self.truth[c][pi] for c in TRUTH_POS_COLS])
        return common * 1e-6, ref, pos, ci

    def ftc(self) -> str:
        return str(self.info.get("ftc", "on"))

    def records(self) -> metrics.RunRecords:
        """The arrays :func:`tools.metrics.summarize` needs."""
        t, ref, pos, ci = self.joined()
        cl = self.companion
        changes = metrics.changes_from_samples(cl.t_s, cl.text["state"], cl.text["sensor"])
        t_end = float(self.truth_t_s[-1]) if len(self.truth_t_s) else 0.0
        ticks = self.meta.get("ticks", {})
        return metrics.RunRecords(
            t_s=t, reference=ref, position=pos, changes=changes, faults=self.faults,
            t_end_s=t_end, compute_ms=cl.num["compute_us"] * 1e-3,
            cmd_source=self.truth.get("cmd_source"), ticks_planned=ticks.get("planned"),
            ftc=self.ftc())


def load_run(folder: str | Path) -> Run:
    """Load a run folder written by :mod:`tools.sitl` (or by plant + companion by hand)."""
    folder = Path(folder)
    meta = read_json(folder / "run_meta.json")
    if meta is None:
        raise RunFolderError(f"{folder}/run_meta.json is missing: not a run folder")
    comp = read_companion_csv(folder / "companion.csv")
    truth = read_truth_csv(folder / "truth.csv")
    return Run(folder=folder, meta=meta, companion=comp, truth=truth,
               info=read_json(folder / "run_info.json", {}) or {},
               link_stats=read_json(folder / "link_stats.json", {}) or {},
               companion_summary=read_json(folder / "companion_summary.json", {}) or {},
               diagnoses=read_jsonl(folder / "diagnoses.jsonl"))


def zenoh_check(run: Run) -> dict[str, Any]:
    """Compare the captured Zenoh diagnoses with companion.csv's change points.

    Returns ``{received, changes_received, changes_logged, missing}``: ``missing`` are logged
    change points (t_s, state, sensor) no captured payload carries.  The ``sensor`` column of
    companion.csv and the payload's ``sensor`` use the same names.
    """
    cl = run.companion
    logged = metrics.changes_from_samples(cl.t_s, cl.text["state"], cl.text["sensor"])
    got = {(round(float(p["t_sim_s"]), 3), p["state"], p.get("sensor"))
           for p in run.diagnoses if p.get("t_sim_s") is not None}
    missing = [(c.t_s, c.state, c.sensor) for c in logged
               if (round(c.t_s, 3), c.state, c.sensor) not in got]
    return {"received": len(run.diagnoses),
            "changes_received": sum(1 for p in run.diagnoses if p.get("reason") == "change"),
            "changes_logged": len(logged), "missing": missing[:20],
            "missing_count": len(missing)}
