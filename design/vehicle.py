"""Vehicle model: the one source of truth for the airframe and the nonlinear dynamics (eq. 3).

The plant simulator integrates :func:`dynamics`; the design linearises it (:mod:`design.lpv`).

Rotor layout "+", motor order as PX4's ``quad_+`` geometry::

    motor 1: right (+y_FRD), CCW      motor 2: left,  CCW
    motor 3: front,          CW       motor 4: back,  CW

Generalised inputs (paper eq. 2), with FLU body axes::

    U1 = F1 + F2 + F3 + F4              total thrust, N
    U2 = F_left - F_right = F2 - F1      gives +p (left side up) through p' = d/Ix U2
    U3 = F_back - F_front = F4 - F3      gives +q (nose down in FLU) through q' = d/Iy U3
    U4 = k_tau (F_CW - F_CCW)            gives +r (yaw left, CCW seen from above)

SPEC section 3 writes ``U3 = F_front - F_back``; with the FLU pitch axis (positive q is nose
down, and positive theta drives +x in eq. 3) that would pitch the vehicle the wrong way, so
the physical sign is used here.  The model equations are exactly those of SPEC section 3.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import asdict, dataclass, fields
from importlib import resources
from pathlib import Path

import numpy as np

from design.conventions import GRAVITY_M_S2, rotation_world_body
from design.errors import AirframeError


@dataclass(frozen=True)
class Airframe:
    """Physical parameters of a quadrotor (SI units; see the airframe TOML files)."""

    name: str
    description: str
    mass_kg: float
    inertia_kg_m2: tuple[float, float, float]
    arm_m: float
    yaw_torque_per_thrust_m: float
    thrust_max_per_motor_N: float
    thrust_min_per_motor_N: float
    motor_time_constant_s: float
    linear_drag_N_s_m: tuple[float, float, float]
    angular_drag_N_m_s_rad: tuple[float, float, float]
    ignore_saturation: bool
    gravity_m_s2: float = GRAVITY_M_S2

    @property
    def hover_thrust_N(self) -> float:
        """Total thrust (N) that balances gravity."""
        return self.mass_kg * self.gravity_m_s2

    def trim_input(self) -> np.ndarray:
        """Hover trim u0 = (m g, 0, 0, 0), shape (4,)."""
        return np.array([self.hover_thrust_N, 0.0, 0.0, 0.0])

    def digest(self) -> str:
        """SHA-256 of the canonical JSON of every parameter (identifies the airframe)."""
        blob = json.dumps(asdict(self), sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()


_FLOAT_FIELDS = ("mass_kg", "arm_m", "yaw_torque_per_thrust_m", "thrust_max_per_motor_N",
                 "thrust_min_per_motor_N", "motor_time_constant_s")
_VEC3_FIELDS = ("inertia_kg_m2", "linear_drag_N_s_m", "angular_drag_N_m_s_rad")
_POSITIVE = ("mass_kg", "arm_m", "thrust_max_per_motor_N", "yaw_torque_per_thrust_m")


def builtin_airframes() -> list[str]:
    """Names of the airframes shipped in ``design/airframes``."""
    folder = resources.files("design") / "airframes"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def airframe_path(name_or_path: str | Path) -> Path:
    """Resolve a built-in airframe name or a file path to a path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    candidate = Path(str(resources.files("design") / "airframes" / f"{name_or_path}.toml"))
    if not candidate.exists():
        raise AirframeError(f"unknown airframe '{name_or_path}': not a file, and not one of "
                            f"the built-ins {builtin_airframes()}")
    return candidate


