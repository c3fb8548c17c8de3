"""Structural isolability (design.isolability): known answers, the paper's channels, the gains
file record, and the decision's verdict table built from it.  No synthesis, no run."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from _fixture_gains import cached_fixture_gains
from design import isolability as iso
from design.gains_check import check_file
from design.lpv import build_lpv
from design.measurements import CHANNEL_NAMES, PAPER_MONITORED_SENSORS, output_matrix
from design.vehicle import load_airframe


@pytest.fixture(scope="module")
def A() -> np.ndarray:
    return build_lpv(load_airframe("paper")).A


# --------------------------------------------------------------------------- hand-built
def test_pairwise_and_groups_of_a_hand_built_structure():
    """Three units a, b, c and two observers no_a, no_b.  Any fault: a fires no_b, b fires
    no_a, c fires both.  Bias: a's bias is hidden from no_b (so its bias signature is
    empty), c's bias is hidden from no_a (so it looks like b's)."""
    units = ("a", "b", "c")
    S_any = np.array([[0, 1, 1],
                      [1, 0, 1]], dtype=bool)
    S_bias = np.array([[0, 1, 0],
                       [0, 0, 1]], dtype=bool)
    # bias columns: a [0,0] (undetectable), b [1,0], c [0,1]
    p = iso.pairwise(S_any, S_bias, units)
    assert p["a"] == {"b": iso.YES, "c": iso.YES}
    assert p["b"]["c"] == iso.YES
    # now make c's bias look like b's
    S_bias2 = np.array([[0, 1, 1],
                        [0, 0, 0]], dtype=bool)
    p2 = iso.pairwise(S_any, S_bias2, units)
    assert p2["b"]["c"] == p2["c"]["b"] == iso.NOT_BIAS
    table = dict(iso.verdict_table(S_any, S_bias2, units))
    assert table == {0b10: ("a",), 0b01: ("b", "c"), 0b11: ("c",)}
    # two units with equal any-signatures are not isolable and form a group
    S_same = np.array([[1, 1, 0], [1, 1, 1]], dtype=bool)
    p3 = iso.pairwise(S_same, S_same, units)
    assert p3["a"]["b"] == iso.NO
    assert dict(iso.verdict_table(S_same, S_same, units))[0b11] == ("a", "b")
    assert iso.group_name(("a", "b")) == "a|b"


def test_mask_of_is_bits_over_residuals():
    assert iso.mask_of(np.array([True, False, True])) == 0b101


def test_feasibility_of_a_channel_set(A):
    """Only x, y, z, psi (the paper's outputs): dropping z leaves w unobservable (z itself
    would be dead-reckoned from it), dropping psi leaves r unobservable: the paper's own
    set has no GOS bank."""
    ok, bad = iso.observer_feasible(A, "z", ("x", "y", "z", "psi"))
    assert not ok and bad == ("w",)
    ok, bad = iso.observer_feasible(A, "psi", ("x", "y", "z", "psi"))
    assert not ok and bad == ("r",)
    # with the stream's channels every unit can have its own observer
    for u in ("x", "y", "z", "psi", "attitude", "velocity", "gyro", "baro", "mag"):
        assert iso.observer_feasible(A, u)[0], u


def test_dead_reckoned_states(A):
    C = output_matrix(iso.without("x"))
    assert [iso.STATE_NAMES[j] for j in iso.dead_reckoned(A, C)] == ["x"]
    assert iso.dead_reckoned(A, output_matrix(CHANNEL_NAMES)) == ()


# --------------------------------------------------------------------------- the stream
def test_signature_table_of_the_streams_channels(A):
    a = iso.analyse(A, left_out={})          # every unit that passes the analysis
    units = a["units"]
    assert units == ["x", "y", "z", "psi", "attitude", "velocity", "gyro", "baro", "mag"]
    assert a["candidates"] == units and a["monitored"] == units
    # the design's own choice leaves velocity out (iso.LEFT_OUT, for its false alarms)
    d = iso.analyse(A)
    assert d["monitored"] == [u for u in units if u != "velocity"]
    assert set(d["left_out"]) == {"velocity"}
    col = {u: k for k, u in enumerate(units)}
    row = {r: j for j, r in enumerate(a["residuals"])}
    S_any, S_bias = np.array(a["signature_any"]), np.array(a["signature_bias"])
    # GOS: a fault on unit k fires every residual but no_k
    for u in units:
        assert S_any[:, col[u]].tolist() == [int(r != f"no_{u}") for r in a["residuals"]]
    # x and y have no second source: a constant bias is hidden from every observer
    assert not S_bias[:, col["x"]].any() and not S_bias[:, col["y"]].any()
    # z vs baro, psi vs mag: isolable except a constant bias (each pair's bias signatures
    # are equal: the observer without one has the other as its only source)
    assert a["pairwise"]["z"]["baro"] == a["pairwise"]["baro"]["z"] == iso.NOT_BIAS
    assert a["pairwise"]["psi"]["mag"] == iso.NOT_BIAS
    assert S_bias[row["no_baro"], col["z"]] == 0 and S_bias[row["no_z"], col["baro"]] == 0
    assert S_bias[row["no_mag"], col["psi"]] == 0 and S_bias[row["no_psi"], col["mag"]] == 0
    # every other pair is isolable
    for ua in units:
        for ub in units:
            if ua != ub and {ua, ub} not in ({"z", "baro"}, {"psi", "mag"}):
                assert a["pairwise"][ua][ub] == iso.YES, (ua, ub)
    assert sorted(map(tuple, a["groups"])) == [("psi", "mag"), ("z", "baro")]
    text = iso.format_table(a)
    assert "groups reported as one: z|baro, psi|mag" in text


def test_paper_mode_groups(A):
    """The paper's four monitored: the five unmonitored units fire every residual (one
    group); a z fault's pattern is also a constant baro bias's, a psi fault's a mag bias's."""
    a = iso.analyse(A, monitored=PAPER_MONITORED_SENSORS)
    verdicts = {v["mask"]: v["name"] for v in a["verdicts"]}
    assert verdicts == {0b1110: "x", 0b1101: "y", 0b1011: "z|baro", 0b0111: "psi|mag",
                        0b1111: "attitude|velocity|gyro|baro|mag"}
    assert a["pairwise"]["gyro"]["baro"] == iso.NO
    assert a["pairwise"]["x"]["y"] == iso.YES


def test_unknown_or_unobservable_monitored_unit_is_refused(A):
    with pytest.raises(iso.IsolabilityError, match="unknown failure unit"):
        iso.analyse(A, monitored=("x", "lidar"))
    with pytest.raises(iso.IsolabilityError, match="cannot have its own observer"):
        iso.analyse(A, channels=("x", "y", "z", "psi"), monitored=("z",))


# --------------------------------------------------------------------------- gains file
def test_gains_file_keeps_the_analysis_under_the_integrity_record(tmp_path, A):
    from design.gains import load, save

    g = dataclasses.replace(cached_fixture_gains(),
                            isolability=iso.analyse(A, monitored=PAPER_MONITORED_SENSORS))
    path = save(g, tmp_path / "g.json")
    assert load(path).isolability == json.loads(json.dumps(g.isolability))
    d = json.loads(path.read_text())
    assert "isolability" in d["integrity"]["fields"]
    check_file(path, integrity=True)        # recomputes the digests; raises if one differs
    d["isolability"]["groups"] = []
    path.write_text(json.dumps(d))
    with pytest.raises(Exception, match="isolability"):
        check_file(path, integrity=True)


def test_decision_table_from_a_file_without_the_record():
    """A gains file older than the record: the companion recomputes it (numpy only)."""
    from companion.decision import candidates_of, verdict_table

    g = cached_fixture_gains()
    assert g.isolability is None
    table = verdict_table(g)
    assert dict(table)[0b1011] == ("z", "baro")
    assert candidates_of(0b1011, table)[:2] == ("z", "baro")
    assert candidates_of(0, table) == ()
