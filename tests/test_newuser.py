"""A new user's first hour (issue 17): a quiet install, a robot file to start from,
modes from the data, a mechanism described in full, reports that explain themselves
and a README that follows the command line."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_packaging_asks_for_no_deprecated_licence_table_and_lists_its_data_packages():
    """setuptools warns at install about a licence table and about a folder of package data
    that is not a listed package; neither may come back."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    assert isinstance(project["project"]["license"], str)  # an SPDX expression
    setuptools = project["tool"]["setuptools"]
    data = project["tool"]["setuptools"]["package-data"]
    assert set(data) <= set(setuptools["packages"])
    for package, where in (("pmcalib.robots", ROOT / "src/pmcalib/robots"),):
        assert package in setuptools["packages"] and any(where.glob("*.toml"))
