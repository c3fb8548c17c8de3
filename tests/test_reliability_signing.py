"""Signing on: HIL_ACTUATOR_CONTROLS from a third process without the key change nothing.

Lockstep is deterministic, so the proof is exact: the same scenario is flown twice with
signing on both sides, once alone and once with an attacker *process* that joins the
plant's port and sprays HIL_ACTUATOR_CONTROLS (motors 0) for every tick stamp in turn,
both unsigned and signed with a wrong key (with signing on it is never sent a set).  The plant must count
them as bad signatures and the true trajectory (truth.csv) must be identical to the
undisturbed run.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from _reliability import read_csv, read_json, write_scenario
from companion.link import write_signing_key
from tools.bench import companion_command, plant_command, process_groups, start_group
from shared.net import free_udp_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

DURATION_S = 4.0
HERE = Path(__file__).resolve().parent


def _fly(tmp: Path, name: str, gains: Path, scn: Path, key: Path, attack: bool) -> Path:
    port = free_udp_port()
    out = tmp / name
    with process_groups() as procs:
        plant = start_group(plant_command(str(scn), port, "--lockstep", "--signing-key",
                                          str(key), "--log-dir", str(out / "plant"),
                                          "--peer-timeout-s", "60", "--log-level", "WARNING"),
                            out / "plant.log")
        procs.append(plant)
        attacker = None
        if attack:
            attacker = subprocess.Popen(
                [sys.executable, str(HERE / "_reliability.py"), "attack", "--port", str(port),
                 "--seconds", "120"], stdout=subprocess.PIPE, text=True,
                start_new_session=True)
            procs.append(attacker)
        comp = start_group(companion_command(gains, str(scn), port, "--signing-key", str(key),
                                             "--no-zenoh", "--exit-after-silence-s", "2",
                                             "--max-duration-s", "120", "--log-dir",
                                             str(out / "comp"), "--log-level", "warning"),
                           out / "comp.log")
        procs.append(comp)
        plant.wait(timeout=180)
        comp.wait(timeout=60)
    assert plant.returncode == 0, ((out / "plant.log").read_text()[-3000:] + "\n--- companion:\n"
                                   + (out / "comp.log").read_text()[-3000:])
    return out


def test_unsigned_and_wrongly_signed_commands_rejected(tmp_path: Path,
                                                       paper_gains_path: Path) -> None:
    scn = write_scenario(tmp_path / "scn.toml", DURATION_S)
    key = tmp_path / "key"
    write_signing_key(key)
    clean = _fly(tmp_path, "clean", paper_gains_path, scn, key, attack=False)
    hit = _fly(tmp_path, "attacked", paper_gains_path, scn, key, attack=True)

    n = int(DURATION_S * 250)
    s_clean = read_json(clean / "plant" / "link_stats.json")
    s_hit = read_json(hit / "plant" / "link_stats.json")
    assert s_clean["ticks_done"] == s_hit["ticks_done"] == n
    assert s_clean["rx_commands_ok"] == s_hit["rx_commands_ok"] == n
    assert s_clean["rx_bad_signature"] == 0
    # The attacker's forged commands (a pair per ms, every stamp in turn) reached the
    # plant and every one was rejected for its signature; none was applied.
    assert s_hit["rx_bad_signature"] > n, s_hit
    # Its unsigned HEARTBEAT is refused too: it never became a client, only the companion.
    assert s_hit["clients"] == [s_hit["paired_peer"]], s_hit
    assert s_hit["rx_commands_invalid"] == 0 and s_hit["rx_commands_stale"] == 0, s_hit
    # The vehicle is not affected: the true trajectory is the same, tick for tick.
    cols = [c for c in read_csv(clean / "plant" / "truth.csv")[0] if c.startswith("true_")
            or c.startswith("cmd_")]
    a = read_csv(clean / "plant" / "truth.csv")
    b = read_csv(hit / "plant" / "truth.csv")
    assert len(a) == len(b) == n
    assert all(ra[c] == rb[c] for ra, rb in zip(a, b) for c in cols)
    assert all(r["cmd_source"] == "0" for r in b)
