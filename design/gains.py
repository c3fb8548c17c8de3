"""The gains file: what the design hands to the companion (JSON, read with ``json`` + numpy).

Schema ``quadfdi.gains`` version 1.  Every matrix is a nested JSON list (row-major); stacks of
vertex matrices have the vertex as first index.  Top-level keys:

=====================  =====================================================================
``schema``, ``version``  ``"quadfdi.gains"``, 1
``created_utc``          ISO time of the design run
``airframe``             every airframe parameter (SI), plus ``sha256`` of them
``model_sha256``         hash of the LPV vertex matrices the gains were designed on
``state_names``          the state order (``design.conventions.STATE_NAMES``)
``input_names``          the input order; ``trim_input`` u0 (N, N, N, N m)
``sample_time_s``        the companion's update period (the discrete matrices use it)
``scheduling``           ``{"variable": "psi", "vertices_rad", "sigma_rad"}`` (eq. 35, wrapped)
``lpv``                  ``{"A", "B", "R"}`` vertex stacks (deviation model about u0)
``channels``             list of ``{"name", "state", "sensor", "source", "noise_std",
                         "rate_hz"}``: ``rate_hz`` the rate (Hz) the stream refreshes the
                         channel at (optional; absent: every set); the companion's
                         calibration delivers each channel at it, held in between
``monitored_sensors``    the GOS bank's sensors, in order (residual k <-> sensor k)
``observers``            list of observer records (below); the first is ``nominal``
``tracker``              tracker record (below)
``certified``            true when every certificate passed
``solve_seconds``        per LMI and ``total``
``disturbance``          the disturbance the design is for (optional): ``{"kind", "amplitude",
                         "rate_hz", "correlation_time_s"}`` of d entering through ``lpv.R``
                         (the scenario format's ``[disturbance]``); the companion calibrates
                         its thresholds with it
``isolability``          the design's structural isolability analysis (optional;
                         :func:`design.isolability.analyse`): units, which can have an
                         observer, signatures, pairwise verdicts, the pattern -> units table
``integrity``            hashes written by :func:`save` (below); not part of the content
=====================  =====================================================================

Integrity record (``integrity``): ``scheme`` (``"quadfdi.gains.sha256/1"``), ``fields`` (one
16-hex-digit digest per field, in file order: top-level keys, ``lpv.A``..,
``scheduling.*``, ``tracker.K``.., ``observers[<name>].Gamma_y``..) and ``sha256`` (over
the ``fields`` table).  A field's digest is the SHA-256 of its canonical bytes
(:func:`field_digests`): every number and numeric array as little-endian float64 with its
shape (-0.0 as 0.0, one NaN), strings as UTF-8, dictionaries by sorted key -- so it does not depend on how the
JSON writes a float (``1`` or ``1.0``), only on the values.  The companion recomputes it at
load (:mod:`design.gains_check`) and refuses a file whose content no longer matches, naming
the first field that differs.  A checksum, not a signature: whoever edits a file can
recompute the table.

Observer record: ``name``, ``excluded_sensor`` (null for nominal), ``channels`` (names, the
order of its y), ``dead_reckoned_states`` (states propagated open loop), ``gamma``,
``alpha``, ``radius``, ``T2`` (12 x p), ``W`` (p x p), continuous ``N``, ``G``, ``L``, ``K``
(vertex stacks), discrete ``Phi``, ``Gamma_u``, ``Gamma_y`` (vertex stacks, ZOH at
``sample_time_s``), ``P`` (Lyapunov matrix on ``lyapunov_states``), ``noise_input_weight``
(the H-infinity LMI's noise input is this times the channels' ``noise_std``), ``certificate``
(the certificate's figures, among them ``min_margin``, the smallest relative strictness of
the observer's LMIs, and ``gamma_min``, ``gamma_slack`` of the margin stage).

The discrete observer update, with ``mu`` the scheduling weights of the estimated yaw,
``du = u - u0`` and ``y`` the observer's channels::

    z[k+1]  = sum_i mu_i (Phi_i z[k] + Gamma_u_i du[k] + Gamma_y_i y[k])
    xhat[k] = z[k] + T2 y[k]
    r[k]    = W (y[k] - C xhat[k])

Tracker record: ``formulation`` (``"heading-frame"`` or ``"paper-lpv"``), ``tracked_states``,
``vertices_rad``, ``sigma_rad``, ``K`` (vertex stack, 4 x 16, acting on
``[x; xi]`` with ``xi' = w - C_t x``), ``gamma``, ``alpha``, ``radius``, ``input_weight``,
``X``, ``scaling`` (the design coordinates ``x~ = scaling x_c`` in which the LMIs were
solved and are certified; a congruence, so it changes no eigenvalue sign), ``certificate``
(as for an observer).
``heading-frame``: one gain ``K[0]`` on the state rotated into the yaw-aligned frame
(see :func:`heading_transform`); ``paper-lpv``: ``u = u0 - sum_i mu_i K_i x_c``.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from design.conventions import IU, IV, IX, IY, N_STATE, STATE_INDEX, TRACKED_STATES
from design.errors import GainsFileError

SCHEMA = "quadfdi.gains"
VERSION = 1

_OBS_ARRAYS = ("T2", "W", "N", "G", "L", "K", "Phi", "Gamma_u", "Gamma_y", "P")


@dataclass
class ObserverGains:
    """One observer of the bank (nominal, or the GOS observer that ignores one sensor)."""

    name: str
    excluded_sensor: str | None
    channels: tuple[str, ...]
    dead_reckoned_states: tuple[str, ...]
    lyapunov_states: tuple[str, ...]
    gamma: float
    alpha: float
    radius: float
    T2: np.ndarray
    W: np.ndarray
    N: np.ndarray
    G: np.ndarray
    L: np.ndarray
    K: np.ndarray
    Phi: np.ndarray
    Gamma_u: np.ndarray
    Gamma_y: np.ndarray
    P: np.ndarray
    certificate: dict[str, Any] = field(default_factory=dict)
    #: The H-infinity LMI's noise input is ``noise_input_weight x diag(channel noise_std)``
    #: (0: no noise channel); the certificate re-checks the LMI with it.
    noise_input_weight: float = 0.0


@dataclass
class TrackerGains:
    """The integral-comparator tracker (SPEC section 6)."""

    formulation: str
    tracked_states: tuple[str, ...]
    vertices_rad: np.ndarray
    sigma_rad: float
    K: np.ndarray                # (h, 4, 16)
    gamma: float
    alpha: float
    radius: float                # rad/s, pole disk of the design (0: none)
    input_weight: float          # 1/N, weight of u in the performance output
    X: np.ndarray                # Lyapunov matrix of Corollary 4.1 (16 x 16), SI coordinates
    scaling: np.ndarray          # (16 x 16) design coordinates x~ = scaling x_c
    certificate: dict[str, Any] = field(default_factory=dict)


@dataclass
class Gains:
    """Everything in a gains file, as numpy arrays."""

    created_utc: str
    airframe: dict[str, Any]
    model_sha256: str
    sample_time_s: float
    trim_input: np.ndarray
    vertices_rad: np.ndarray
    sigma_rad: float
    A: np.ndarray
    B: np.ndarray
    R: np.ndarray
    channels: list[dict[str, Any]]
    monitored_sensors: tuple[str, ...]
    observers: list[ObserverGains]
    tracker: TrackerGains
    certified: bool
    solve_seconds: dict[str, float]
    state_names: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    #: the design's isolability analysis (:func:`design.isolability.analyse`); None in a
    #: file written before it (the companion then recomputes it from ``A`` and the bank)
    isolability: dict[str, Any] | None = None
    #: the disturbance process the design is for (schema above); None in a file written
    #: before it (the companion then calibrates with measurement noise only)
    disturbance: dict[str, Any] | None = None

    @property
    def channel_names(self) -> tuple[str, ...]:
        return tuple(c["name"] for c in self.channels)

    def observer(self, name: str) -> ObserverGains:
        for o in self.observers:
            if o.name == name:
                return o
        raise KeyError(f"no observer '{name}' in gains; have {[o.name for o in self.observers]}")


def observer_name(excluded_sensor: str | None) -> str:
    """``nominal`` or ``no_<sensor>``: the one naming rule for observers."""
    return "nominal" if excluded_sensor is None else f"no_{excluded_sensor}"


def heading_transform(psi: float) -> np.ndarray:
    """T(psi) (16x16): rotates (x, y), (u, v) and (xi_x, xi_y) into the yaw-aligned frame.

    For the augmented tracker state ``[x; xi]`` (xi in TRACKED_STATES order).  At hover,
    ``T(psi) A_c(psi) T(psi)^-1 = A_c(0)`` and ``T B_c = B_c``, so one gain designed at
    psi = 0 and applied to ``T(psi) x_c`` is the same closed loop at every heading.
    """
    c, s = math.cos(psi), math.sin(psi)
    rot_t = np.array([[c, s], [-s, c]])  # Rz(psi)^T
    n = N_STATE + len(TRACKED_STATES)
    T = np.eye(n)
    xi_x = N_STATE + TRACKED_STATES.index("x")
    xi_y = N_STATE + TRACKED_STATES.index("y")
    for a, b in ((IX, IY), (IU, IV), (xi_x, xi_y)):
        T[np.ix_([a, b], [a, b])] = rot_t
    return T


# --------------------------------------------------------------------------- I/O
def _enc(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, tuple):
        return list(v)
    if isinstance(v, dict):
        return {k: _enc(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_enc(x) for x in v]
    return v


def to_dict(g: Gains) -> dict[str, Any]:
    """The JSON-ready dictionary of a gain set (schema above)."""
    return {
        "schema": SCHEMA,
        "version": VERSION,
        "created_utc": g.created_utc,
        "airframe": _enc(g.airframe),
        "model_sha256": g.model_sha256,
        "state_names": list(g.state_names),
        "input_names": list(g.input_names),
        "trim_input": _enc(g.trim_input),
        "sample_time_s": g.sample_time_s,
        "scheduling": {"variable": "psi", "vertices_rad": _enc(g.vertices_rad),
                       "sigma_rad": g.sigma_rad},
        "lpv": {"A": _enc(g.A), "B": _enc(g.B), "R": _enc(g.R)},
        "channels": _enc(g.channels),
        "monitored_sensors": list(g.monitored_sensors),
        "observers": [{k: _enc(getattr(o, k)) for k in o.__dataclass_fields__} for o in g.observers],
        "tracker": {k: _enc(getattr(g.tracker, k)) for k in g.tracker.__dataclass_fields__},
        "certified": bool(g.certified),
        "solve_seconds": _enc(g.solve_seconds),
        **({} if g.disturbance is None else {"disturbance": _enc(g.disturbance)}),
        **({} if g.isolability is None else {"isolability": _enc(g.isolability)}),
    }


INTEGRITY_SCHEME = "quadfdi.gains.sha256/1"


def _canon(v: Any, out: list[bytes]) -> None:
    """Canonical bytes of a JSON value (module docstring: integrity record)."""
    if v is None:
        out.append(b"N")
    elif isinstance(v, bool):
        out.append(b"T" if v else b"F")
    elif isinstance(v, (int, float, np.integer, np.floating)):
        x = float(v) + 0.0                     # -0.0 -> 0.0
        out.append(b"f" + struct.pack("<d", x if x == x else math.nan))   # one NaN
    elif isinstance(v, str):
        b = v.encode()
        out.append(b"s%d:" % len(b) + b)
    elif isinstance(v, dict):
        out.append(b"d%d:" % len(v))
        for k in sorted(v, key=str):
            _canon(str(k), out)
            _canon(v[k], out)
    elif isinstance(v, (list, tuple, np.ndarray)):
        try:
            a = np.asarray(v)
        except ValueError:            # ragged
            a = None
        if a is not None and a.dtype.kind in "fiu":
            a = np.array(a, dtype="<f8") + 0.0    # a copy, C order; -0.0 -> 0.0
            a[np.isnan(a)] = math.nan              # one NaN (JSON keeps no NaN bits)
            out.append(b"a%d:" % a.ndim + b"".join(struct.pack("<q", n) for n in a.shape)
                       + a.tobytes())
        else:
            out.append(b"l%d:" % len(v))
            for x in v:
                _canon(x, out)
    else:
        raise TypeError(f"cannot hash a {type(v).__name__} in a gains file")


def _fields(d: dict[str, Any]) -> list[tuple[str, Any]]:
    """(path, value) of every hashed field, in file order (the ``integrity`` key excluded)."""
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        if k == "integrity":
            continue
        if k == "observers" and isinstance(v, list):
            for i, o in enumerate(v):
                name = o.get("name", i) if isinstance(o, dict) else i
                if isinstance(o, dict):
                    out.extend((f"observers[{name}].{kk}", vv) for kk, vv in o.items())
                else:
                    out.append((f"observers[{i}]", o))
            out.append(("observers.count", len(v)))
        elif k in ("tracker", "lpv", "scheduling") and isinstance(v, dict):
            out.extend((f"{k}.{kk}", vv) for kk, vv in v.items())
        else:
            out.append((k, v))
    return out


def field_digests(d: dict[str, Any]) -> dict[str, str]:
    """path -> 16-hex-digit digest of every field of a gains dictionary (file order)."""
    digests = {}
    for path, v in _fields(d):
        parts: list[bytes] = []
        _canon(v, parts)
        digests[path] = hashlib.sha256(b"".join(parts)).hexdigest()[:16]
    return digests


def table_digest(fields: dict[str, str]) -> str:
    """SHA-256 of a ``fields`` table (path and digest of each field, in order)."""
    return hashlib.sha256("".join(f"{k}\0{v}\n" for k, v in fields.items())
                          .encode()).hexdigest()


def integrity_record(d: dict[str, Any]) -> dict[str, Any]:
    """The ``integrity`` entry of a gains dictionary (module docstring)."""
    fields = field_digests(d)
    return {"scheme": INTEGRITY_SCHEME, "sha256": table_digest(fields), "fields": fields}


def save(g: Gains, path: str | Path) -> Path:
    """Write a gains file (JSON, floats round-trip exactly) with its integrity record."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    d = to_dict(g)
    d["integrity"] = integrity_record(d)
    path.write_text(json.dumps(d, indent=1))
    return path


