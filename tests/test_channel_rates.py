"""Channels refreshed slower than the sets (the ``realistic`` 50 Hz barometer and
magnetometer): recorded by the design, delivered so by the threshold calibration.

Known answers and invariants: the calibration's delivery holds each channel between its
fresh sets (the assembly's hold); the exponential moving mean of a held white sequence has
the closed-form spread of a sequence of n-sample blocks (about sqrt(n) times a white one's:
why a calibration with a white 250 Hz barometer put the ``realistic`` thresholds too low);
a rate at the set rate, or none, changes no calibrated number; holding a channel changes
nothing for an observer that does not use it and raises its moving-mean floor in those
that do; the design writes every channel's rate, the scenario gives them.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest

from companion.decision import (DecisionConfig, _deliver, _ema, calibrate, channel_periods)
from design.pipeline import DesignOptions, channel_rates
from shared.scenario import load_scenario, measurement_rates_hz

DT = 0.004


def _held_ema_variance(sigma: float, n: int, a: float) -> float:
    """Stationary variance of ``m += a (x - m)`` for x white (std sigma) held n samples,
    averaged over the phase in the block: at a block's end ``V = sigma^2 (1 - b^n) /
    (1 + b^n)`` (b = 1 - a), i samples into the next ``b^(2i) V + (1 - b^i)^2 sigma^2``."""
    b = 1.0 - a
    v_end = sigma * sigma * (1.0 - b ** n) / (1.0 + b ** n)
    return float(np.mean([b ** (2 * i) * v_end + (1.0 - b ** i) ** 2 * sigma * sigma
                          for i in range(1, n + 1)]))


def test_delivery_holds_each_channel_between_its_fresh_sets() -> None:
    rng = np.random.default_rng(0)
    periods = np.array([1, 5, 3], dtype=np.int64)
    y = rng.standard_normal((40, 3))
    held, valid = np.zeros(3), np.ones(3, dtype=bool)
    for k in range(y.shape[0]):
        out = _deliver(k, y[k], periods, held, valid)
        assert out is held
        np.testing.assert_array_equal(valid, k % periods == 0)
        np.testing.assert_array_equal(held, [y[k - k % n, c] for c, n in enumerate(periods)])


@pytest.mark.parametrize("n", [1, 5])
def test_moving_mean_of_a_held_white_sequence_has_the_known_spread(n: int) -> None:
    a = 1.0 - math.exp(-DT / 0.2)                       # tau_mean_s = 0.2 s at 250 Hz
    steps = 400_000
    y = np.random.default_rng(n).standard_normal((steps, 1))
    periods = np.array([n], dtype=np.int64)
    held, valid = np.zeros(1), np.ones(1, dtype=bool)
    x = np.empty(steps)
    for k in range(steps):
        x[k] = _deliver(k, y[k], periods, held, valid)[0]
    m = _ema(x, a)[1000:]
    assert m.var() == pytest.approx(_held_ema_variance(1.0, n, a), rel=0.06)
    if n > 1:
        # about n times a white sequence's (tau >> the hold): the cause of the alarms
        ratio = _held_ema_variance(1.0, n, a) / _held_ema_variance(1.0, 1, a)
        assert 0.9 * n < ratio < n


def test_channel_periods_from_the_records_or_an_override(paper_gains) -> None:
    names = paper_gains.channel_names
    assert all(c["rate_hz"] == 250.0 for c in paper_gains.channels)   # the design's default
    assert (channel_periods(paper_gains) == 1).all()
    p = channel_periods(paper_gains, {"z_baro": 50, "psi_mag": 125})
    assert p[names.index("z_baro")] == 5 and p[names.index("psi_mag")] == 2
    assert (np.delete(p, [names.index("z_baro"), names.index("psi_mag")]) == 1).all()
    for c in paper_gains.channels:                        # a file written before the record
        del c["rate_hz"]
    assert (channel_periods(paper_gains) == 1).all()
    for bad in (0.0, -50.0, 500.0, float("nan")):
        with pytest.raises(ValueError, match="z_baro"):
            channel_periods(paper_gains, {"z_baro": bad})


def test_rates_at_the_set_rate_change_no_threshold(paper_gains) -> None:
    cfg = DecisionConfig(sample_time_s=paper_gains.sample_time_s)
    recorded = calibrate(paper_gains, 8.0, 3, cfg)        # rate_hz 250 on every channel
    given = calibrate(paper_gains, 8.0, 3, cfg, rates_hz={c: 250.0 for c in
                                                          paper_gains.channel_names})
    for c in paper_gains.channels:
        del c["rate_hz"]
    none = calibrate(paper_gains, 8.0, 3, cfg)
    assert recorded == given == none


def test_a_held_channel_raises_the_floor_only_where_it_is_used(paper_gains) -> None:
    cfg = DecisionConfig(sample_time_s=paper_gains.sample_time_s)
    white = calibrate(paper_gains, 8.0, 3, cfg)
    held = calibrate(paper_gains, 8.0, 3, cfg, rates_hz={"z_baro": 50.0})
    names, units = paper_gains.channel_names, paper_gains.monitored_sensors
    k = units.index("baro")                               # no_baro: no z_baro channel
    assert held.thresholds[k] == white.thresholds[k]
    assert held.mean_thresholds[k] == white.mean_thresholds[k]
    assert held.mean_weights[k] == white.mean_weights[k]
    assert held.gates == white.gates                      # x and y only
    zb = names.index("z_baro")
    ww, wh = np.array(white.mean_weights), np.array(held.mean_weights)
    use = ww[:, zb] > 0
    assert use.sum() == len(units) - 1
    # the floor (1 / weight) of the held channel's moving mean: about sqrt(5) x (2.1-2.4
    # measured), and the moving RMS of the peak in the observers that use both height
    # sources (GNSS z and the baro disagree for 20 ms at a time): 1.2-1.4 x measured
    rise = ww[use, zb] / wh[use, zb]
    assert np.all((rise > 1.6) & (rise < math.sqrt(5.0) * 1.2)), rise
    both = np.flatnonzero(use & (ww[:, names.index("z")] > 0))
    assert len(both) == len(units) - 2                    # all but no_z and no_baro
    assert all(held.thresholds[i] > 1.1 * white.thresholds[i] for i in both)


def test_the_design_records_every_channels_rate() -> None:
    rates = channel_rates(DesignOptions(channel_rates_hz={"z_baro": 50.0}))
    assert rates["z_baro"] == 50.0
    assert all(v == 250.0 for c, v in rates.items() if c != "z_baro")
    for bad, match in (({"baro": 50.0}, "unknown"), ({"z_baro": 500.0}, "z_baro"),
                       ({"psi_mag": 0.0}, "psi_mag")):
        with pytest.raises(ValueError, match=match):
            channel_rates(DesignOptions(channel_rates_hz=bad))


def test_the_scenario_gives_the_rates_the_design_is_run_with() -> None:
    from tools.sitl import design_inputs

    real = measurement_rates_hz(load_scenario("realistic"))
    assert real["z_baro"] == 50.0 and real["psi_mag"] == 50.0
    assert all(v == 250.0 for c, v in real.items() if c not in ("z_baro", "psi_mag"))
    assert set(measurement_rates_hz(load_scenario("paper")).values()) == {250.0}
    args, material = design_inputs(load_scenario("realistic"))
    given = args[args.index("--channel-rates") + 1].split(",")
    assert "z_baro=50.0" in given and "psi_mag=50.0" in given and len(given) == 14
    sc = load_scenario("realistic")
    _, white = design_inputs(dataclasses.replace(sc, rates=dataclasses.replace(
        sc.rates, baro=250, mag=250)))
    assert material != white                              # the gains cache key has the rates


def test_design_cli_rejects_a_bad_channel_rate(tmp_path) -> None:
    for bad, match in (("z_baro=0", "must be positive"), ("z_baro=500", "at most the set")):
        r = subprocess.run([sys.executable, "-m", "design", "--airframe", "paper", "--out",
                            str(tmp_path / "g.json"), "--channel-rates", bad],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, r.stderr
        assert match in r.stderr and "z_baro" in r.stderr
        assert not (tmp_path / "g.json").exists()
