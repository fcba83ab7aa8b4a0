"""Imports point one way: core <- replay <- agent <- learner; torch only where the networks run
(docs/architecture.md, "Layout")."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "replay", "agent", "learner")
FORBIDDEN = {"core": {"replay", "agent", "learner"}, "replay": {"agent", "learner"}, "agent": {"learner"},
             "learner": set()}
# the networks, the inference that runs them, and the strict load + probe of a weights version
TORCH_DIRS = ("agent/models/", "agent/live/")
TORCH_FILES = {"agent/weights/check.py"}


def imports(path: Path) -> set[str]:
    """Top-level names of every absolute import in `path`, lazy ones inside functions included."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_imports_point_one_way() -> None:
    bad = []
    for package, forbidden in FORBIDDEN.items():
        for path in (ROOT / package).rglob("*.py"):
            hit = imports(path) & forbidden
            if hit:
                bad.append(f"{path.relative_to(ROOT)} imports {sorted(hit)}")
    assert not bad, bad


def test_torch_only_in_model_modules() -> None:
    bad = []
    for package in ("core", "replay", "agent"):
        for path in (ROOT / package).rglob("*.py"):
            rel = str(path.relative_to(ROOT))
            allowed = rel.startswith(TORCH_DIRS) or rel in TORCH_FILES
            if "torch" in imports(path) and not allowed:
                bad.append(rel)
    assert not bad, bad


def test_every_package_is_listed() -> None:
    """A new top-level package must be placed in the import order above."""
    found = {p.parent.name for p in ROOT.glob("*/__init__.py")}
    assert found == set(PACKAGES), found


def test_agent_has_few_top_level_modules() -> None:
    """The agent is grouped by stage: its top level holds the entry point and the glue only."""
    top = sorted(p.name for p in (ROOT / "agent").glob("*.py"))
    assert len(top) <= 10, top
