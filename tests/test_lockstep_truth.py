"""truth.csv does not depend on when the queued truth records are written.

``TruthRecorder`` queues its records; the lockstep loop writes them (``catch_up``) after
each tick's datagram is sent, other callers leave them to the queue limit or to
``write_csv``.  The table must be the same, byte for byte, whichever way: written at once
(queue limit 1, what recording did before the queue), caught up every tick as the
lockstep loop does, or never caught up by hand.  Scenarios with faults, disturbances and
held commands so that every column group is filled.
"""

from __future__ import annotations

import csv
import dataclasses
import io
from pathlib import Path

import numpy as np
import pytest

from plant_sim.physics import hover_command
from shared.scenario import load_scenario
from plant_sim.session import PlantSession


def fly(name: str, mode: str, out: Path) -> bytes:
    """truth.csv of 1.5 s of ``name`` (faults moved into the window), recorded in ``mode``."""
    sc = load_scenario(name).with_overrides(duration_s=1.5)
    sc = dataclasses.replace(sc, faults=tuple(dataclasses.replace(f, start_s=0.5, end_s=1.0)
                                              for f in sc.faults))
    s = PlantSession(sc, record=True)
    rec = s.recorder
    assert rec is not None
    if mode == "eager":
        rec.MAX_QUEUED = 1                     # every record written when it is made
    hover = np.array(hover_command(sc.airframe))
    rng = np.random.default_rng(5)
    while not s.done:
        s.tick()
        if mode == "lockstep":
            rec.catch_up()
            # what was recorded so far is readable at any time, the current tick included
            assert rec.rows == s.k + 1 and rec.data[s.k, 0] == s.k
        held = s.k % 9 == 4
        s.apply(None if held else tuple(np.clip(hover + rng.normal(0.0, 0.02, 4), 0.0, 1.0)))
    rec.write_csv(out)
    return out.read_bytes()


@pytest.mark.parametrize("name", ["paper", "realistic"])
def test_truth_table_independent_of_when_records_are_written(name: str, tmp_path: Path) -> None:
    eager = fly(name, "eager", tmp_path / "eager.csv")
    assert fly(name, "lockstep", tmp_path / "lockstep.csv") == eager
    assert fly(name, "queued", tmp_path / "queued.csv") == eager
    rows = list(csv.DictReader(io.StringIO(eager.decode())))
    assert len(rows) == 375
    # every column group took part: held commands, open fault windows, disturbance samples
    assert {r["cmd_source"] for r in rows} >= {"0", "1"}
    assert any(r[k] == "1" for r in rows for k in r if k.startswith("fault_"))
    assert any(r["d_1"] not in ("nan", "") for r in rows)
