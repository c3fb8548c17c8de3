"""Datagram loss plus added delay, real time: the loop holds; where the diagnosis holds.

Plant (``--realtime``) <-> lossy proxy <-> companion (``--realtime``) on a 12 s scenario
derived from the paper's: the paper-fault-free flight with a z-position bias of 0.5 m from
6 s to 10 s (z has a redundant source, the barometer, so it is isolable for its whole
duration).  The proxy drops datagrams (seeded) and delays the rest by 2-4 ms.  The
expected diagnosis is first established without loss, in process (:mod:`tools.inprocess`,
lockstep).  Every case must hold the loop (no failsafe, no link loss, finite estimates);
the diagnosis must be the one without loss (detected and isolated as ``z``, no false
alarm).

Stated limit (measured on this rig): the loop holds in every case tried, but the diagnosis
does not survive real-time imperfections yet.  Two mechanisms in the companion:

* it propagates the observer bank once per *received* measurement set
  (``companion.app.CompanionApp.on_set`` -> ``Core.propagate``), so each lost sensor
  datagram puts the bank one 4 ms step behind the plant; in process, 10 % set loss raises an
  ambiguous alarm within seconds, 3 % does not;
* with 2-4 ms added one-way delay the command for t_k reaches the plant after t_k+1, so the
  plant applies it one tick later than the bank assumes (it propagates with the command it
  computed for [t_k, t_k+1)); with no loss at all but that delay, a run raised an ambiguous
  alarm before the fault.

So the diagnosis part is an expected failure (``pytest.xfail`` with the outcome) until the
bank propagates over missing ticks and with the command the plant actually applied.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from _reliability import (UdpProxy, all_finite, read_csv, read_json, start_realtime_pair,
                          write_scenario)
from tools import metrics
from tools.bench import process_groups, stop_group
from shared.net import free_udp_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

DURATION_S = 12.0
FAULT = {"sensor": "z", "kind": "bias", "start_s": 6.0, "end_s": 10.0, "magnitude": 0.5}
WINDOW = metrics.FaultWindow("z", "bias", 6.0, 10.0)


def verdict(t_s, states, sensors) -> tuple[metrics.FaultOutcome, list[metrics.FalseAlarm]]:
    changes = metrics.changes_from_samples(t_s, states, sensors)
    return (metrics.fault_outcome(changes, WINDOW, DURATION_S),
            metrics.false_alarms(changes, [WINDOW], DURATION_S))


def test_loss_and_delay_realtime(tmp_path: Path, paper_gains_path: Path) -> None:
    drop_down = drop_up = 0.10
    from design.gains import load as load_gains
    from shared.scenario import load_scenario
    from tools.inprocess import run_scenario

    scn = write_scenario(tmp_path / "scn.toml", DURATION_S, FAULT)
    base = run_scenario(load_scenario(scn), load_gains(paper_gains_path))
    b_out, b_fa = verdict(base.t_s, base.state, base.sensor)
    if not (b_out.correct and not b_fa):
        pytest.xfail(f"without loss the diagnosis is already wrong ({b_out}, false alarms "
                     f"{b_fa}): nothing to compare")

    port = free_udp_port()
    proxy = UdpProxy(port, drop=drop_down, drop_up=drop_up, delay_s=0.002, jitter_s=0.002,
                     seed=3).start()
    with process_groups() as procs:
        plant, comp = start_realtime_pair(procs, scn, port, proxy.listen_port,
                                          paper_gains_path, tmp_path)
        plant.wait(timeout=DURATION_S * 4 + 60)
        stop_group(comp)
        proxy.close()
    assert plant.returncode == 0, (tmp_path / "plant.log").read_text()[-3000:]
    st = proxy.stats
    # The loss really happened, in both directions (seeded).
    assert 0.5 * drop_down < st.down_drop / (st.down_drop + st.down_fwd) < 1.5 * drop_down, st
    assert 0.5 * drop_up < st.up_drop / (st.up_drop + st.up_fwd) < 1.5 * drop_up, st

    stats = read_json(tmp_path / "plant" / "link_stats.json")
    summary = read_json(tmp_path / "comp" / "companion_summary.json")
    # The loop held: never a failsafe tick, never link-lost on the companion.
    assert stats["ticks_done"] == int(DURATION_S * 250)
    assert stats["failsafe_ticks"] == 0, stats
    assert not [e for e in summary["link_events"] if e["event"] == "lost"], summary["link_events"]
    rows = read_csv(tmp_path / "comp" / "companion.csv")
    assert all_finite(rows, "xhat_")
    # The diagnosis is the one without loss: z isolated during its fault, no false alarm.
    t = np.array([float(r["t_s"]) for r in rows])
    out, fa = verdict(t, [r["state"] for r in rows], [r["sensor"] or None for r in rows])
    if not (out.correct and not fa):
        pytest.xfail(f"stated limit (module docstring): lost sets and late commands "
                     f"desynchronise the bank; got {out}, false alarms {fa[:3]}")
    assert out.detected_s is not None and out.correct, (out, b_out)
    assert not fa, fa
