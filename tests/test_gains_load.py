"""Gains are checked on load (issue 13): the companion refuses a gains file edited after the
design wrote it, naming the field that differs, and the check never imports cvxpy.

The check (:mod:`design.gains_check`) recomputes the integrity record ``python -m design``
writes (one digest per field) and the cheap structural identities of the certificate.
Edited files: the tracker gain x 1.1, one observer's ``Gamma_y`` x 1.1, an observer gain
x 1.1 with its digest "fixed" (caught by the identity ``N = T1 A - K C``); the untouched
file, and the same values written with other float formatting, are accepted.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from design import gains as gains_io
from design.gains_check import GainsIntegrityError, check_file

ROOT = Path(__file__).resolve().parents[1]


def _edit(src: Path, dst: Path, edit) -> Path:
    d = json.loads(src.read_text())
    edit(d)
    dst.write_text(json.dumps(d, indent=1))
    return dst


def _scale(d: dict, *path, factor: float = 1.1) -> None:
    node = d
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = (np.asarray(node[path[-1]]) * factor).tolist()


def _companion(gains: Path, *extra: str) -> subprocess.CompletedProcess:
    # --max-duration-s 0.5 with no plant: an accepted file starts, waits and exits 0
    return subprocess.run([sys.executable, "-m", "companion", "--gains", str(gains),
                           "--scenario", "paper", "--no-zenoh", "--max-duration-s", "0.5",
                           "--mavlink", "udpout:127.0.0.1:9", *extra],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)


def test_untouched_file_accepted(paper_gains_path):
    g = check_file(paper_gains_path)
    assert g.certified
    d = json.loads(Path(paper_gains_path).read_text())
    assert d["integrity"]["scheme"] == gains_io.INTEGRITY_SCHEME
    assert "tracker.K" in d["integrity"]["fields"]
    assert "observers[no_y].Gamma_y" in d["integrity"]["fields"]


def test_float_formatting_does_not_matter(paper_gains_path, tmp_path):
    """Same values, other JSON (no indent, integers where a float is whole): accepted."""
    d = json.loads(Path(paper_gains_path).read_text())
    d["sample_time_s"] = d["sample_time_s"]          # unchanged value
    d["trim_input"] = [int(x) if float(x).is_integer() else x for x in d["trim_input"]]
    d["lpv"]["A"] = [[[int(x) if float(x).is_integer() else x for x in row] for row in M]
                     for M in d["lpv"]["A"]]
    out = tmp_path / "reformatted.json"
    out.write_text(json.dumps(d, separators=(",", ":")))
    check_file(out)


def test_tracker_gain_edited_is_refused(paper_gains_path, tmp_path):
    bad = _edit(paper_gains_path, tmp_path / "k.json", lambda d: _scale(d, "tracker", "K"))
    with pytest.raises(GainsIntegrityError) as err:
        check_file(bad)
    assert err.value.field == "tracker.K"
    assert "edited after certification: tracker.K differs" in str(err.value)


def test_gamma_y_edited_is_refused(paper_gains_path, tmp_path):
    bad = _edit(paper_gains_path, tmp_path / "gy.json",
                lambda d: _scale(d, "observers", 2, "Gamma_y"))
    name = json.loads(bad.read_text())["observers"][2]["name"]
    with pytest.raises(GainsIntegrityError) as err:
        check_file(bad)
    assert err.value.field == f"observers[{name}].Gamma_y"
    assert f"observers[{name}].Gamma_y differs from the certified hash" in str(err.value)


def test_rehashed_edit_caught_by_the_structure(paper_gains_path, tmp_path):
    """An observer gain x 1.1 with the integrity record recomputed: N = T1 A - K C fails."""
    def edit(d):
        _scale(d, "observers", 1, "K")
        d.pop("integrity")
        d["integrity"] = gains_io.integrity_record(d)
    bad = _edit(paper_gains_path, tmp_path / "rehashed.json", edit)
    with pytest.raises(GainsIntegrityError) as err:
        check_file(bad)
    assert "N = T1 A - K C" in str(err.value), str(err.value)


def test_no_integrity_record_is_refused(paper_gains_path, tmp_path):
    bad = _edit(paper_gains_path, tmp_path / "old.json", lambda d: d.pop("integrity"))
    with pytest.raises(GainsIntegrityError, match="no integrity record"):
        check_file(bad)


def test_fixture_gains_pass_the_check(tmp_path):
    from _fixture_gains import build_fixture_gains

    for formulation in ("heading-frame", "paper-lpv"):
        path = gains_io.save(build_fixture_gains(formulation=formulation),
                             tmp_path / f"{formulation}.json")
        check_file(path)


def test_check_does_not_import_cvxpy(paper_gains_path):
    code = ("import sys\n"
            "from design.gains_check import check_file\n"
            f"check_file({str(paper_gains_path)!r})\n"
            "import companion.__main__\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('cvxpy', 'clarabel'))\n"
            "print('IMPORTED', bad)\n"
            "assert not bad, bad\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "IMPORTED []" in r.stdout


def test_companion_refuses_an_edited_file(paper_gains_path, tmp_path):
    bad = _edit(paper_gains_path, tmp_path / "k.json", lambda d: _scale(d, "tracker", "K"))
    r = _companion(bad)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "gains file edited after certification: tracker.K differs from the certified hash" \
        in r.stderr
    assert "Traceback" not in r.stderr


def test_companion_flies_an_edited_file_only_when_told(paper_gains_path, tmp_path):
    bad = _edit(paper_gains_path, tmp_path / "gy.json",
                lambda d: _scale(d, "observers", 2, "Gamma_y"))
    r = _companion(bad, "--allow-uncertified-gains")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Gamma_y differs from the certified hash; flying it anyway" in r.stderr


def test_companion_accepts_the_untouched_file(paper_gains_path):
    r = _companion(paper_gains_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "integrity record and structural identities check" in r.stderr