def _arr(d: dict, key: str, where: str) -> np.ndarray:
    try:
        a = np.asarray(d[key], dtype=float)
    except KeyError as exc:
        raise GainsFileError(f"{where}: missing '{key}'") from exc
    except (TypeError, ValueError) as exc:
        raise GainsFileError(f"{where}: '{key}' is not a numeric array") from exc
    if not np.all(np.isfinite(a)):
        raise GainsFileError(f"{where}: '{key}' holds non-finite values")
    return a


def from_dict(d: dict[str, Any], source: str = "<gains>") -> Gains:
    """Parse and check a gains dictionary (shapes, names, schema version)."""
    if d.get("schema") != SCHEMA:
        raise GainsFileError(f"{source}: not a quadfdi gains file (schema={d.get('schema')!r})")
    if d.get("version") != VERSION:
        raise GainsFileError(f"{source}: gains schema version {d.get('version')} is not "
                             f"supported (this build reads version {VERSION}); re-run the design")
    if tuple(d.get("state_names", ())) != tuple(STATE_INDEX):
        raise GainsFileError(f"{source}: state order {d.get('state_names')} differs from "
                             f"this build's {tuple(STATE_INDEX)}")
    try:
        sch = d["scheduling"]
        observers = []
        for k, o in enumerate(d["observers"]):
            where = f"{source}: observers[{k}]"
            arrays = {a: _arr(o, a, where) for a in _OBS_ARRAYS}
            observers.append(ObserverGains(
                name=o["name"], excluded_sensor=o["excluded_sensor"],
                channels=tuple(o["channels"]),
                dead_reckoned_states=tuple(o["dead_reckoned_states"]),
                lyapunov_states=tuple(o["lyapunov_states"]),
                gamma=float(o["gamma"]), alpha=float(o["alpha"]), radius=float(o["radius"]),
                certificate=o.get("certificate", {}),
                noise_input_weight=float(o["noise_input_weight"]), **arrays))
        t = d["tracker"]
        tracker = TrackerGains(
            formulation=t["formulation"], tracked_states=tuple(t["tracked_states"]),
            vertices_rad=_arr(t, "vertices_rad", f"{source}: tracker"),
            sigma_rad=float(t["sigma_rad"]), K=_arr(t, "K", f"{source}: tracker"),
            gamma=float(t["gamma"]), alpha=float(t["alpha"]), radius=float(t["radius"]),
            input_weight=float(t["input_weight"]),
            X=_arr(t, "X", f"{source}: tracker"), scaling=_arr(t, "scaling", f"{source}: tracker"),
            certificate=t.get("certificate", {}))
        g = Gains(
            created_utc=d["created_utc"], airframe=d["airframe"], model_sha256=d["model_sha256"],
            sample_time_s=float(d["sample_time_s"]), trim_input=_arr(d, "trim_input", source),
            vertices_rad=_arr(sch, "vertices_rad", source), sigma_rad=float(sch["sigma_rad"]),
            A=_arr(d["lpv"], "A", source), B=_arr(d["lpv"], "B", source),
            R=_arr(d["lpv"], "R", source), channels=list(d["channels"]),
            monitored_sensors=tuple(d["monitored_sensors"]), observers=observers,
            tracker=tracker, certified=bool(d["certified"]),
            solve_seconds=dict(d.get("solve_seconds", {})),
            state_names=tuple(d["state_names"]), input_names=tuple(d["input_names"]),
            isolability=d.get("isolability"), disturbance=d.get("disturbance"))
    except (KeyError, TypeError) as exc:
        raise GainsFileError(f"{source}: malformed gains file ({exc!r})") from exc
    _check_shapes(g, source)
    return g


