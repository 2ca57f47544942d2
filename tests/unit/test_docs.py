"""Every place of the docs that the code, the configs or the docs cite exists: deviation
entries (``D17``), sections of docs/method.md, and the files that markdown links name."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
SOURCES = sorted(p for folder in ("ceeus_torchrl", "recipes", "benchmarks", "tests")
                 for p in (ROOT / folder).rglob("*") if p.suffix in (".py", ".yaml", ".sh"))
MARKDOWN = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted(DOCS.glob("*.md"))]


def _text(paths) -> str:
    return "\n".join(p.read_text() for p in paths)


def deviation_ids() -> set[str]:
    """The entries of docs/deviations.md's summary table (``| D17 | ...``)."""
    return set(re.findall(r"^\| (D\d+) \|", (DOCS / "deviations.md").read_text(), flags=re.M))


def method_sections() -> set[str]:
    """The headings of docs/method.md."""
    return {h.strip() for h in re.findall(r"^#+ (.+)$", (DOCS / "method.md").read_text(), flags=re.M)}


def test_every_cited_deviation_exists():
    cited = set(re.findall(r"deviations(?:\.md)?,? \(?(D\d+)", _text(SOURCES + MARKDOWN)))
    assert len(cited) > 20  # the pattern finds the citations
    assert cited <= deviation_ids(), sorted(cited - deviation_ids())


def test_every_cited_method_section_exists():
    # A citation may wrap: its whitespace counts as one space.
    cited = {" ".join(c.split()) for c in
             re.findall(r"docs/method\.md[,:]? \(?\"([^\"]+)\"", _text(SOURCES + MARKDOWN))}
    assert len(cited) > 5
    assert cited <= method_sections(), sorted(cited - method_sections())


@pytest.mark.parametrize("doc", MARKDOWN, ids=[p.name for p in MARKDOWN])
def test_every_relative_link_names_a_file(doc):
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", doc.read_text())
    missing = [link for link in links if "://" not in link and not (doc.parent / link).exists()]
    assert not missing, missing
