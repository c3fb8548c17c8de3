"""The companion killed (SIGKILL) mid-flight and restarted, real time: the plant fails safe.

Each case kills the first companion at a stated sensor time -- in hover (3 s, before the
reference step at 5 s), mid reference step (5.6 s), mid fault (7 s, in a z bias fault from
6 s to 9 s) -- and starts a second one ``restart_after_s`` later; two scenario seeds each.
While no command comes, the plant's own failsafe flies (plant_sim/failsafe.py, from its true
state): after ``--command-loss-timeout-s`` an attitude and altitude hold
(``cmd_source`` 2) for ``--failsafe-hold-s``, then a controlled descent (3) to the ground
plane of the scenario (``[ground] z_m``, 1 m below the hover point here), then motors at
their minimum once landed (4).  The hover case restarts late (4 s): the vehicle has landed
and rests on the ground, and the new companion takes off from there.  The others restart
at once: the new companion takes over in the air.

Asserted, every case: the failsafe ran, in order (hold, then descent, then landed); the tilt
stayed below ``TILT_MAX_RAD`` while it ran; the altitude was held within ``HOLD_DZ_M`` of
its entry value during the hold; the descent went down at no more than the stated rate;
when it landed, the vehicle rested exactly at the ground (never below) and the plant
counted the touchdown; fresh commands came back and stayed; the restarted companion's
estimate (``xhat``, the one its tracker uses) is within 0.2 m (x, y, z) and 0.1 rad
(psi, theta, phi) of the truth from 2 s after its first command to the end.

The restarted companion is started without ``--scenario`` (constant ``--setpoint``): its
observer bank initialises from the first measurement set it receives (with the scenario it
would start from ``initial.estimate``, a wrong heading and position seconds into the flight).
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest

from _reliability import all_finite, read_csv, read_json, write_scenario
from tools.bench import companion_command, plant_command, process_groups, start_group, stop_group
from shared.net import free_udp_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

DURATION_S = 16.0
GROUND_Z_M = -1.0
#: Plant command-loss timeout (s): 0.1 s = 25 ticks of the last (held) command.  The paper
#: tracker's motor commands swing by +-1 (normalised) from one tick to the next, so a long
#: hold of one frozen command tilts the vehicle before the failsafe starts (the default
#: 0.5 s: measured, upside down within 1 s under the old open-loop failsafe); 0.1 s of the
#: worst such command turns it by 0.005 rad.  Shorter (20 ms) trips on the companion's own
#: scheduling stalls on a busy 2-core machine: short failsafe episodes, handed back at once.
LOSS_TIMEOUT_S = 0.1
HOLD_S = 1.0
DESCEND_RATE_M_S = 0.7
FAULT = {"sensor": "z", "kind": "bias", "start_s": 6.0, "end_s": 9.0, "magnitude": 0.5}
#: Bounds asserted during the failsafe (measured values: docs/failsafe.md).
TILT_MAX_RAD = 0.3
HOLD_DZ_M = 0.5
RECONVERGE_S = 2.0
POS_ERR_M, ANG_ERR_RAD = 0.2, 0.1

#: (name, kill time s, restart delay s, fault).
CASES = [("hover", 3.0, 4.0, None), ("step", 5.6, 0.5, None), ("fault", 7.0, 0.5, FAULT)]


def _wait_text(path: Path, text: str, proc, timeout_s: float) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and proc.poll() is None:
        if path.exists() and text in path.read_text():
            return
        time.sleep(0.05)
    raise AssertionError(f"{text!r} not in {path} within {timeout_s} s")


def _run(tmp_path: Path, gains: Path, seed: int, kill_s: float, restart_after_s: float,
         fault: dict | None) -> None:
    scn = write_scenario(tmp_path / "scn.toml", DURATION_S, fault, seed=seed)
    scn.write_text(scn.read_text() + f"\n[ground]\nz_m = {GROUND_Z_M}\n")
    port = free_udp_port()
    with process_groups() as procs:
        plant = start_group(plant_command(str(scn), port, "--realtime", "--log-dir",
                                          str(tmp_path / "plant"), "--peer-timeout-s", "60",
                                          "--command-loss-timeout-s", str(LOSS_TIMEOUT_S),
                                          "--failsafe-hold-s", str(HOLD_S),
                                          "--log-level", "INFO"), tmp_path / "plant.log")
        procs.append(plant)

        def companion(name: str, restart: bool = False):
            where = ["--setpoint", "1,1,1,1.2217"] if restart else []
            p = start_group(companion_command(gains, None if restart else str(scn), port,
                                              *where, "--realtime", "--no-zenoh",
                                              "--log-dir", str(tmp_path / name),
                                              "--max-duration-s", "120", "--log-level", "info"),
                            tmp_path / f"{name}.log")
            procs.append(p)
            return p

        first = companion("comp1")
        _wait_text(tmp_path / "comp1.log", "first measurement set", plant, 90)
        time.sleep(kill_s)        # sensor time = wall time here (not an assertion)
        stop_group(first, sig=signal.SIGKILL)
        time.sleep(restart_after_s)
        second = companion("comp2", restart=True)
        plant.wait(timeout=DURATION_S * 4 + 60)
        stop_group(second)
    assert plant.returncode == 0, (tmp_path / "plant.log").read_text()[-3000:]
    assert first.returncode == -signal.SIGKILL


def _check(tmp_path: Path, name: str, seed: int) -> dict:
    truth = read_csv(tmp_path / "plant" / "truth.csv")
    t = [int(r["t_us"]) * 1e-6 for r in truth]
    src = [int(r["cmd_source"]) for r in truth]
    z = [float(r["true_z_m"]) for r in truth]
    episodes = []                 # (first, last) tick index of each failsafe episode
    for i, s in enumerate(src):
        if s in (2, 3, 4):
            if episodes and episodes[-1][1] == i - 1:
                episodes[-1][1] = i
            else:
                episodes.append([i, i])
    assert episodes, "no failsafe tick"
    stats = read_json(tmp_path / "plant" / "link_stats.json")
    assert stats["failsafe_ticks"] == sum(b - a + 1 for a, b in episodes)
    assert "failsafe" in (tmp_path / "plant.log").read_text()
    # The kill's episode is the long one; any other (a scheduling stall of a companion
    # longer than the loss timeout) is short and handed back to fresh commands.
    i0, i1 = max(episodes, key=lambda e: e[1] - e[0])
    assert t[i0] > 0.5 * DURATION_S / 4 and t[i1] - t[i0] > 1.0, (t[i0], t[i1])
    others = [(round(t[a], 3), round(t[b] - t[a] + 0.004, 3)) for a, b in episodes
              if a != i0]
    assert all(d < 0.5 for _, d in others), others
    fs = list(range(i0, i1 + 1))
    # In order (hold, descent, landed), between commands before and fresh ones after.
    assert src[i0 - 1] in (0, 1) and src[i0] == 2 and src[i0:i1 + 1] == sorted(src[i0:i1 + 1])
    after = src[i1 + 1:]
    # Fresh commands fly it from then on: a tick whose command came late is "held" (1), a
    # wall-clock matter (measured 86 % fresh with three other test runs on the 2 cores,
    # over 90 % in the earlier runs with less load), so the bound is loose; a failsafe
    # again would show above.
    assert after and after[0] == 0 and after.count(0) > 0.5 * len(after) > 250

    tilt = max(max(abs(float(truth[i]["true_theta_rad"])), abs(float(truth[i]["true_phi_rad"])))
               for i in fs)
    assert tilt < TILT_MAX_RAD, tilt
    hold = [i for i in fs if src[i] == 2]
    dz_hold = max(abs(z[i] - z[i0]) for i in hold)
    assert dz_hold < HOLD_DZ_M, dz_hold
    out = {"case": name, "seed": seed, "kill_t_s": round(t[i0], 3),
           "failsafe_s": round(t[i1] - t[i0] + 0.004, 3), "tilt_max_rad": round(tilt, 3),
           "hold_dz_max_m": round(dz_hold, 3), "z_entry_m": round(z[i0], 3),
           "other_episodes": others}
    desc = [i for i in fs if src[i] == 3]
    if len(desc) > 250:
        # 1 s into the descent: going down, never faster than the stated rate.
        w = [float(truth[i]["true_w_m_s"]) for i in desc[250:]]
        assert max(w) < -0.1 and min(w) > -(DESCEND_RATE_M_S + 0.05), (min(w), max(w))
        out["descent_w_m_s"] = [round(min(w), 3), round(max(w), 3)]
    cut = [i for i in fs if src[i] == 4]
    assert min(z) >= GROUND_Z_M
    if cut:
        # Landed: touchdown counted, the vehicle rests exactly at the ground until takeoff.
        assert stats["touchdowns"] >= 1
        assert all(z[i + 1] == GROUND_Z_M for i in cut)
        out["touchdown_t_s"] = round(t[cut[0]], 3)
        out["touchdown_after_entry_s"] = round(t[cut[0]] - t[i0], 3)
        out["rest_s"] = round(len(cut) * 0.004, 3)
    out["touchdowns"] = stats["touchdowns"]

    # The restarted companion re-converged within 2 s of its first command, and stayed.
    rows = read_csv(tmp_path / "comp2" / "companion.csv")
    assert rows and all_finite(rows, "xhat_")
    by_t = {r["t_us"]: r for r in truth}
    t_first = t[i1 + 1]
    late = [r for r in rows if int(r["t_us"]) * 1e-6 >= t_first + RECONVERGE_S
            and r["t_us"] in by_t]
    assert len(late) > 250, (len(late), t_first)
    err = {}
    for axis, unit in (("x", "m"), ("y", "m"), ("z", "m"), ("psi", "rad"), ("theta", "rad"),
                       ("phi", "rad")):
        err[axis] = max(abs(float(r[f"xhat_{axis}"]) - float(by_t[r["t_us"]][f"true_{axis}_{unit}"]))
                        for r in late)
    # The time from the first command at which every error is (and stays) within bounds.
    def bad(r) -> bool:
        tr = by_t.get(r["t_us"])
        return tr is not None and (
            max(abs(float(r[f"xhat_{a}"]) - float(tr[f"true_{a}_m"])) for a in "xyz") >= POS_ERR_M
            or max(abs(float(r[f"xhat_{a}"]) - float(tr[f"true_{a}_rad"]))
                   for a in ("psi", "theta", "phi")) >= ANG_ERR_RAD)
    last_bad = max((int(r["t_us"]) * 1e-6 for r in rows if bad(r)), default=t_first)
    early = [r for r in rows if int(r["t_us"]) * 1e-6 < t_first + RECONVERGE_S
             and r["t_us"] in by_t]
    out["errors_first_2s"] = {
        a: round(max((abs(float(r[f"xhat_{a}"]) - float(by_t[r["t_us"]][f"true_{a}_{u}"]))
                      for r in early), default=float("nan")), 4)
        for a, u in (("x", "m"), ("y", "m"), ("z", "m"), ("psi", "rad"), ("theta", "rad"),
                     ("phi", "rad"))}
    out["first_command_t_s"] = round(t_first, 3)
    out["reconverged_after_s"] = round(max(last_bad - t_first, 0.0), 3)
    out["errors_from_2s"] = {k: round(v, 4) for k, v in err.items()}
    print("RESTART", json.dumps(out))
    assert max(err["x"], err["y"], err["z"]) < POS_ERR_M, out
    assert max(err["psi"], err["theta"], err["phi"]) < ANG_ERR_RAD, out
    return out


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("name,kill_s,restart_after_s,fault", CASES,
                         ids=[c[0] for c in CASES])
def test_companion_killed_and_restarted(tmp_path: Path, paper_gains_path: Path, name: str,
                                        kill_s: float, restart_after_s: float,
                                        fault: dict | None, seed: int) -> None:
    _run(tmp_path, paper_gains_path, seed, kill_s, restart_after_s, fault)
    out = _check(tmp_path, name, seed)
    if name == "hover":
        # The late restart: the failsafe had the time to land (about 1 s hold + 2 s descent).
        assert "touchdown_t_s" in out and out["touchdowns"] == 1, out
