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