def load_airframe(name_or_path: str | Path) -> Airframe:
    """Load and validate an airframe TOML file (or a built-in name such as ``"paper"``)."""
    path = airframe_path(name_or_path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise AirframeError(f"{path}: file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise AirframeError(f"{path}: not valid TOML: {exc}") from exc
    return airframe_from_dict(raw, source=str(path))


def airframe_from_dict(raw: dict, source: str = "<dict>") -> Airframe:
    """Validate a parsed airframe table; errors name ``source`` and the field."""
    known = {f.name for f in fields(Airframe)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise AirframeError(f"{source}: unknown field(s) {unknown}; known fields: {sorted(known)}")
    values: dict = {}
    for f in fields(Airframe):
        if f.name not in raw:
            if f.name in ("gravity_m_s2",):
                continue
            if f.name == "description":
                values[f.name] = ""
                continue
            raise AirframeError(f"{source}: missing field '{f.name}'")
        v = raw[f.name]
        if f.name in _FLOAT_FIELDS or f.name == "gravity_m_s2":
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise AirframeError(f"{source}: field '{f.name}' must be a finite number, got {v!r}")
            v = float(v)
            if v < 0 or (f.name in _POSITIVE and v == 0):
                raise AirframeError(f"{source}: field '{f.name}' must be "
                                    f"{'positive' if f.name in _POSITIVE else 'non-negative'}, got {v}")
        elif f.name in _VEC3_FIELDS:
            ok = isinstance(v, (list, tuple)) and len(v) == 3 and all(
                isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c)
                and c >= 0 for c in v)
            if not ok or (f.name == "inertia_kg_m2" and min(v) <= 0):
                raise AirframeError(f"{source}: field '{f.name}' must be a list of 3 "
                                    f"{'positive' if f.name == 'inertia_kg_m2' else 'non-negative'}"
                                    f" numbers, got {v!r}")
            v = tuple(float(c) for c in v)
        elif f.name == "ignore_saturation":
            if not isinstance(v, bool):
                raise AirframeError(f"{source}: field '{f.name}' must be true or false, got {v!r}")
        elif not isinstance(v, str):
            raise AirframeError(f"{source}: field '{f.name}' must be a string, got {v!r}")
        values[f.name] = v
    af = Airframe(**values)
    if af.thrust_min_per_motor_N >= af.thrust_max_per_motor_N:
        raise AirframeError(f"{source}: thrust_min_per_motor_N must be below thrust_max_per_motor_N")
    if 4 * af.thrust_max_per_motor_N <= af.hover_thrust_N:
        raise AirframeError(f"{source}: thrust_max_per_motor_N={af.thrust_max_per_motor_N} cannot "
                            f"lift mass_kg={af.mass_kg} (needs > {af.hover_thrust_N / 4:.3f} N)")
    return af


# --------------------------------------------------------------------------- mixer
MOTOR_NAMES = ("right_ccw", "left_ccw", "front_cw", "back_cw")


def mixer_matrix(af: Airframe) -> np.ndarray:
    """``M`` (4x4) with ``U = M F``; F = motor thrusts (N) in PX4 quad_+ order."""
    k = af.yaw_torque_per_thrust_m
    return np.array([
        [1.0, 1.0, 1.0, 1.0],     # U1
        [-1.0, 1.0, 0.0, 0.0],    # U2 = F_left - F_right
        [0.0, 0.0, -1.0, 1.0],    # U3 = F_back - F_front
        [-k, -k, k, k],           # U4 = k (F_cw - F_ccw)
    ])


def allocation_matrix(af: Airframe) -> np.ndarray:
    """``M^-1``: motor thrusts (N) from generalised inputs U."""
    return np.linalg.inv(mixer_matrix(af))


def thrust_authority(af: Airframe, step_m: float = 1.0, step_rad: float = 0.5) -> dict[str, float]:
    r"""What the motors can do about hover, whatever the design (issue 16's physical limit).

    At hover every motor gives :math:`F_h = m g / 4` and can move by
    :math:`d = \min(F_h - F_{min}, F_{max} - F_h)` each way with the total thrust kept, so

    * roll / pitch: :math:`U_{2,3} \le 2 d` (N), angular acceleration
      :math:`\dot p_{max} = 2 d\, l / J_{x,y}` (rad/s^2);
    * yaw: :math:`U_4 \le 4 k d` (N m), :math:`\dot r_{max} = 4 k d / J_z`.

    A tracker with integral action and every closed-loop pole at :math:`-a` asks, for a
    horizontal step of ``step_m`` through :math:`x'' = g\theta,\ \theta'' = (l/J) U_3` (five
    poles), an initial :math:`U_3 = 5 a^4 \,\text{step} / (g\, l / J)`; for a yaw step of
    ``step_rad`` through :math:`\psi'' = U_4 / J_z` (three poles) :math:`U_4 = 3 a^2
    \,\text{step}\, J_z`.  The largest ``a`` within the authority is returned as
    ``horizontal_pole_max`` / ``yaw_pole_max`` (1/s): a decay rate above it saturates the
    motors on such a step (or, on an airframe that ignores saturation, asks for thrust no
    motor gives).  Uses the physical ``thrust_max_per_motor_N`` even where saturation is
    ignored (``ignores_saturation`` says so).
    """
    f_h = af.hover_thrust_N / 4.0
    d = min(f_h - af.thrust_min_per_motor_N, af.thrust_max_per_motor_N - f_h)
    jx, jy, jz = af.inertia_kg_m2
    l, k, g = af.arm_m, af.yaw_torque_per_thrust_m, af.gravity_m_s2
    rp = 2.0 * d * l / max(jx, jy)
    yaw = 4.0 * k * d / jz
    return {"motor_headroom_N": d, "roll_pitch_rad_s2": rp, "yaw_rad_s2": yaw,
            "horizontal_pole_max": (g * rp / (5.0 * step_m)) ** 0.25, "step_m": step_m,
            "yaw_pole_max": math.sqrt(yaw / (3.0 * step_rad)), "step_rad": step_rad,
            "ignores_saturation": af.ignore_saturation}


def saturate_motors(thrusts_N: np.ndarray, af: Airframe) -> np.ndarray:
    """Clip motor thrusts to the airframe's limits (unless it ignores saturation)."""
    if af.ignore_saturation:
        return np.asarray(thrusts_N, dtype=float)
    return np.clip(thrusts_N, af.thrust_min_per_motor_N, af.thrust_max_per_motor_N)


# --------------------------------------------------------------------------- dynamics
def dynamics(x: np.ndarray, u: np.ndarray, af: Airframe,
             disturbance: np.ndarray | None = None) -> np.ndarray:
    """Time derivative of the state (SPEC section 3 / paper eq. 3).

    Parameters
    ----------
    x : (12,) state in :data:`design.conventions.STATE_NAMES` order (SI, ENU/FLU).
    u : (4,) generalised input (U1 N, U2 N, U3 N, U4 N m) -- absolute, not a deviation.
    af : airframe.
    disturbance : (12,) optional additive term ``R d`` (already through R), state units / s.

    Returns
    -------
    (12,) ``x'``.  Aerodynamic terms are linear drag (world axes for translation, body axes
    for rotation); zero for the paper airframe.
    """
    _, _, _, psi, th, ph, uu, vv, ww, p, q, r = x
    U1, U2, U3, U4 = u
    m = af.mass_kg
    Ix, Iy, Iz = af.inertia_kg_m2
    d = af.arm_m
    cps, sps = math.cos(psi), math.sin(psi)
    cth, sth = math.cos(th), math.sin(th)
    cph, sph = math.cos(ph), math.sin(ph)
    a = q * sph + r * cph
    kx, ky, kz = af.linear_drag_N_s_m
    kp, kq, kr = af.angular_drag_N_m_s_rad
    dx = np.array([
        uu,
        vv,
        ww,
        a / cth,
        q * cph - r * sph,
        p + a * sth / cth,
        U1 / m * (cph * cps * sth + sph * sps) - kx / m * uu,
        U1 / m * (cph * sth * sps - cps * sph) - ky / m * vv,
        U1 / m * cth * cph - af.gravity_m_s2 - kz / m * ww,
        (Iy - Iz) / Ix * q * r + d / Ix * U2 - kp / Ix * p,
        (Iz - Ix) / Iy * p * r + d / Iy * U3 - kq / Iy * q,
        (Ix - Iy) / Iz * p * q + U4 / Iz - kr / Iz * r,
    ])
    if disturbance is not None:
        dx += disturbance
    return dx


def dynamics_list_fn(af: Airframe):
    """Fast scalar path of :func:`dynamics` for one airframe: ``f(x, u, dist) -> list``.

    ``x`` (12,) and ``u`` (4,) are sequences of Python floats (lists), ``dist`` a list of
    12 floats or None.  The airframe constants are bound once; every expression is the one
    of :func:`dynamics` with the same evaluation order (``U1 / m * a`` is ``(U1 / m) * a``,
    ``(Iy - Iz) / Ix * q * r`` is ``(((Iy - Iz) / Ix) * q) * r``), so the result is
    bit-identical to ``dynamics(x, u, af, dist).tolist()`` -- without any numpy call, which
    is what makes it ~5x faster on 12 states (the plant calls it 16 times per control tick).
    """
    m = af.mass_kg
    Ix, Iy, Iz = af.inertia_kg_m2
    d = af.arm_m
    kx, ky, kz = af.linear_drag_N_s_m
    kp, kq, kr = af.angular_drag_N_m_s_rad
    g = af.gravity_m_s2
    kxm, kym, kzm = kx / m, ky / m, kz / m
    a_p, b_p, c_p = (Iy - Iz) / Ix, d / Ix, kp / Ix
    a_q, b_q, c_q = (Iz - Ix) / Iy, d / Iy, kq / Iy
    a_r, c_r = (Ix - Iy) / Iz, kr / Iz
    cos, sin = math.cos, math.sin

    def f(x, u, dist=None):
        _, _, _, psi, th, ph, uu, vv, ww, p, q, r = x
        U1, U2, U3, U4 = u
        cps, sps = cos(psi), sin(psi)
        cth, sth = cos(th), sin(th)
        cph, sph = cos(ph), sin(ph)
        a = q * sph + r * cph
        U1m = U1 / m
        if dist is None:
            return [uu, vv, ww, a / cth, q * cph - r * sph, p + a * sth / cth,
                    U1m * (cph * cps * sth + sph * sps) - kxm * uu,
                    U1m * (cph * sth * sps - cps * sph) - kym * vv,
                    U1m * cth * cph - g - kzm * ww,
                    a_p * q * r + b_p * U2 - c_p * p,
                    a_q * p * r + b_q * U3 - c_q * q,
                    a_r * p * q + U4 / Iz - c_r * r]
        d0, d1, d2, d3, d4, d5, d6, d7, d8, d9, d10, d11 = dist
        return [uu + d0, vv + d1, ww + d2, a / cth + d3, q * cph - r * sph + d4,
                p + a * sth / cth + d5,
                U1m * (cph * cps * sth + sph * sps) - kxm * uu + d6,
                U1m * (cph * sth * sps - cps * sph) - kym * vv + d7,
                U1m * cth * cph - g - kzm * ww + d8,
                a_p * q * r + b_p * U2 - c_p * p + d9,
                a_q * p * r + b_q * U3 - c_q * q + d10,
                a_r * p * q + U4 / Iz - c_r * r + d11]

    return f


def specific_force_body(x: np.ndarray, u: np.ndarray, af: Airframe) -> np.ndarray:
    """Specific force (m/s^2) in body FLU: what an ideal accelerometer reads.

    ``f = R^T (a - g_vec)`` with the non-gravitational acceleration being thrust plus drag.
    """
    rot = rotation_world_body(x[3], x[4], x[5])
    kx, ky, kz = af.linear_drag_N_s_m
    drag_world = -np.array([kx * x[6], ky * x[7], kz * x[8]]) / af.mass_kg
    thrust_body = np.array([0.0, 0.0, u[0] / af.mass_kg])
    return thrust_body + rot.T @ drag_world

