"""Shared fixtures: one real design run per test session (the gains every test uses)."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from design import gains as gains_io


@pytest.fixture(scope="session")
def paper_gains_path(tmp_path_factory) -> Path:
    """Gains file of the default design on the paper airframe (certified), made once."""
    from design.pipeline import DesignOptions, run_design, write

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        report = run_design(DesignOptions(airframe="paper"))
    assert report.certified, report.summary()
    return write(report, tmp_path_factory.mktemp("gains") / "paper.json")


@pytest.fixture()
def paper_gains(paper_gains_path) -> gains_io.Gains:
    """A fresh copy of the paper gains (tests may modify it)."""
    return gains_io.load(paper_gains_path)


@pytest.fixture(scope="session")
def compiled_kernels(paper_gains_path):
    """Every kernel of plant_sim and companion compiled (or loaded) once, in this process.

    The processes a test starts then load them from numba's cache instead of compiling
    them side by side while a peer waits (``tools.compile``).
    """
    from tools.compile import compile_all

    return compile_all(paper_gains_path)


@pytest.fixture(autouse=True)
def _kernels_before_processes(request):
    """Integration tests (they start processes) run after :func:`compiled_kernels`."""
    if request.node.get_closest_marker("integration") is not None:
        request.getfixturevalue("compiled_kernels")
