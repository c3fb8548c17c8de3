"""Motor setpoint statistics (tools/setpoints.py) from the plant's truth log (issue 16)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from plant_sim.physics import hover_command
from plant_sim.session import PlantSession
from shared.scenario import load_scenario
from tools.runlog import read_truth_csv
from tools.setpoints import reference_at, setpoint_stats, steady_rmse


def _table(t_s: np.ndarray, cmds: np.ndarray) -> dict[str, np.ndarray]:
    d = {"t_us": np.round(t_s * 1e6)}
    for i in range(4):
        d[f"cmd_{i + 1}"] = cmds[:, i]
    return d


def test_known_answers_on_a_hand_built_table() -> None:
    t = np.arange(0, 10, 0.5)                       # 20 ticks, 10 of them at t >= 5
    c = np.full((20, 4), 0.5)
    c[12, 0] = -0.2                                 # t = 6.0: motor 1 below 0
    c[14, 2] = 1.3                                  # t = 7.0: motor 3 above 1
    c[14, 3] = 1.1                                  # same tick: counted once
    c[2, 1] = 5.0                                   # t = 1.0: before t_from, not counted
    c[16:20, 1] = [0.4, 0.6, 0.4, 0.6]              # t = 8, 8.5, 9, 9.5 on motor 2
    c[-1, 0] = np.nan                               # a never-answered last tick is dropped
    s = setpoint_stats(_table(t, c), t_from_s=5.0, windows=[(8.0, 9.0), (20.0, 30.0)])
    assert s["ticks"] == 9
    assert s["out_of_range_ticks"] == 2
    assert s["out_of_range_fraction"] == pytest.approx(2 / 9)
    assert s["out_of_range_fraction_per_motor"] == pytest.approx([1 / 9, 0, 1 / 9, 1 / 9])
    assert s["min"][0] == pytest.approx(-0.2) and s["max"][2] == pytest.approx(1.3)
    assert s["max"][1] == pytest.approx(0.6)        # the 5.0 at t = 1 s is not counted
    (h,) = s["hover"]                               # the empty window is left out
    assert h["window_s"] == [8.0, 9.0] and h["ticks"] == 2   # [8, 9): the step tick is out
    assert h["std"][1] == pytest.approx(np.std([0.4, 0.6]))
    assert h["std"][0] == 0.0 and h["mean"][3] == pytest.approx(0.5)
    assert s["std_max"] == pytest.approx(np.std([0.4, 0.6]))
    lim = setpoint_stats(_table(t, np.clip(c, 0.0, 1.0)), limits=(0.0, 1.0), windows=[])
    assert lim["out_of_range_fraction"] == 0.0
    assert lim["at_limit_fraction"] == pytest.approx(2 / 9)


def test_steady_rmse_known_answer() -> None:
    ref = [{"t_s": 0.0, "x_m": 0.0, "y_m": 0.0, "z_m": 0.0, "psi_rad": 3.1},
           {"t_s": 5.0, "x_m": 1.0, "y_m": 2.0, "z_m": 3.0, "psi_rad": 3.1}]
    t = np.arange(0.0, 10.0, 1.0)
    assert reference_at(ref, np.array([4.9, 5.0]))[:, 0].tolist() == [0.0, 1.0]
    truth = {"t_us": t * 1e6, "true_x_m": np.where(t >= 5, 1.1, 0.0),
             "true_y_m": np.where(t >= 5, 2.0, 0.0), "true_z_m": np.where(t >= 5, 2.8, 0.0),
             "true_psi_rad": np.full(10, -3.1)}        # 0.083 rad the short way round
    (r,) = steady_rmse(truth, ref, windows=[(6.0, 9.0)])
    assert r["x"] == pytest.approx(0.1) and r["y"] == pytest.approx(0.0)
    assert r["z"] == pytest.approx(0.2) and r["psi"] == pytest.approx(2 * np.pi - 6.2)


def test_statistics_come_from_the_plants_truth_log(tmp_path: Path) -> None:
    """A short real plant run (paper airframe: out-of-range commands accepted) with known
    commands; the statistics of its truth.csv are those of the commands applied."""
    sc = load_scenario("paper").with_overrides(duration_s=2.0)
    sc = dataclasses.replace(sc, faults=())
    s = PlantSession(sc, record=True)
    hover = np.array(hover_command(sc.airframe))
    rng = np.random.default_rng(3)
    sent = []
    while not s.done:
        s.tick()
        k = s.k
        c = hover + rng.normal(0.0, 0.02, 4)
        if k % 10 == 3:
            c[k % 4] = 1.5 if k % 20 == 3 else -0.5        # out of range, 1 tick in 10
        s.apply(tuple(c))
        sent.append((k * s.tick_us * 1e-6, *c))
    s.recorder.write_csv(tmp_path / "truth.csv")
    truth = read_truth_csv(tmp_path / "truth.csv")
    st = setpoint_stats(truth, t_from_s=0.5, windows=[(1.0, 1.9)])
    sent = np.array(sent)
    t, c = sent[:, 0], sent[:, 1:]
    sel = t >= 0.5 - 1e-9
    assert st["ticks"] == int(sel.sum())
    oor = np.any((c[sel] < 0) | (c[sel] > 1), axis=1)
    assert st["out_of_range_ticks"] == int(oor.sum()) > 0
    assert st["out_of_range_fraction"] == pytest.approx(0.1, abs=0.01)
    assert st["max"] == pytest.approx(c[sel].max(axis=0).tolist(), abs=1e-8)
    w = (t >= 1.0 - 1e-9) & (t < 1.9 - 1e-9)           # half-open window
    assert st["hover"][0]["std"] == pytest.approx(c[w].std(axis=0).tolist(), abs=1e-8)


def test_link_counts_out_of_range_commands() -> None:
    from plant_sim.link import _count_out_of_range

    stats = SimpleNamespace(rx_commands_out_of_range=0)
    for c in [(0.0, 0.5, 1.0, 0.2), (1.01, 0.5, 0.5, 0.5), (0.5, 0.5, 0.5, -1e-9)]:
        _count_out_of_range(c, stats)
    assert stats.rx_commands_out_of_range == 2
