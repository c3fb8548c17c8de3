"""Zenoh key expressions and JSON payload schema of the companion (the one module owning them).

Every payload the companion publishes is one JSON object (UTF-8, encoding
``application/json``) carrying ``schema`` (its kind, e.g. ``"quadfdi.diagnosis"``) and
``version`` (an integer, :data:`VERSION`).  A reader rejects a payload whose version it does
not know; a new field is a compatible change (same version), a renamed, removed or re-typed
field is a new version.  Key expressions::

    quadfdi/<vehicle>/diagnosis   on every change of state/sensor/source + 1 Hz keep-alive
    quadfdi/<vehicle>/residuals   decimated residual stream (default 10 Hz)
    quadfdi/<vehicle>/status      link state, rejected-input counters, loop timing (1 Hz)
    quadfdi/<vehicle>/setpoint    input: reference {x_m, y_m, z_m, psi_rad} (ENU, rad)

Times: ``t_sim_s`` is the plant's simulation time of the measurement set (s), ``t_wall_unix_s``
the companion's wall clock (s since the Unix epoch).  Positions ENU (m), yaw ENU (rad,
counter-clockwise from east).  Residual values are the bank's normalised residual norms
(dimensionless, the decision compares them with ``thresholds``).

The field-by-field description, with an example of each payload, is in
``companion/README.md``; :func:`validate` is the executable form of it (used by the tests and
by ``tools.listen``).
"""

from __future__ import annotations

import json
import math
import re
from typing import Any, Final, Mapping

PREFIX: Final[str] = "quadfdi"
VERSION: Final[int] = 1

TOPICS: Final[tuple[str, ...]] = ("diagnosis", "residuals", "status", "setpoint")
SCHEMAS: Final[dict[str, str]] = {t: f"{PREFIX}.{t}" for t in TOPICS}

#: Diagnosis states, in the order of precedence the companion applies (first wins):
#: no data at all, then a loss of control (latched: the vehicle's own estimate tilted
#: beyond the bound or diverged), then a sensor without valid data, then the decision's
#: own verdict.  ``isolated`` names a failure unit or, as ``"a|b"``, a group of units the
#: design's isolability analysis cannot tell apart (``candidates`` lists them).
STATES: Final[tuple[str, ...]] = (
    "link-lost", "loss-of-control", "sensor-invalid", "ambiguous", "isolated", "detected",
    "nominal",
)
#: Link states carried by the status payload.
LINK_STATES: Final[tuple[str, ...]] = ("waiting", "up", "lost")

DEFAULT_VEHICLE: Final[str] = "quad1"

# A vehicle id is one key-expression chunk: no '/', no wildcards, no '$', '?', '#'.
_VEHICLE_RE = re.compile(r"^[A-Za-z0-9_\-.]{1,64}$")


class SchemaError(ValueError):
    """A payload (or a key expression part) does not match the documented schema."""


# --------------------------------------------------------------------------- key expressions
def check_vehicle(vehicle: str) -> str:
    """Return ``vehicle`` if it is a valid id (1-64 of ``A-Za-z0-9_-.``), else raise."""
    if not isinstance(vehicle, str) or not _VEHICLE_RE.match(vehicle):
        raise SchemaError(f"vehicle id {vehicle!r} is not valid: use 1-64 characters of "
                          f"A-Z a-z 0-9 _ - . (it becomes one key-expression chunk)")
    return vehicle


def key_expr(vehicle: str, topic: str) -> str:
    """``quadfdi/<vehicle>/<topic>`` for a topic of :data:`TOPICS`; ``vehicle='*'`` for all."""
    if topic not in TOPICS:
        raise SchemaError(f"unknown topic {topic!r}; topics are {TOPICS}")
    if vehicle != "*":
        check_vehicle(vehicle)
    return f"{PREFIX}/{vehicle}/{topic}"


def topic_of(key: str) -> tuple[str, str]:
    """(vehicle, topic) of a concrete key expression ``quadfdi/<vehicle>/<topic>``."""
    parts = str(key).split("/")
    if len(parts) != 3 or parts[0] != PREFIX or parts[2] not in TOPICS:
        raise SchemaError(f"{key!r} is not a quadfdi key expression")
    return parts[1], parts[2]


