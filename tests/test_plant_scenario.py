"""Scenario files: built-ins, validation with file/line/field, nothing half-run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from design.lpv import paper_disturbance_matrix
from plant_sim import cli
from shared.errors import ScenarioError
from shared.scenario import builtin_scenarios, load_scenario, parse_scenario
from plant_sim.testing import scenario_text


def test_builtin_scenarios_load_and_paper_matches_spec() -> None:
    assert {"paper", "paper-fault-free", "realistic"} <= set(builtin_scenarios())
    for name in builtin_scenarios():
        load_scenario(name)
    sc = load_scenario("paper")
    assert sc.duration_s == 50.0 and sc.airframe.name == "paper"
    assert sc.initial_state == (0.2, 0.5, 0.0, 1.2217) + (0.0,) * 8
    assert sc.initial_estimate == (0.2, 0.3) + (0.0,) * 10
    assert np.array_equal(sc.disturbance.R, paper_disturbance_matrix())
    assert sc.disturbance.kind == "uniform" and sc.disturbance.amplitude == 0.5
    assert [p.t_s for p in sc.reference] == [0.0, 5.0, 20.0, 35.0]
    assert sc.reference_at(4.99)[0] == 0.2 and sc.reference_at(5.0)[0] == 1.0
    f1, f2 = sc.faults
    assert (f1.sensor, f1.kind, f1.start_s, f1.end_s) == ("y", "sinusoid", 20.0, 25.0)
    assert (f2.sensor, f2.kind, f2.start_s, f2.end_s) == ("z", "bias", 45.0, None)
    ff = load_scenario("paper-fault-free")
    assert ff.faults == () and ff.initial_state == sc.initial_state and ff.seed == sc.seed
    r = load_scenario("realistic")
    assert r.airframe.name == "small_quad" and not r.airframe.ignore_saturation
    assert len(r.faults) == 2 and r.rates.mag == 50


def _err(text: str) -> ScenarioError:
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(text, source="bad.toml")
    assert isinstance(ei.value, ValueError)
    return ei.value


def _line_of(text: str, needle: str, after: str = "") -> int:
    lines = text.splitlines()
    start = next(i for i, l in enumerate(lines) if after in l) if after else 0
    return next(i for i, l in enumerate(lines) if i >= start and needle in l) + 1


def test_unknown_field_names_line_and_field() -> None:
    text = scenario_text(extra="[noise]\nposition = 0.1\npositon_typo = 0.2\n", noise=False)
    e = _err(text)
    assert (e.file, e.field, e.line) == ("bad.toml", "noise.positon_typo", _line_of(text, "positon_typo"))
    assert "unknown field" in str(e) and f"bad.toml:{e.line}" in str(e)


def test_wrong_type_names_line_and_field() -> None:
    text = scenario_text().replace("duration_s = 1.0", 'duration_s = "long"')
    e = _err(text)
    assert e.field == "scenario.duration_s" and e.line == _line_of(text, "duration_s")
    assert "finite number" in str(e)


def test_fault_on_unknown_sensor_and_window_outside_duration() -> None:
    extra = ('[[fault]]\nsensor = "y"\nkind = "bias"\nstart_s = 0.1\nmagnitude = 1.0\n\n'
             '[[fault]]\nsensor = "lidar"\nkind = "bias"\nstart_s = 0.1\nmagnitude = 1.0\n\n'
             '[[fault]]\nsensor = "z"\nkind = "bias"\nstart_s = 0.5\nend_s = 3.0\nmagnitude = 1.0\n')
    text = scenario_text(extra=extra)
    e = _err(text)
    fields = {i.field: i for i in e.issues}
    assert set(fields) == {"fault[2].sensor", "fault[3].end_s"}
    assert fields["fault[2].sensor"].line == _line_of(text, '"lidar"')
    assert fields["fault[3].end_s"].line == _line_of(text, "end_s = 3.0")
    assert "no such sensor 'lidar'" in str(e) and "after the end of the run" in str(e)


@pytest.mark.parametrize("extra,field,words", [
    ("[rates]\ncontrol = 300\n", "rates.control", "divide"),
    ("[rates]\nattitude = 100\n", "rates.attitude", "divide"),
    ("[rates]\nmag = 60\n", "rates.mag", "divide"),
    ('[disturbance]\nkind = "uniform"\namplitude = 0.5\nrate_hz = 300\n', "disturbance.rate_hz", "divide"),
    ('[disturbance]\nkind = "sometimes"\n', "disturbance.kind", "unknown kind"),
    ('[[fault]]\nsensor = "y"\nkind = "bias"\nstart_s = 2.0\nmagnitude = 1.0\n', "fault[1].start_s", "outside"),
    ('[[fault]]\nsensor = "y"\nkind = "bias"\nstart_s = 0.1\n', "fault[1].magnitude", "missing"),
    ('[[fault]]\nsensor = "y"\nkind = "wobble"\nstart_s = 0.1\n', "fault[1].kind", "unknown kind"),
    ('[[fault]]\nsensor = "y"\nkind = "bias"\nstart_s = 0.1\nmagnitude = 1\namplitude = 2\n',
     "fault[1].amplitude", "unknown field"),
    ('[[fault]]\nsensor = "mag_x"\nkind = "slow"\nstart_s = 0.1\nrate_hz = 250\n', "fault[1].rate_hz", "below"),
    ('[[fault]]\nsensor = "x"\nkind = "delayed"\nstart_s = 0.1\ndelay_s = 0.005\n', "fault[1].delay_s", "ticks"),
    ('[[fault]]\nsensor = "x"\nkind = "spikes"\nstart_s = 0.1\nprobability = 2\nmagnitude = 1\n',
     "fault[1].probability", "[0, 1]"),
    ('[[reference]]\nt_s = 0.5\nx_m = 0\ny_m = 0\nz_m = 0\npsi_rad = 0\n', "reference[1].t_s", "first step"),
    ("[weather]\nrain = true\n", "weather", "unknown table"),
])
def test_semantic_errors_are_located(extra: str, field: str, words: str) -> None:
    text = scenario_text(extra=extra)
    e = _err(text)
    hit = [i for i in e.issues if i.field == field]
    assert hit, [str(i) for i in e.issues]
    assert words in hit[0].message and hit[0].line is not None
    key = field.split(".")[-1].split("[")[0]
    line = text.splitlines()[hit[0].line - 1]
    # A missing key has no line of its own: its table's header is named instead.
    assert (line.startswith("[") if words == "missing" else key in line), line


def test_initial_state_length_and_duration_ticks() -> None:
    e = _err(scenario_text(state="[0, 0, 0]"))
    assert e.field == "initial.state" and "12 entries" in str(e)
    e = _err(scenario_text(duration_s=1.001))
    assert e.field == "scenario.duration_s" and "whole number" in str(e)


def test_toml_syntax_error_gives_line() -> None:
    text = scenario_text() + "\n[site\nhome_alt_m = 1\n"
    e = _err(text)
    assert e.line == _line_of(text, "[site") and "not valid TOML" in str(e)


def test_unknown_scenario_name() -> None:
    with pytest.raises(ScenarioError, match="not a file and not a built-in"):
        load_scenario("no-such-scenario")


def test_overrides() -> None:
    sc = load_scenario("paper").with_overrides(duration_s=2.0, seed=9)
    assert sc.n_ticks == 500 and sc.seed == 9 and len(sc.faults) == 2
    with pytest.raises(ScenarioError):
        sc.with_overrides(duration_s=0.001)


def test_invalid_scenario_is_not_half_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import plant_sim.link as linkmod

    def no_socket(*_a: object, **_k: object) -> None:
        raise AssertionError("a socket was opened for an invalid scenario")

    monkeypatch.setattr(linkmod.MavlinkLink, "__init__", no_socket)
    bad = tmp_path / "bad.toml"
    bad.write_text(scenario_text(extra='[[fault]]\nsensor = "lidar"\nkind = "bias"\nstart_s = 0.1\n'
                                       'magnitude = 1\n'))
    logs = tmp_path / "logs"
    assert cli.main(["--scenario", str(bad), "--log-dir", str(logs), "--mavlink", "udpin:127.0.0.1:9"]) == 2
    assert not logs.exists()
    key = tmp_path / "empty.key"
    key.write_text("")
    assert cli.main(["--scenario", "paper", "--signing-key", str(key), "--log-dir", str(logs)]) == 2
    assert not logs.exists()
    assert cli.main(["--scenario", "paper", "--mavlink", "ttyS0", "--log-dir", str(logs)]) == 2
    assert cli.main(["--scenario", "paper", "--gcs", "udpout:nohost", "--log-dir", str(logs)]) == 2
    assert not logs.exists()
    assert cli.main(["--scenario", "paper", "--check"]) == 0


def test_cli_lists(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--list-scenarios"]) == 0
    out = capsys.readouterr().out
    assert "paper-fault-free" in out and "realistic" in out
    assert cli.main(["--list-fault-targets"]) == 0
    out = capsys.readouterr().out
    for t in ("z_baro", "psi_mag", "accel_x", "highres_imu", "intermittent"):
        assert t in out


def test_readme_in_process_example_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    readme = (Path(__file__).resolve().parent.parent / "plant_sim" / "README.md").read_text()
    block = readme.split("## In-process API", 1)[1].split("```python", 1)[1].split("```", 1)[0]
    monkeypatch.chdir(tmp_path)          # the example writes runs/mc-4
    exec(compile(block, "plant_sim/README.md", "exec"), {})
    rows = (tmp_path / "runs" / "mc-4" / "truth.csv").read_text().splitlines()
    assert len(rows) == 1 + 2500
