"""Every document the code cites is in the repository, and every cited section exists in it."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [p for d in ("core", "replay", "agent", "learner", "tools", "tests") for p in (ROOT / d).rglob("*.py")]
SOURCES += [ROOT / "config.toml", ROOT / "pyproject.toml"]
TEXTS = [*SOURCES, *(ROOT / "docs").glob("*.md"), ROOT / "README.md"]  # code, docs and the README
NUMBERED = {"method": r"^## (\d+)\. ", "libraries": r"^## (\d+)\. "}


def _headings(doc: str) -> list[str]:
    return [line.lstrip("#").strip() for line in (ROOT / "docs" / doc).read_text().splitlines() if line.startswith("#")]


def _cites(pattern: str, paths: list[Path] = SOURCES) -> list[tuple[str, str]]:
    return [(str(p.relative_to(ROOT)), m) for p in paths for m in re.findall(pattern, p.read_text())]


def test_cited_documents_exist() -> None:
    missing = [(f, d) for f, d in _cites(r"docs/([\w.-]+\.md)") if not (ROOT / "docs" / d).exists()]
    assert not missing, missing


def test_no_citation_of_documents_outside_the_repository() -> None:
    outside = _cites(r"(?<![\w/])((?:DESIGN|METHOD|LIBRARIES|STYLE)\.md)", TEXTS)
    assert not outside, outside


def test_no_work_tracker_tags() -> None:
    tags = _cites(r"\b[Ii]ssues? \d+\b", TEXTS)  # "kiss-icp issue #94" (upstream) stays allowed
    assert not tags, tags


def test_numbered_sections_exist() -> None:
    bad = []
    for doc, heading in NUMBERED.items():
        text = (ROOT / "docs" / f"{doc}.md").read_text()
        numbers = set(re.findall(heading, text, flags=re.M))
        bad += [(f, doc, n) for f, n in _cites(rf"docs/{doc}\.md §(\d+)") if n not in numbers]
    assert not bad, bad


def test_architecture_stages_and_headings_exist() -> None:
    headings = _headings("architecture.md")
    stages = {m.group(1) for h in headings if (m := re.match(r"Stage (\d+):", h))}
    bad = [(f, n) for f, n in _cites(r"docs/architecture\.md, stages? (\d+)") if n not in stages]
    named = _cites(r'docs/architecture\.md, "([^"]+)"')
    bad += [(f, h) for f, h in named if h not in headings]
    assert not bad, bad


def test_every_module_path_the_docs_name_exists() -> None:
    docs = [*(ROOT / "docs").glob("*.md"), ROOT / "README.md"]
    named = {(d.name, p) for d in docs
             for p in re.findall(r"\b((?:agent|core|replay|learner|tools|tests)/[\w/]+\.py)\b", d.read_text())}
    missing = sorted((d, p) for d, p in named if not (ROOT / p).exists())
    assert not missing, missing