# --------------------------------------------------------------------------- encode / decode
def _clean(v: Any) -> Any:
    """JSON-ready copy: non-finite floats -> None (JSON has no NaN), numpy scalars -> float."""
    if isinstance(v, bool) or v is None or isinstance(v, (str, int)):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, Mapping):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if hasattr(v, "item"):  # numpy scalar
        return _clean(v.item())
    if hasattr(v, "tolist"):  # numpy array
        return _clean(v.tolist())
    raise SchemaError(f"value {v!r} of type {type(v).__name__} is not JSON-encodable")


def encode(payload: Mapping[str, Any]) -> bytes:
    """Compact UTF-8 JSON of ``payload`` (non-finite numbers become ``null``)."""
    return json.dumps(_clean(payload), separators=(",", ":"), allow_nan=False).encode()


def decode(data: bytes | bytearray | str, check: bool = True) -> dict[str, Any]:
    """Parse a payload; with ``check`` also :func:`validate` it (raises :class:`SchemaError`)."""
    try:
        obj = json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise SchemaError(f"payload is not valid JSON: {exc}") from exc
    if not isinstance(obj, dict):
        raise SchemaError("payload is not a JSON object")
    if check:
        validate(obj)
    return obj


# --------------------------------------------------------------------------- builders
def _header(topic: str, vehicle: str, t_sim_s: float | None, t_wall_unix_s: float) -> dict:
    return {"schema": SCHEMAS[topic], "version": VERSION, "vehicle": vehicle,
            "t_sim_s": t_sim_s, "t_wall_unix_s": t_wall_unix_s}


def diagnosis_payload(*, vehicle: str, seq: int, t_sim_s: float | None, t_wall_unix_s: float,
                      state: str, sensor: str | None, onset_t_s: float | None,
                      signature: Mapping[str, bool], residuals: Mapping[str, float],
                      thresholds: Mapping[str, float], ftc_enabled: bool,
                      ftc_source: str, invalid_sensors: list[str] | tuple[str, ...] = (),
                      candidates: list[str] | tuple[str, ...] = (),
                      reason: str = "change") -> dict[str, Any]:
    """The ``quadfdi.diagnosis`` payload (see the module docstring and the README)."""
    d = _header("diagnosis", vehicle, t_sim_s, t_wall_unix_s)
    d.update(seq=int(seq), reason=reason, state=state, sensor=sensor, onset_t_s=onset_t_s,
             signature=dict(signature), residuals=dict(residuals),
             thresholds=dict(thresholds), invalid_sensors=list(invalid_sensors),
             candidates=list(candidates), ftc={"enabled": bool(ftc_enabled), "source": ftc_source})
    return d


def residuals_payload(*, vehicle: str, seq: int, t_sim_s: float, t_wall_unix_s: float,
                      state: str, residuals: Mapping[str, float],
                      statistics: Mapping[str, float], thresholds: Mapping[str, float],
                      ftc_source: str) -> dict[str, Any]:
    """The ``quadfdi.residuals`` payload (one decimated sample of the residual stream)."""
    d = _header("residuals", vehicle, t_sim_s, t_wall_unix_s)
    d.update(seq=int(seq), state=state, residuals=dict(residuals),
             statistics=dict(statistics), thresholds=dict(thresholds), ftc_source=ftc_source)
    return d


def status_payload(*, vehicle: str, seq: int, t_sim_s: float | None, t_wall_unix_s: float,
                   link: Mapping[str, Any], rejected: Mapping[str, int],
                   loop: Mapping[str, Any], zenoh: Mapping[str, Any],
                   lockstep: bool, ftc_enabled: bool) -> dict[str, Any]:
    """The ``quadfdi.status`` payload (1 Hz)."""
    d = _header("status", vehicle, t_sim_s, t_wall_unix_s)
    d.update(seq=int(seq), link=dict(link), rejected=dict(rejected), loop=dict(loop),
             zenoh=dict(zenoh), lockstep=bool(lockstep), ftc_enabled=bool(ftc_enabled))
    return d


def setpoint_payload(*, x_m: float, y_m: float, z_m: float, psi_rad: float,
                     vehicle: str = DEFAULT_VEHICLE,
                     t_wall_unix_s: float | None = None) -> dict[str, Any]:
    """A ``quadfdi.setpoint`` payload (what a tool publishes to move the vehicle)."""
    return {"schema": SCHEMAS["setpoint"], "version": VERSION, "vehicle": vehicle,
            "t_sim_s": None, "t_wall_unix_s": t_wall_unix_s,
            "x_m": float(x_m), "y_m": float(y_m), "z_m": float(z_m), "psi_rad": float(psi_rad)}


