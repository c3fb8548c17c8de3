"""Scenario files (TOML): parsing and validation, pure (no sockets, no files written).

The format is in ``notes/INTERFACES.md`` (section "Scenario files") and ``plant_sim/README.md``.
:func:`load_scenario` accepts a built-in name (``paper``, ``paper-fault-free``,
``realistic``; see :func:`builtin_scenarios`) or a path, validates everything and returns a
frozen :class:`Scenario`.  Every problem is reported with file, line and field
(:class:`shared.errors.ScenarioError`); validation never stops at the first problem.

The companion imports this module for ``initial.estimate`` and the ``[[reference]]``
schedule (:meth:`Scenario.reference_at`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import re
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Final

import numpy as np

from design.conventions import DEFAULT_EARTH_FIELD_ENU_G, N_STATE, STATE_NAMES
from design.errors import AirframeError
from design.lpv import DISTURBANCE_KINDS, paper_disturbance_matrix
from design.vehicle import Airframe, airframe_path, load_airframe
from shared.channels import MESSAGES, RAW_NAMES, TARGETS
from shared.errors import Issue, ScenarioError
from shared.fault_spec import (
    COMMON_KEYS,
    FAULT_KINDS,
    FaultSpec,
    is_required,
)

# --------------------------------------------------------------------------- defaults
#: Defaults of the [rates] table (Hz).  mag and baro are sub-rates of highres_imu.
DEFAULT_RATES_HZ: Final[dict[str, int]] = {
    "physics": 1000, "control": 250, "highres_imu": 250, "local_position_ned": 250,
    "attitude": 250, "heartbeat": 1, "mag": 250, "baro": 250,
}
#: Defaults of the [noise] table (1-sigma, internal units).  Zero: a scenario states its noise.
DEFAULT_NOISE: Final[dict[str, float]] = {
    "position": 0.0,        # m
    "velocity": 0.0,        # m/s
    "attitude": 0.0,        # rad
    "attitude_rates": 0.0,  # rad/s (ATTITUDE.*speed)
    "gyro": 0.0,            # rad/s
    "accel": 0.0,           # m/s^2
    "mag": 0.0,             # gauss
    "baro_pressure": 0.0,   # Pa
    "temperature": 0.0,     # degC
}
#: ``[ground] z_m`` default: a flat ground 10 m below the ENU origin.  The built-in
#: scenarios start hovering at z = 0 (the paper's hover-linearised flight around its
#: origin, z in [0, 2] m), so the origin is a point in the air, not the ground; 10 m
#: below it a failsafe descent lands, and no normal flight ever touches it.
DEFAULT_GROUND_Z_M: Final[float] = -10.0

_TABLES: Final[dict[str, tuple[str, ...]]] = {
    "scenario": ("name", "description", "duration_s", "airframe", "seed"),
    "initial": ("state", "estimate"),
    "reference": ("t_s", "x_m", "y_m", "z_m", "psi_rad", "ramp", "psi_rate_rad_s"),
    "disturbance": ("kind", "amplitude", "rate_hz", "matrix", "correlation_time_s"),
    "rates": tuple(DEFAULT_RATES_HZ),
    "noise": tuple(DEFAULT_NOISE),
    "bias": RAW_NAMES,
    "site": ("home_alt_m", "earth_field_enu_gauss"),
    "ground": ("z_m",),
    "fault": COMMON_KEYS,
}
_ARRAY_TABLES: Final[frozenset[str]] = frozenset({"reference", "fault"})


# --------------------------------------------------------------------------- data
@dataclass(frozen=True)
class ReferencePoint:
    """One ``[[reference]]`` entry, in force from ``t_s`` to the next entry; ENU, SI.

    Held (piecewise constant) by default; ``ramp``: linear from these values to the next
    entry's; ``psi_rate_rad_s`` (non-zero): psi grows at that rate from ``psi_rad``
    (unwrapped).  Evaluation: :func:`shared.reference.reference_at`.
    """

    t_s: float
    x_m: float
    y_m: float
    z_m: float
    psi_rad: float
    psi_rate_rad_s: float = 0.0
    ramp: bool = False

    def as_array(self) -> np.ndarray:
        """(x, y, z, psi) at ``t_s``, shape (4,), :data:`design.conventions.TRACKED_STATES`."""
        return np.array([self.x_m, self.y_m, self.z_m, self.psi_rad])

    def as_row(self) -> tuple[float, ...]:
        """The entry as a :func:`shared.reference.reference_table` row (7 numbers)."""
        return (self.t_s, self.x_m, self.y_m, self.z_m, self.psi_rad, self.psi_rate_rad_s,
                1.0 if self.ramp else 0.0)


@dataclass(frozen=True)
class DisturbanceSpec:
    """d(t) entering ``x' = f(x, u) + R d``.

    kind : none | uniform (d in [-amplitude, amplitude]) | gaussian (sigma = amplitude).
    rate_hz : a new sample every ``1/rate_hz`` s (held in between); divides the physics rate.
    matrix : R as a tuple of columns, each of 12 numbers (state units per unit of d).
    correlation_time_s : gaussian only; 0 = independent samples, > 0 = first-order
        Gauss-Markov (wind-like) with that time constant, stationary sigma = amplitude.
    """

    kind: str = "none"
    amplitude: float = 0.0
    rate_hz: int = 1000
    matrix: tuple[tuple[float, ...], ...] = (tuple(paper_disturbance_matrix()[:, 0]),)
    matrix_name: str = "paper"
    correlation_time_s: float = 0.0

    @property
    def R(self) -> np.ndarray:
        """R, shape (12, nd)."""
        return np.array(self.matrix, dtype=float).T

    @property
    def n_d(self) -> int:
        return len(self.matrix)


@dataclass(frozen=True)
class Rates:
    """Rates (Hz) of physics, control ticks, messages and the HIGHRES_IMU sub-sensors."""

    physics: int = 1000
    control: int = 250
    highres_imu: int = 250
    local_position_ned: int = 250
    attitude: int = 250
    heartbeat: int = 1
    mag: int = 250
    baro: int = 250

    @property
    def tick_us(self) -> int:
        return 1_000_000 // self.control

    @property
    def physics_steps_per_tick(self) -> int:
        return self.physics // self.control

    def period_ticks(self, key: str) -> int:
        """Ticks between two refreshes of ``key`` (a message, ``mag``, ``baro``, ``heartbeat``)."""
        return self.control // int(getattr(self, key))


@dataclass(frozen=True)
class Scenario:
    """A validated scenario (all times s, SI units, ENU/FLU).  See the module docstring."""

    name: str
    description: str
    duration_s: float
    airframe_name: str
    airframe: Airframe
    seed: int
    initial_state: tuple[float, ...]
    initial_estimate: tuple[float, ...]
    reference: tuple[ReferencePoint, ...]
    disturbance: DisturbanceSpec
    rates: Rates
    noise: dict[str, float]
    bias: dict[str, float]
    faults: tuple[FaultSpec, ...]
    home_alt_m: float
    earth_field_enu_gauss: tuple[float, float, float]
    source: str
    digest: str
    ground_z_m: float = DEFAULT_GROUND_Z_M   # [ground] z_m: flat ground height, ENU z (m)

    @property
    def n_ticks(self) -> int:
        """Number of control ticks (sensor sets) in the run."""
        return round(self.duration_s * self.rates.control)

    @property
    def duration_us(self) -> int:
        return self.n_ticks * self.rates.tick_us

    def x0(self) -> np.ndarray:
        """True initial state, shape (12,)."""
        return np.array(self.initial_state, dtype=float)

    def xhat0(self) -> np.ndarray:
        """Companion's initial estimate, shape (12,)."""
        return np.array(self.initial_estimate, dtype=float)

    def reference_table(self) -> np.ndarray:
        """The ``[[reference]]`` entries packed for :func:`shared.reference.reference_at`."""
        from shared.reference import reference_table   # numba: only where w(t) is evaluated
        return reference_table([p.as_row() for p in self.reference])

    def reference_at(self, t_s: float | np.ndarray) -> np.ndarray:
        """Reference (x, y, z, psi) at ``t_s`` (s): (4,), or (N, 4) for an array of times.

        The compiled :func:`shared.reference.reference_at` (held, ramped or yaw-rate
        entries; psi unwrapped).
        """
        from shared.reference import reference_values
        return reference_values(self.reference_table(), t_s)

    def with_overrides(self, duration_s: float | None = None,
                       seed: int | None = None) -> Scenario:
        """A copy with another duration and/or seed (CLI ``--duration-s``, ``--seed``).

        A shorter duration keeps the faults; those starting after the end simply never act.
        Raises :class:`ScenarioError` if the new duration is not a whole number of ticks.
        """
        changes: dict[str, Any] = {}
        if duration_s is not None:
            ticks = duration_s * self.rates.control
            if not (math.isfinite(duration_s) and duration_s > 0 and abs(ticks - round(ticks)) < 1e-6):
                raise ScenarioError([Issue("--duration-s", None, "duration_s",
                                           f"{duration_s} must be positive and a whole number "
                                           f"of control ticks (1/{self.rates.control} s)")])
            changes["duration_s"] = float(duration_s)
        if seed is not None:
            if seed < 0:
                raise ScenarioError([Issue("--seed", None, "seed", f"{seed} must be >= 0")])
            changes["seed"] = int(seed)
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (run_meta.json ``scenario``)."""
        return {
            "name": self.name, "description": self.description, "duration_s": self.duration_s,
            "airframe": self.airframe_name, "seed": self.seed,
            "initial_state": list(self.initial_state),
            "initial_estimate": list(self.initial_estimate),
            "reference": [dataclasses.asdict(p) for p in self.reference],
            "disturbance": {"kind": self.disturbance.kind, "amplitude": self.disturbance.amplitude,
                            "rate_hz": self.disturbance.rate_hz,
                            "matrix": self.disturbance.matrix_name
                            if self.disturbance.matrix_name == "paper"
                            else [list(c) for c in self.disturbance.matrix],
                            "correlation_time_s": self.disturbance.correlation_time_s},
            "rates": dataclasses.asdict(self.rates), "noise": dict(self.noise),
            "bias": dict(self.bias), "faults": [f.to_dict() for f in self.faults],
            "site": {"home_alt_m": self.home_alt_m,
                     "earth_field_enu_gauss": list(self.earth_field_enu_gauss)},
            "ground": {"z_m": self.ground_z_m},
            "source_digest": self.digest,
        }


# --------------------------------------------------------------------------- locating keys
_HEADER_RE = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_.\-\"' ]+?)\s*\]\]?\s*(#.*)?$")
_KEY_RE = re.compile(r"^\s*(\"[^\"]*\"|'[^']*'|[A-Za-z0-9_\-]+)\s*=")


class _Locator:
    """Line numbers of tables and keys, found by scanning the text (tomllib gives none)."""

    def __init__(self, text: str) -> None:
        self.keys: dict[tuple[str, int | None, str], int] = {}
        self.headers: dict[tuple[str, int | None], int] = {}
        counts: dict[str, int] = {}
        table: tuple[str, int | None] = ("", None)
        for lineno, line in enumerate(text.splitlines(), start=1):
            h = _HEADER_RE.match(line)
            if h:
                name = h.group(2).strip().strip("\"'")
                if h.group(1) == "[[":
                    counts[name] = counts.get(name, 0) + 1
                    table = (name, counts[name])
                else:
                    table = (name, None)
                self.headers.setdefault(table, lineno)
                continue
            k = _KEY_RE.match(line)
            if k:
                self.keys.setdefault((table[0], table[1], k.group(1).strip("\"'")), lineno)

    def line(self, table: str, index: int | None = None, key: str | None = None) -> int | None:
        if key is not None and (table, index, key) in self.keys:
            return self.keys[(table, index, key)]
        return self.headers.get((table, index))


class _Checker:
    """Collects issues with their location while the parsed tables are validated."""

    def __init__(self, file: str, text: str) -> None:
        self.file = file
        self.loc = _Locator(text)
        self.issues: list[Issue] = []

    def error(self, table: str, index: int | None, key: str | None, message: str) -> None:
        field = table if key is None else (f"{table}[{index}].{key}" if index else
                                           (f"{table}.{key}" if table else key))
        if key is None and index:
            field = f"{table}[{index}]"
        self.issues.append(Issue(self.file, self.loc.line(table, index, key), field, message))

    def unknown(self, table: str, index: int | None, data: dict, known: tuple[str, ...]) -> None:
        for key in data:
            if key not in known:
                self.error(table, index, key, f"unknown field; known fields: {', '.join(known)}")

    def get(self, table: str, index: int | None, data: dict, key: str, kind: str,
            default: Any = None, required: bool = False) -> Any:
        """Typed value of ``data[key]`` or ``default``; a wrong type is recorded, gives None."""
        if key not in data:
            if required:
                self.error(table, index, key, "missing (required)")
            return default
        v = data[key]
        ok: bool
        if kind == "float":
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            want = "a finite number"
            v = float(v) if ok else v
        elif kind == "int":
            ok = isinstance(v, int) and not isinstance(v, bool)
            if not ok and isinstance(v, float) and v.is_integer():
                ok, v = True, int(v)
            want = "an integer"
        elif kind == "str":
            ok, want = isinstance(v, str), "a string"
        elif kind == "bool":
            ok, want = isinstance(v, bool), "true or false"
        elif kind == "vec":
            ok = isinstance(v, list) and all(isinstance(c, (int, float)) and not isinstance(c, bool)
                                             and math.isfinite(c) for c in v)
            want = "a list of finite numbers"
            v = [float(c) for c in v] if ok else v
        else:  # pragma: no cover - programming error
            raise ValueError(kind)
        if not ok:
            self.error(table, index, key, f"must be {want}, got {type(v).__name__} {v!r}")
            return None
        return v


# --------------------------------------------------------------------------- loading
def _scenario_folder() -> Path:
    return Path(str(resources.files("shared") / "scenarios"))


def builtin_scenarios() -> dict[str, str]:
    """Built-in scenario names and their descriptions (from each file's [scenario] table)."""
    out: dict[str, str] = {}
    for p in sorted(_scenario_folder().glob("*.toml")):
        try:
            out[p.stem] = str(tomllib.loads(p.read_text()).get("scenario", {}).get("description", ""))
        except (OSError, tomllib.TOMLDecodeError) as exc:  # a broken built-in is a bug; say so
            out[p.stem] = f"(unreadable: {exc})"
    return out


def scenario_path(name_or_path: str | Path) -> Path:
    """Resolve a built-in scenario name or a file path (ScenarioError if neither)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    candidate = _scenario_folder() / f"{name_or_path}.toml"
    if candidate.exists():
        return candidate
    raise ScenarioError([Issue(str(name_or_path), None, None,
                               f"not a file and not a built-in scenario "
                               f"({', '.join(builtin_scenarios())})")])


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario (built-in name or path).  Pure: reads one file only.

    Raises
    ------
    ScenarioError
        With ``file``, ``line``, ``field`` of the first problem and ``issues`` for all.
    """
    path = scenario_path(name_or_path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ScenarioError([Issue(str(path), None, None, f"cannot read: {exc}")]) from exc
    return parse_scenario(text, source=str(path))


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    """Validate scenario TOML ``text``; ``source`` names it in errors and locates airframes."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        raise ScenarioError([Issue(source, int(m.group(1)) if m else None, None,
                                   f"not valid TOML: {exc}")]) from exc
    ck = _Checker(source, text)
    scenario = _validate(raw, ck, source, hashlib.sha256(text.encode()).hexdigest())
    if ck.issues:
        raise ScenarioError(ck.issues)
    assert scenario is not None
    return scenario


def _table(ck: _Checker, raw: dict, name: str) -> dict:
    v = raw.get(name, [] if name in _ARRAY_TABLES else {})
    if name in _ARRAY_TABLES:
        if not isinstance(v, list) or not all(isinstance(t, dict) for t in v):
            ck.error(name, None, None, f"must be an array of tables ([[{name}]])")
            return {}
        return {"_list": v}
    if not isinstance(v, dict):
        ck.error(name, None, None, f"must be a table ([{name}])")
        return {}
    return v


def _validate(raw: dict, ck: _Checker, source: str, digest: str) -> Scenario | None:
    for key in raw:
        if key not in _TABLES:
            ck.error(key, None, None, f"unknown table; known tables: {', '.join(_TABLES)}")
    sc = _table(ck, raw, "scenario")
    ck.unknown("scenario", None, sc, _TABLES["scenario"])
    name = ck.get("scenario", None, sc, "name", "str", required=True) or "?"
    description = ck.get("scenario", None, sc, "description", "str", default="") or ""
    duration = ck.get("scenario", None, sc, "duration_s", "float", required=True)
    if duration is not None and duration <= 0:
        ck.error("scenario", None, "duration_s", f"must be positive, got {duration}")
        duration = None
    seed = ck.get("scenario", None, sc, "seed", "int", default=0)
    if seed is not None and seed < 0:
        ck.error("scenario", None, "seed", f"must be >= 0, got {seed}")
    af_name = ck.get("scenario", None, sc, "airframe", "str", required=True)
    airframe = None
    if af_name is not None:
        try:
            rel = Path(source).parent / af_name
            airframe = load_airframe(rel if af_name.endswith(".toml") and rel.exists()
                                     else airframe_path(af_name))
        except AirframeError as exc:
            ck.error("scenario", None, "airframe", str(exc))

    rates = _validate_rates(ck, _table(ck, raw, "rates"))
    if duration is not None and rates is not None:
        ticks = duration * rates.control
        if abs(ticks - round(ticks)) > 1e-6:
            ck.error("scenario", None, "duration_s",
                     f"{duration} s is not a whole number of control ticks (1/{rates.control} s)")

    ini = _table(ck, raw, "initial")
    ck.unknown("initial", None, ini, _TABLES["initial"])
    x0 = _vec12(ck, "initial", ini, "state", required=True)
    xhat0 = _vec12(ck, "initial", ini, "estimate", required=False)
    if xhat0 is None:
        xhat0 = x0

    reference = _validate_reference(ck, _table(ck, raw, "reference").get("_list", []), duration, x0)
    dist = _validate_disturbance(ck, _table(ck, raw, "disturbance"), rates)

    noise_t = _table(ck, raw, "noise")
    ck.unknown("noise", None, noise_t, _TABLES["noise"])
    noise = dict(DEFAULT_NOISE)
    for key in DEFAULT_NOISE:
        v = ck.get("noise", None, noise_t, key, "float", default=DEFAULT_NOISE[key])
        if v is not None and v < 0:
            ck.error("noise", None, key, f"must be >= 0, got {v}")
        elif v is not None:
            noise[key] = v

    bias_t = _table(ck, raw, "bias")
    ck.unknown("bias", None, bias_t, _TABLES["bias"])
    bias = {}
    for key in bias_t:
        if key in RAW_NAMES:
            v = ck.get("bias", None, bias_t, key, "float")
            if v is not None:
                bias[key] = v

    site = _table(ck, raw, "site")
    ck.unknown("site", None, site, _TABLES["site"])
    home_alt = ck.get("site", None, site, "home_alt_m", "float", default=0.0)
    if home_alt is not None and not -500.0 <= home_alt <= 10_000.0:
        ck.error("site", None, "home_alt_m", f"must be within [-500, 10000] m, got {home_alt}")
    field = ck.get("site", None, site, "earth_field_enu_gauss", "vec",
                   default=list(DEFAULT_EARTH_FIELD_ENU_G))
    if field is not None and (len(field) != 3 or math.hypot(field[0], field[1]) <= 0.0):
        ck.error("site", None, "earth_field_enu_gauss",
                 "must be 3 numbers (gauss, ENU) with a non-zero horizontal part")
        field = None

    ground = _table(ck, raw, "ground")
    ck.unknown("ground", None, ground, _TABLES["ground"])
    ground_z = ck.get("ground", None, ground, "z_m", "float", default=DEFAULT_GROUND_Z_M)
    if ground_z is not None and x0 is not None and not (math.isfinite(ground_z)
                                                          and ground_z <= x0[2]):
        ck.error("ground", None, "z_m", f"must be finite and at or below the initial z "
                 f"({x0[2]} m), got {ground_z}")

    faults = _validate_faults(ck, _table(ck, raw, "fault").get("_list", []), duration, rates)

    if ck.issues:
        return None
    assert airframe is not None and rates is not None and x0 is not None and dist is not None
    return Scenario(
        name=name, description=description, duration_s=float(duration), airframe_name=af_name,
        airframe=airframe, seed=int(seed), initial_state=tuple(x0),
        initial_estimate=tuple(xhat0), reference=tuple(reference), disturbance=dist,
        rates=rates, noise=noise, bias=bias, faults=tuple(faults), home_alt_m=float(home_alt),
        earth_field_enu_gauss=tuple(field), source=source, digest=digest,
        ground_z_m=float(ground_z))


def _vec12(ck: _Checker, table: str, data: dict, key: str, required: bool) -> list[float] | None:
    v = ck.get(table, None, data, key, "vec", required=required)
    if v is not None and len(v) != N_STATE:
        ck.error(table, None, key, f"must have {N_STATE} entries ({', '.join(STATE_NAMES)}), "
                                   f"got {len(v)}")
        return None
    return v


def _validate_rates(ck: _Checker, data: dict) -> Rates | None:
    ck.unknown("rates", None, data, _TABLES["rates"])
    vals: dict[str, int] = {}
    ok = True
    for key, default in DEFAULT_RATES_HZ.items():
        v = ck.get("rates", None, data, key, "int", default=default)
        if v is None:
            ok = False
        elif v <= 0:
            ck.error("rates", None, key, f"must be a positive integer (Hz), got {v}")
            ok = False
        else:
            vals[key] = v
    if not ok:
        return None

    def divides(sub: str, of: str) -> bool:
        if vals[of] % vals[sub]:
            ck.error("rates", None, sub, f"{vals[sub]} Hz must divide the {of} rate "
                                         f"({vals[of]} Hz)")
            return False
        return True

    ok = divides("control", "physics")
    for k in ("highres_imu", "local_position_ned", "attitude", "heartbeat"):
        ok = divides(k, "control") and ok
    for k in ("mag", "baro"):
        ok = divides(k, "highres_imu") and ok
    for k in ("physics", "control"):
        if 1_000_000 % vals[k]:
            ck.error("rates", None, k, f"{vals[k]} Hz must divide 1 MHz (whole microseconds "
                                       f"per step)")
            ok = False
    return Rates(**vals) if ok else None


#: Largest |psi_rate_rad_s| of a reference entry (rad/s): a 2 rad/s yaw rate is beyond what a
#: position-hold tracker follows; a larger number is a unit slip (deg/s), said so.
MAX_PSI_RATE_RAD_S: Final[float] = 2.0


def _validate_reference(ck: _Checker, items: list[dict], duration: float | None,
                        x0: list[float] | None) -> list[ReferencePoint]:
    out: list[ReferencePoint] = []
    for k, item in enumerate(items, start=1):
        ck.unknown("reference", k, item, _TABLES["reference"])
        vals = [ck.get("reference", k, item, key, "float", required=True)
                for key in _TABLES["reference"][:5]]
        ramp = ck.get("reference", k, item, "ramp", "bool", default=False)
        rate = ck.get("reference", k, item, "psi_rate_rad_s", "float", default=0.0)
        if rate is not None and abs(rate) > MAX_PSI_RATE_RAD_S:
            ck.error("reference", k, "psi_rate_rad_s",
                     f"{rate} rad/s exceeds {MAX_PSI_RATE_RAD_S} rad/s in magnitude "
                     f"(radians per second, not degrees)")
            rate = None
        if ramp and k == len(items):
            ck.error("reference", k, "ramp", "the last entry cannot ramp: a ramp goes "
                                             "linearly to the next entry's values")
            ramp = None
        if any(v is None for v in vals) or ramp is None or rate is None:
            continue
        p = ReferencePoint(*vals, psi_rate_rad_s=rate, ramp=ramp)
        if p.t_s < 0 or (duration is not None and p.t_s >= duration):
            ck.error("reference", k, "t_s", f"{p.t_s} s lies outside the run [0, {duration}) s")
        if out and p.t_s <= out[-1].t_s:
            ck.error("reference", k, "t_s", f"{p.t_s} s must be after the previous step "
                                            f"({out[-1].t_s} s)")
        out.append(p)
    if not out:
        if x0 is not None:  # hold the initial position and heading
            out.append(ReferencePoint(0.0, x0[0], x0[1], x0[2], x0[3]))
    elif out[0].t_s != 0.0:
        ck.error("reference", 1, "t_s", f"the first step must be at 0 s, got {out[0].t_s}")
    return out


def _validate_disturbance(ck: _Checker, data: dict, rates: Rates | None) -> DisturbanceSpec | None:
    ck.unknown("disturbance", None, data, _TABLES["disturbance"])
    kind = ck.get("disturbance", None, data, "kind", "str", default="none")
    if kind is not None and kind not in DISTURBANCE_KINDS:
        ck.error("disturbance", None, "kind", f"unknown kind {kind!r}; one of {DISTURBANCE_KINDS}")
    amp = ck.get("disturbance", None, data, "amplitude", "float", default=0.0)
    if amp is not None and amp < 0:
        ck.error("disturbance", None, "amplitude", f"must be >= 0, got {amp}")
    rate = ck.get("disturbance", None, data, "rate_hz", "int",
                  default=rates.physics if rates else 1000)
    if rate is not None and (rate <= 0 or (rates is not None and rates.physics % rate)):
        ck.error("disturbance", None, "rate_hz",
                 f"{rate} Hz must be positive and divide the physics rate "
                 f"({rates.physics if rates else '?'} Hz)")
    tc = ck.get("disturbance", None, data, "correlation_time_s", "float", default=0.0)
    if tc is not None and tc < 0:
        ck.error("disturbance", None, "correlation_time_s", f"must be >= 0, got {tc}")
    if tc and kind != "gaussian":
        ck.error("disturbance", None, "correlation_time_s", "only for kind = \"gaussian\"")
    matrix_raw = data.get("matrix", "paper")
    matrix: tuple[tuple[float, ...], ...] | None = None
    matrix_name = "custom"
    if matrix_raw == "paper":
        matrix, matrix_name = DisturbanceSpec().matrix, "paper"
    elif isinstance(matrix_raw, list) and matrix_raw and all(isinstance(c, list) for c in matrix_raw):
        cols = matrix_raw
        matrix = tuple(tuple(float(x) for x in c) for c in cols
                       if len(c) == N_STATE and all(isinstance(x, (int, float))
                                                    and not isinstance(x, bool) for x in c))
        if len(matrix) != len(cols):
            matrix = None
    elif isinstance(matrix_raw, list) and len(matrix_raw) == N_STATE and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in matrix_raw):
        matrix = (tuple(float(x) for x in matrix_raw),)
    if matrix is None:
        ck.error("disturbance", None, "matrix", "must be \"paper\" (R = e1), a list of 12 numbers "
                                                "(one column) or a list of such lists (columns)")
    if None in (kind, amp, rate, tc, matrix) or ck.issues:
        return None
    return DisturbanceSpec(kind=kind, amplitude=amp, rate_hz=rate, matrix=matrix,
                           matrix_name=matrix_name, correlation_time_s=tc)


def _validate_faults(ck: _Checker, items: list[dict], duration: float | None,
                     rates: Rates | None) -> list[FaultSpec]:
    out: list[FaultSpec] = []
    for k, item in enumerate(items, start=1):
        n_before = len(ck.issues)
        sensor = ck.get("fault", k, item, "sensor", "str", required=True)
        kind = ck.get("fault", k, item, "kind", "str", required=True)
        start = ck.get("fault", k, item, "start_s", "float", required=True)
        end = ck.get("fault", k, item, "end_s", "float", default=None)
        label = ck.get("fault", k, item, "label", "str", default="")
        if sensor is not None and sensor not in TARGETS:
            ck.error("fault", k, "sensor", f"no such sensor {sensor!r}; fault targets: "
                                           f"{', '.join(TARGETS)} (python -m plant_sim "
                                           f"--list-fault-targets)")
        if kind is not None and kind not in FAULT_KINDS:
            ck.error("fault", k, "kind", f"unknown kind {kind!r}; one of {', '.join(FAULT_KINDS)}")
            kind = None
        known = COMMON_KEYS + (tuple(FAULT_KINDS[kind]) if kind else ())
        if kind:
            ck.unknown("fault", k, item, known)
        if start is not None and (start < 0 or (duration is not None and start >= duration)):
            ck.error("fault", k, "start_s", f"{start} s lies outside the run [0, {duration}) s")
        if end is not None:
            if start is not None and end <= start:
                ck.error("fault", k, "end_s", f"{end} s must be after start_s ({start} s)")
            elif duration is not None and end > duration + 1e-9:
                ck.error("fault", k, "end_s", f"{end} s lies after the end of the run "
                                              f"({duration} s); omit end_s for 'to the end'")
        params: dict[str, Any] = {}
        if kind:
            for pname, default in FAULT_KINDS[kind].items():
                v = ck.get("fault", k, item, pname, "float", required=is_required(default),
                           default=None if is_required(default) else default)
                params[pname] = v
            _check_fault_params(ck, k, kind, params, sensor, rates)
        if len(ck.issues) == n_before:
            out.append(FaultSpec(k, sensor, kind, start, end, params, label or ""))
    return out


def _check_fault_params(ck: _Checker, k: int, kind: str, p: dict[str, Any], sensor: str | None,
                        rates: Rates | None) -> None:
    def bad(name: str, why: str) -> None:
        ck.error("fault", k, name, f"{p[name]} {why}")

    def present(*names: str) -> bool:
        return all(p.get(n) is not None for n in names)

    if kind == "noise" and present("sigma") and p["sigma"] < 0:
        bad("sigma", "must be >= 0")
    if kind in ("spikes", "loss") and present("probability") and not 0 <= p["probability"] <= 1:
        bad("probability", "must be within [0, 1]")
    if kind == "sinusoid" and present("frequency_hz") and p["frequency_hz"] < 0:
        bad("frequency_hz", "must be >= 0")
    if kind == "garbage" and present("low", "high") and p["low"] >= p["high"]:
        bad("low", "must be below high")
    if kind == "intermittent":
        if present("period_s") and p["period_s"] <= 0:
            bad("period_s", "must be positive")
        if present("duty") and not 0 < p["duty"] < 1:
            bad("duty", "must be within (0, 1) (fraction of each period dropped)")
    if rates is None or sensor not in TARGETS:
        return
    nominal = nominal_rate_hz(sensor, rates)
    if kind == "slow" and present("rate_hz"):
        r = p["rate_hz"]
        if not 0 < r < nominal:
            bad("rate_hz", f"must be positive and below the target's nominal rate "
                           f"({nominal} Hz)")
    if kind == "delayed" and present("delay_s"):
        n = p["delay_s"] * rates.control
        if not (p["delay_s"] > 0 and abs(n - round(n)) < 1e-6):
            bad("delay_s", f"must be positive and a whole number of ticks (1/{rates.control} s)")


def nominal_rate_hz(sensor: str, rates: Rates) -> int:
    """Nominal refresh rate (Hz) of fault target ``sensor`` (a :data:`TARGETS` name).

    A message target: its message's rate; otherwise the slowest rate among the target's
    raw channels (a channel's rate divides its message's, so that is when it is fresh).
    """
    from shared.channels import RAW_CHANNELS
    target = TARGETS[sensor]
    if target.message is not None:
        return int(getattr(rates, target.message))
    return min(int(getattr(rates, RAW_CHANNELS[i].rate_key)) for i in target.channels)


__all__ = [
    "DEFAULT_NOISE",
    "DEFAULT_RATES_HZ",
    "MESSAGES",
    "DisturbanceSpec",
    "Rates",
    "ReferencePoint",
    "Scenario",
    "builtin_scenarios",
    "load_scenario",
    "measurement_rates_hz",
    "nominal_rate_hz",
    "parse_scenario",
    "scenario_path",
]


def measurement_noise_std(sc: Scenario) -> dict[str, float]:
    """1-sigma noise of each :data:`design.measurements.CHANNEL_NAMES` channel (its units).

    What the design should assume for the scenario's sensors: position, velocity, attitude
    and gyro noise directly; the barometric altitude from the pressure noise through the
    slope of the standard atmosphere at the home altitude; the magnetometer heading from the
    field noise over the horizontal earth field.  Zero noise is floored at a tenth of the
    design's default (a residual weight needs a positive scale).
    """
    from design.conventions import pressure_from_altitude
    from design.measurements import CHANNELS

    n = sc.noise
    dp_dz = (pressure_from_altitude(sc.home_alt_m + 0.5)
             - pressure_from_altitude(sc.home_alt_m - 0.5))          # Pa per m (negative)
    b_h = math.hypot(sc.earth_field_enu_gauss[0], sc.earth_field_enu_gauss[1])
    by_sensor = {
        "x": n["position"], "y": n["position"], "z": n["position"],
        "psi": n["attitude"], "attitude": n["attitude"], "velocity": n["velocity"],
        "gyro": n["gyro"], "baro": n["baro_pressure"] / abs(dp_dz),
        "mag": n["mag"] / b_h if b_h > 0 else math.pi,
    }
    return {c.name: max(float(by_sensor[c.sensor]), 0.1 * c.noise_std) for c in CHANNELS}


def measurement_rates_hz(sc: Scenario) -> dict[str, float]:
    """Refresh rate (Hz) of each :data:`design.measurements.CHANNEL_NAMES` channel in the
    stream the companion receives: the rate of the channel's fault target (same name,
    :func:`nominal_rate_hz`: its message's, or the slowest of the raw channels behind it;
    ``z_baro`` the barometer's ``[rates] baro``, ``psi_mag`` the magnetometer's ``mag``),
    at most the control rate (one measurement set per tick).  What the design records
    (``--channel-rates``) for the companion's threshold calibration, which delivers each
    channel at its rate and holds it in between, as the assembly does.
    """
    from design.measurements import CHANNELS

    return {c.name: float(min(nominal_rate_hz(c.name, sc.rates), sc.rates.control))
            for c in CHANNELS}
