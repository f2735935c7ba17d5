"""The docs live in the repository: the code cites no note outside it, every cited docs/ file exists, and
docs/ARCHITECTURE.md names every module."""

from __future__ import annotations

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[2]
CODE = ("hydra_db", "service", "benchmarks", "tests")


def _sources():
    for top in CODE:
        yield from (p for p in (ROOT / top).rglob("*.py"))


def test_the_code_cites_no_note_outside_the_repository():
    outside = re.compile(r"ENGINE-NOTES|RELIABILITY\.md|/work/shared|\.\./shared/")
    offenders = [str(p.relative_to(ROOT)) for p in _sources()
                 if p != pathlib.Path(__file__).resolve() and outside.search(p.read_text())]
    offenders += [str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md") if outside.search(p.read_text())]
    assert offenders == []


def test_every_cited_doc_exists():
    cited = {m for p in _sources() for m in re.findall(r"docs/([\w.-]+\.md)", p.read_text())}
    assert {"engine.md", "queue.md"} <= cited  # the engine and the worker cite their notes
    assert sorted(c for c in cited if not (ROOT / "docs" / c).is_file()) == []


def test_the_architecture_names_every_module():
    text = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
    modules = [p for top in ("hydra_db", "service", "benchmarks") for p in (ROOT / top).rglob("*.py")
               if p.name != "__init__.py" and "migrations" not in p.parts]
    assert len(modules) > 50
    assert [str(p.relative_to(ROOT)) for p in modules if not re.search(rf"\b{re.escape(p.stem)}\b", text)] == []