# --------------------------------------------------------------------------- validation
def _num(v: Any, nullable: bool = False) -> bool:
    if v is None:
        return nullable
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _require(cond: bool, what: str, errors: list[str]) -> None:
    if not cond:
        errors.append(what)


def _check_num_map(p: Mapping, key: str, errors: list[str]) -> None:
    m = p.get(key)
    if not isinstance(m, dict):
        errors.append(f"'{key}' must be an object of name -> number")
        return
    for k, v in m.items():
        _require(_num(v, nullable=True), f"'{key}.{k}' must be a number or null", errors)


def errors(payload: Any) -> list[str]:
    """Every way ``payload`` deviates from the schema (empty list: valid)."""
    errs: list[str] = []
    if not isinstance(payload, dict):
        return ["payload is not a JSON object"]
    schema = payload.get("schema")
    topic = next((t for t, s in SCHEMAS.items() if s == schema), None)
    if topic is None:
        return [f"unknown schema {schema!r}; known: {sorted(SCHEMAS.values())}"]
    if payload.get("version") != VERSION:
        return [f"{schema} version {payload.get('version')!r} not supported (this reader "
                f"knows version {VERSION})"]
    if topic == "setpoint":
        for k in ("x_m", "y_m", "z_m", "psi_rad"):
            v = payload.get(k)
            _require(_num(v) and math.isfinite(float(v)), f"'{k}' must be a finite number",
                     errs)
        return errs
    _require(isinstance(payload.get("vehicle"), str), "'vehicle' must be a string", errs)
    _require(_num(payload.get("t_sim_s"), nullable=True), "'t_sim_s' must be a number or null",
             errs)
    _require(_num(payload.get("t_wall_unix_s")), "'t_wall_unix_s' must be a number", errs)
    _require(isinstance(payload.get("seq"), int), "'seq' must be an integer", errs)
    if topic == "diagnosis":
        _require(payload.get("state") in STATES, f"'state' must be one of {STATES}", errs)
        _require(payload.get("reason") in ("change", "keepalive"),
                 "'reason' must be 'change' or 'keepalive'", errs)
        _require(payload.get("sensor") is None or isinstance(payload.get("sensor"), str),
                 "'sensor' must be a string or null", errs)
        _require(_num(payload.get("onset_t_s"), nullable=True),
                 "'onset_t_s' must be a number or null", errs)
        sig = payload.get("signature")
        _require(isinstance(sig, dict) and all(isinstance(v, bool) for v in sig.values()),
                 "'signature' must be an object of sensor -> bool", errs)
        _check_num_map(payload, "residuals", errs)
        _check_num_map(payload, "thresholds", errs)
        for k in ("invalid_sensors", "candidates"):
            lst = payload.get(k)
            _require(isinstance(lst, list) and all(isinstance(s, str) for s in lst),
                     f"'{k}' must be a list of strings", errs)
        ftc = payload.get("ftc")
        _require(isinstance(ftc, dict) and isinstance(ftc.get("enabled"), bool)
                 and isinstance(ftc.get("source"), str),
                 "'ftc' must be {enabled: bool, source: str}", errs)
        if payload.get("state") in ("isolated", "sensor-invalid"):
            _require(isinstance(payload.get("sensor"), str),
                     f"state {payload.get('state')!r} needs a 'sensor'", errs)
    elif topic == "residuals":
        _require(payload.get("state") in STATES, f"'state' must be one of {STATES}", errs)
        for k in ("residuals", "statistics", "thresholds"):
            _check_num_map(payload, k, errs)
        _require(isinstance(payload.get("ftc_source"), str), "'ftc_source' must be a string",
                 errs)
    elif topic == "status":
        link = payload.get("link")
        _require(isinstance(link, dict) and link.get("state") in LINK_STATES,
                 f"'link.state' must be one of {LINK_STATES}", errs)
        rej = payload.get("rejected")
        _require(isinstance(rej, dict) and all(isinstance(v, int) for v in rej.values()),
                 "'rejected' must be an object of reason -> integer", errs)
        _require(isinstance(payload.get("loop"), dict), "'loop' must be an object", errs)
        _require(isinstance(payload.get("zenoh"), dict), "'zenoh' must be an object", errs)
        _require(isinstance(payload.get("lockstep"), bool), "'lockstep' must be a bool", errs)
    return errs


def validate(payload: Any) -> dict[str, Any]:
    """Return ``payload`` if it matches the schema, else raise :class:`SchemaError` (all errors)."""
    errs = errors(payload)
    if errs:
        raise SchemaError("; ".join(errs))
    return payload
