"""companion.steplog: queued rows come out exactly as the former synchronous writer wrote them."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np

from companion.steplog import StepLog, columns

NAMES = ("nominal", "no_x", "no_y", "no_z", "no_psi")


def _reference_line(ms, r, state, sensor, ref, compute_us) -> str:
    """The row format of the writer this module replaced (kept here as the reference),
    with its repr of floats replaced by the documented %.12g."""
    def rp(v: float) -> str:
        return "%.12g" % v
    bits = (1 << np.arange(14)).astype(np.int64)
    obs = np.column_stack((r.residual_norm, r.statistic, r.threshold)).ravel().tolist()
    return (f"{ms.t_s!r},{ms.t_us},"
            + ",".join(map(rp, r.xhat_source.tolist())) + ","
            + ",".join(map(rp, r.xhat_nominal.tolist())) + ","
            + ",".join(map(rp, ms.y.tolist())) + ","
            + str(int(bits[ms.valid].sum())) + ","
            + ",".join("" if v != v else rp(v) for v in obs) + ","
            + f"{state},{sensor or ''},"
            + "".join("1" if f else "0" for f in r.signature.values())
            + f",{';'.join(ms.invalid_sensors)},{r.source},"
            + ",".join(map(rp, ref.tolist())) + ","
            + ",".join(map(rp, r.U.tolist())) + ","
            + ",".join(map(rp, r.motors.tolist()))
            + f",{int(r.saturated)},{compute_us:.1f}\n")


def _step(rng: np.random.Generator, k: int, stat: np.ndarray):
    valid = rng.random(14) > 0.2
    ms = SimpleNamespace(t_s=k * 0.004, t_us=k * 4000, y=rng.normal(size=14), valid=valid,
                         invalid_sensors=("baro",) if k % 7 == 0 else ())
    stat[1:] = rng.random(4)          # reused array, as Core reuses its statistic buffer
    r = SimpleNamespace(xhat_source=rng.normal(size=12), xhat_nominal=rng.normal(size=12),
                        residual_norm=rng.random(5), statistic=stat,
                        threshold=np.r_[np.nan, rng.random(4)],
                        signature={"x": k % 2 == 0, "y": False, "z": True, "psi": False},
                        source="no_y" if k % 3 else "nominal", U=rng.normal(size=4),
                        motors=rng.normal(size=4), saturated=k % 5 == 0)
    xs = r.xhat_source.copy()
    xs[k % 12] = np.nan if k % 11 == 0 else xs[k % 12]
    r.xhat_source = xs
    return ms, r, ("isolated" if k % 4 else "nominal"), ("y" if k % 4 else None), \
        rng.normal(size=4), 12.34 + k


def test_rows_match_the_reference_writer_and_snapshot_at_write(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    log = StepLog(tmp_path / "c.csv", NAMES, max_pending=7)
    stat = np.full(5, np.nan)
    expected = []
    for k in range(50):
        args = _step(rng, k, stat)
        expected.append(_reference_line(*args))     # formatted before the buffer changes
        log.write(*args)
        assert log.pending <= 7                     # the bound holds without any drain
        if k % 9 == 0:
            assert log.drain(2) <= 2
    log.close()
    lines = (tmp_path / "c.csv").read_text().splitlines(keepends=True)
    assert lines[0] == ",".join(columns(NAMES)) + "\n"
    assert lines[1:] == expected
    assert log.rows == 50 and log.pending == 0


def test_header_has_one_triple_per_observer() -> None:
    cols = columns(NAMES)
    assert len(cols) == len(set(cols))
    assert [c for c in cols if c.startswith("res_")] == [f"res_{n}" for n in NAMES]
    assert cols[:2] == ["t_s", "t_us"] and cols[-1] == "compute_us"
