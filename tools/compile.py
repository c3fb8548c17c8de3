"""Compile every kernel once, in one process, before anything else starts.

``python -m tools.compile [--gains GAINS] [--json]`` (or :func:`compile_all`) compiles the
numba kernels of ``plant_sim`` and ``companion`` -- or loads them from numba's cache in
``__pycache__``, which is what a warm call does -- so that the two processes of a run start
from a warm cache and no peer waits on the other's first compile.  ``python -m tools.sitl``
calls it before it starts the processes; the tests call it once per session (the
``compiled_kernels`` fixture of ``tests/conftest.py``, which the integration tests use).

What it runs, in this order (each stage timed, :class:`CompileReport`):

1. ``import``: the kernel modules (``cache=True`` functions with explicit signatures
   compile or load here);
2. ``calibrate``: the decision thresholds of the gains (``tools.inprocess.CoreFactory``;
   the decision's calibration kernels);
3. ``plant``: two ticks of :class:`plant_sim.session.PlantSession` (the plant process's
   own calls into :mod:`plant_sim.kernels` and :mod:`plant_sim.sensor_kernels`);
   ``companion``: a :class:`companion.assembly.Assembler` and a core built as the
   companion builds them at start-up (they compile, or load, their kernels there);
4. ``engine``: a few ticks of the in-process engine (:mod:`tools.inprocess`), whose
   compiled loop calls ``sensor_step``, ``assemble_step``, ``core_step``,
   ``core_propagate`` and ``plant_tick`` with the argument types the processes use: numba
   compiles each through its own dispatcher and caches it there, so the companion finds
   them in the cache.

Without ``--gains`` (or when the file is missing) the paper airframe's gains are designed
first (not a kernel: a design takes a few seconds and is reported as the ``design`` stage).
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

log = logging.getLogger(__name__)

#: The modules holding the compiled kernels (imported by stage 1).
KERNEL_MODULES: tuple[str, ...] = (
    "plant_sim.kernels", "plant_sim.sensor_kernels", "companion.kernels",
    "companion.decision", "companion.assembly_kernels", "companion.core_kernels",
    "tools.loop_kernel", "plant_sim.failsafe")

#: The scenario whose first ticks are run (every kind of code path is compiled whatever the
#: values: numba compiles a whole function, not the branches taken).
SCENARIO = "paper"
TICKS = 3


@dataclass
class CompileReport:
    """Wall seconds per stage (``stages``, in order) and in all (``total_s``).

    ``compiles``: with ``profile=True``, one (function, own seconds, inclusive seconds) per
    numba compilation (``numba:compile`` events; own = inclusive minus the compilations it
    triggered, e.g. of the kernels a loop calls), longest own time first.
    """

    stages: dict[str, float] = field(default_factory=dict)
    total_s: float = 0.0
    compiles: list[tuple[str, float, float]] = field(default_factory=list)

    def line(self) -> str:
        parts = ", ".join(f"{k} {v:.1f} s" for k, v in self.stages.items())
        return f"kernels ready in {self.total_s:.1f} s ({parts})"


def _design_gains(out_dir: Path) -> Path:
    import warnings

    from design.pipeline import DesignOptions, run_design, write

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        report = run_design(DesignOptions(airframe="paper"))
    return write(report, out_dir / "paper.json")


class _CompileTimes:
    """A numba event listener: inclusive and own time of every dispatcher compilation."""

    def __init__(self) -> None:
        self.stack: list[list[Any]] = []          # [name, t_start, child seconds]
        self.done: list[tuple[str, float, float]] = []

    def on_start(self, event: Any) -> None:
        d = event.data["dispatcher"]
        name = f"{d.py_func.__module__}.{d.py_func.__qualname__}"
        self.stack.append([name, time.perf_counter(), 0.0])

    def on_end(self, event: Any) -> None:
        name, t0, child = self.stack.pop()
        incl = time.perf_counter() - t0
        if self.stack:
            self.stack[-1][2] += incl
        self.done.append((name, incl - child, incl))


def compile_all(gains_path: Path | str | None = None, profile: bool = False) -> CompileReport:
    """Compile (or load from the cache) every kernel; see the module docstring.

    ``profile``: record every compilation's time (:attr:`CompileReport.compiles`).
    """
    rep = CompileReport()
    t_all = time.perf_counter()
    listener = registered = None
    if profile:
        from numba.core import event

        listener = _CompileTimes()
        registered = _listener(listener)
        event.register("numba:compile", registered)

    def stage(name: str, t0: float) -> float:
        t1 = time.perf_counter()
        rep.stages[name] = t1 - t0
        log.info("compile: %s %.1f s", name, t1 - t0)
        return t1

    t = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="quadfdi-compile-") as tmp:
        path = Path(gains_path) if gains_path is not None else None
        if path is None or not path.exists():
            path = _design_gains(Path(tmp))
            t = stage("design", t)
        for mod in KERNEL_MODULES:
            importlib.import_module(mod)
        t = stage("import", t)
        import numpy as np

        from design.gains import load as load_gains
        from plant_sim.session import PlantSession
        from shared.scenario import load_scenario
        from tools.inprocess import CoreFactory, InProcessLoop

        gains = load_gains(path)
        factory = CoreFactory(gains)
        t = stage("calibrate", t)
        sc = load_scenario(SCENARIO)
        session = PlantSession(sc, record=False)
        for _ in range(2):
            session.tick()
            session.apply(session.last_command)
        t = stage("plant", t)
        from companion.assembly import Assembler
        from design.measurements import output_matrix
        from tools.inprocess import assembly_config

        x0 = np.asarray(sc.initial_estimate, dtype=float)
        Assembler(assembly_config(sc), None, output_matrix() @ x0)
        factory(x0, True)
        t = stage("companion", t)
        InProcessLoop(sc, gains, factory(x0, True)).run(max_ticks=TICKS)
        stage("engine", t)
    rep.total_s = time.perf_counter() - t_all
    if listener is not None:
        event.unregister("numba:compile", registered)
        rep.compiles = sorted(listener.done, key=lambda c: -c[1])
    return rep


def _listener(times: _CompileTimes) -> Any:
    from numba.core import event

    class _L(event.Listener):
        def on_start(self, ev: Any) -> None:
            times.on_start(ev)

        def on_end(self, ev: Any) -> None:
            times.on_end(ev)

    return _L()


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m tools.compile",
        description="Compile (or load from numba's cache) every kernel of plant_sim and "
                    "companion in this one process.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--gains", type=Path, default=Path("gains/paper.json"),
                    help="gains file (designed for the paper airframe when missing)")
    ap.add_argument("--profile", action="store_true",
                    help="also list the numba compilations by their own time")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--log-level", default="WARNING", help="logging level")
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    rep = compile_all(args.gains, profile=args.profile)
    out: dict[str, Any] = {"total_s": round(rep.total_s, 3),
                           "stages_s": {k: round(v, 3) for k, v in rep.stages.items()}}
    if args.profile:
        out["compiles"] = [[n, round(own, 3), round(incl, 3)] for n, own, incl in rep.compiles]
    if args.json:
        print(json.dumps(out))
        return 0
    print(rep.line())
    for n, own, incl in rep.compiles[:25]:
        print(f"  {own:7.2f} s own {incl:7.2f} s incl.  {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
