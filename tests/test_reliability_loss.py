"""Datagram loss plus added delay, real time: the loop holds; how often the diagnosis holds.

Plant (``--realtime``) <-> lossy proxy <-> companion (``--realtime``) on a 12 s scenario
derived from the paper's: the paper-fault-free flight with a z-position bias of 0.5 m from
6 s to 10 s (z has a redundant source, the barometer, so it is isolable for its whole
duration).  The proxy drops 10 % of the datagrams each way (seeded) and delays the rest by
2-4 ms.  ``SEEDS`` runs, each with its own scenario seed (noise, disturbance) and proxy seed
(which datagrams are lost).

Asserted in every run: without loss (in process, :mod:`tools.inprocess`, lockstep) the
diagnosis of that seed is right (z detected and isolated, no false alarm); the loss really
happened in both directions; the loop held (every tick run, never a failsafe tick, never
link-lost on the companion, finite estimates); the fault was detected (an alarm during its
window).

Asserted over the runs (a distribution, not a per-run verdict): the diagnosis is the one
without loss (z isolated during its fault, no false alarm) in at least ``MIN_CORRECT`` of
the ``len(SEEDS)`` runs.  Measured 2026-12-17 on the shared 2-core machine: 6 of 6 (these
three seeds and (4, 6), (5, 7), (6, 8)), detected 64-72 ms after onset, isolated as z, no
false alarm.  One miss in three is allowed because a lossy, late link has desynchronised the
companion's observer bank before (this file's earlier version measured ambiguous alarms),
both ways in ``companion/``, not the plant:

* a lost sensor datagram left the bank one 4 ms step behind the plant when it was propagated
  once per *received* set; the companion now bridges a lost set by propagating with the held
  command (docs/benchmarks.md, "Known limits");
* with 2-4 ms added one-way delay the command for t_k reaches the plant after t_k+1, so the
  plant applies it one tick later than the bank assumes (still so).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from _reliability import (UdpProxy, all_finite, read_csv, read_json, start_realtime_pair,
                          write_scenario)
from tools import metrics
from tools.bench import process_groups, stop_group
from shared.net import free_udp_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(420)]

DURATION_S = 12.0
FAULT = {"sensor": "z", "kind": "bias", "start_s": 6.0, "end_s": 10.0, "magnitude": 0.5}
WINDOW = metrics.FaultWindow("z", "bias", 6.0, 10.0)
DROP = 0.10
#: (scenario seed, proxy seed) of each run.
SEEDS = ((1, 3), (2, 4), (3, 5))
#: Runs whose diagnosis must be the one without loss (module docstring: measured 6 of 6;
#: why one miss is allowed).
MIN_CORRECT = 2


def verdict(t_s, states, sensors) -> tuple[metrics.FaultOutcome, list[metrics.FalseAlarm]]:
    changes = metrics.changes_from_samples(t_s, states, sensors)
    return (metrics.fault_outcome(changes, WINDOW, DURATION_S),
            metrics.false_alarms(changes, [WINDOW], DURATION_S))


def _one_run(tmp_path: Path, gains: Path, seed: int, proxy_seed: int) -> dict:
    from design.gains import load as load_gains
    from shared.scenario import load_scenario
    from tools.inprocess import run_scenario

    tmp_path.mkdir(parents=True, exist_ok=True)
    scn = write_scenario(tmp_path / "scn.toml", DURATION_S, FAULT, seed=seed)
    base = run_scenario(load_scenario(scn), load_gains(gains))
    b_out, b_fa = verdict(base.t_s, base.state, base.sensor)
    assert b_out.correct and not b_fa, (seed, b_out, b_fa)     # the reference: no loss

    port = free_udp_port()
    proxy = UdpProxy(port, drop=DROP, drop_up=DROP, delay_s=0.002, jitter_s=0.002,
                     seed=proxy_seed).start()
    with process_groups() as procs:
        plant, comp = start_realtime_pair(procs, scn, port, proxy.listen_port, gains, tmp_path)
        plant.wait(timeout=DURATION_S * 4 + 60)
        stop_group(comp)
        proxy.close()
    assert plant.returncode == 0, (tmp_path / "plant.log").read_text()[-3000:]
    st = proxy.stats
    # The loss really happened, in both directions (seeded).
    assert 0.5 * DROP < st.down_drop / (st.down_drop + st.down_fwd) < 1.5 * DROP, st
    assert 0.5 * DROP < st.up_drop / (st.up_drop + st.up_fwd) < 1.5 * DROP, st

    stats = read_json(tmp_path / "plant" / "link_stats.json")
    summary = read_json(tmp_path / "comp" / "companion_summary.json")
    # The loop held: every tick, never a failsafe tick, never link-lost on the companion.
    assert stats["ticks_done"] == int(DURATION_S * 250)
    assert stats["failsafe_ticks"] == 0, stats
    assert not [e for e in summary["link_events"] if e["event"] == "lost"], summary["link_events"]
    rows = read_csv(tmp_path / "comp" / "companion.csv")
    assert all_finite(rows, "xhat_")
    t = np.array([float(r["t_s"]) for r in rows])
    out, fa = verdict(t, [r["state"] for r in rows], [r["sensor"] or None for r in rows])
    # Detected: an alarm within the fault's window, whatever its isolation.
    assert out.detected_s is not None and out.detected_s < WINDOW.end_s, out
    res = {"seed": seed, "proxy_seed": proxy_seed, "detected_s": out.detected_s,
           "isolated": out.isolated_sensor, "correct": bool(out.correct),
           "false_alarms": len(fa), "first_false_alarm_s": fa[0].t_s if fa else None,
           "ok": bool(out.correct and not fa)}
    print("LOSS", json.dumps(res))
    return res


def test_loss_and_delay_realtime(tmp_path: Path, paper_gains_path: Path) -> None:
    results = [_one_run(tmp_path / f"s{seed}", paper_gains_path, seed, proxy_seed)
               for seed, proxy_seed in SEEDS]
    n_ok = sum(r["ok"] for r in results)
    assert n_ok >= MIN_CORRECT, results
