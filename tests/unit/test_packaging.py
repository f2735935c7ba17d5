"""The installed packages: the folder service/ installs as ``hydra_db_service`` (a top-level ``service`` package
would clash with other software's), and pyproject.toml lists every package folder (setuptools' find cannot
rename a folder, so a new subpackage must be added to the list by hand; this test says which one is missing)."""

from __future__ import annotations

import pathlib
import re

import pytest

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

ROOT = pathlib.Path(__file__).resolve().parents[2]
FOLDERS = {"hydra_db": "hydra_db", "hydra_db_service": "service"}  # import name -> folder


def _config() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_the_service_folder_installs_under_its_own_import_name():
    config = _config()
    assert config["package-dir"] == {"hydra_db_service": "service"}
    assert "service" not in config["packages"]
    assert "hydra_db_service" in config["package-data"]


def test_every_package_folder_is_listed_and_every_listed_package_exists():
    listed = set(_config()["packages"])
    found = set()
    for name, folder in FOLDERS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((name, *rel)))
    assert found - listed == set(), "package folders missing from [tool.setuptools] packages"
    assert listed - found == set(), "listed packages without a folder"


def test_nothing_imports_a_top_level_service_package():
    pattern = re.compile(r"^\s*(from|import)\s+service(\.|\s|$)", re.M)
    offenders = [str(p.relative_to(ROOT)) for top in ("hydra_db", "service", "tests", "benchmarks")
                 for p in (ROOT / top).rglob("*.py") if pattern.search(p.read_text())]
    assert offenders == []