def _check_shapes(g: Gains, source: str) -> None:
    h, n = len(g.vertices_rad), N_STATE
    names = set(g.channel_names)
    for o in g.observers:
        p = len(o.channels)
        if not set(o.channels) <= names:
            raise GainsFileError(f"{source}: observer {o.name} uses unknown channels")
        expect = {"T2": (n, p), "W": (p, p), "N": (h, n, n), "G": (h, n, 4), "L": (h, n, p),
                  "Phi": (h, n, n), "Gamma_u": (h, n, 4), "Gamma_y": (h, n, p)}
        for k, shape in expect.items():
            if getattr(o, k).shape != shape:
                raise GainsFileError(f"{source}: observer {o.name}: {k} has shape "
                                     f"{getattr(o, k).shape}, expected {shape}")
    ht = len(g.tracker.vertices_rad)
    nt = n + len(g.tracker.tracked_states)
    if g.tracker.K.shape != (ht, 4, nt):
        raise GainsFileError(f"{source}: tracker K has shape {g.tracker.K.shape}, "
                             f"expected {(ht, 4, nt)}")


def load(path: str | Path) -> Gains:
    """Read a gains file written by :func:`save` (numpy + json only; no cvxpy).  Checks the
    schema and shapes only; :func:`design.gains_check.check_file` also checks the
    integrity record and the structural identities."""
    return from_dict(read_dict(path), source=str(path))


def read_dict(path: str | Path) -> dict[str, Any]:
    """The JSON content of a gains file (GainsFileError if missing or not JSON)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise GainsFileError(f"{path}: gains file not found (run `python -m design --out "
                             f"{path}` first)") from exc
    except json.JSONDecodeError as exc:
        raise GainsFileError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(d, dict):
        raise GainsFileError(f"{path}: not a quadfdi gains file (a JSON {type(d).__name__})")
    return d
