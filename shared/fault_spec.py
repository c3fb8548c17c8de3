"""The fault kinds of a scenario's [[fault]] tables and a validated fault (:class:`FaultSpec`).

What a fault does to a signal is the plant's (:mod:`plant_sim.faults`); what a scenario may
say about it is here, shared by the scenario parser and the plant.

Timing kinds in short (the full table: :mod:`plant_sim.faults`): ``slow`` (``rate_hz``, any
rate above 0 and below the target's nominal rate: refreshed at the first nominal refresh
at or after each multiple of ``1 / rate_hz`` s of simulation time), ``delayed``
(``delay_s``, whole control ticks), ``intermittent`` (periodic: ``period_s``, ``duty``) and
``loss`` (random: each nominal sample, or message, lost with ``probability``, independently,
from the fault's own random stream).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Final

_REQ: Final[object] = object()

#: Parameters of each kind: name -> default (``_REQ`` = required, None = optional).
FAULT_KINDS: Final[dict[str, dict[str, Any]]] = {
    "bias": {"magnitude": _REQ},
    "drift": {"rate": _REQ},
    "sinusoid": {"amplitude": _REQ, "frequency_hz": _REQ, "phase_rad": 0.0},
    "stuck": {"value": None},
    "noise": {"sigma": _REQ},
    "scale": {"factor": _REQ},
    "spikes": {"probability": _REQ, "magnitude": _REQ},
    "garbage": {"low": None, "high": None},
    "dropout": {},
    "slow": {"rate_hz": _REQ},
    "delayed": {"delay_s": _REQ},
    "intermittent": {"period_s": _REQ, "duty": 0.5},
    "loss": {"probability": _REQ},
}
#: Kinds that change availability rather than values (allowed on message targets as such).
AVAILABILITY_KINDS: Final[frozenset[str]] = frozenset({"dropout", "slow", "intermittent",
                                                       "loss"})
#: Common keys of every [[fault]] table.
COMMON_KEYS: Final[tuple[str, ...]] = ("sensor", "kind", "start_s", "end_s", "label")


def is_required(default: Any) -> bool:
    """True if a :data:`FAULT_KINDS` default marks a required parameter."""
    return default is _REQ


@dataclass(frozen=True)
class FaultSpec:
    """One validated fault of a scenario.

    Parameters
    ----------
    index : 1-based position in the scenario file (``fault_<index>_active`` in truth.csv).
    sensor : fault target name (:data:`shared.channels.TARGETS`).
    kind : one of :data:`FAULT_KINDS`.
    start_s, end_s : window ``[start_s, end_s)`` in simulation seconds; ``end_s`` None = to
        the end of the run.
    params : kind parameters with defaults filled in (target units, seconds, Hz).
    label : free text for plots and logs.
    """

    index: int
    sensor: str
    kind: str
    start_s: float
    end_s: float | None
    params: dict[str, Any] = field(default_factory=dict)
    label: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (run_meta.json ``faults``)."""
        return {"index": self.index, "sensor": self.sensor, "kind": self.kind,
                "start_s": self.start_s, "end_s": self.end_s, "params": dict(self.params),
                "label": self.label}
