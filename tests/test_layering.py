"""Imports point one way: replay <- agent <- learner; torch only in the model modules (STYLE.md)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"replay": {"agent", "learner"}, "agent": {"learner"}, "learner": set()}
TORCH_OK = {"agent/model.py", "agent/world_model.py", "agent/world_model_mixture.py", "agent/inference.py",
            "agent/weights_check.py"}


def imports(path: Path) -> set[str]:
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
    for package in ("agent", "replay"):
        for path in (ROOT / package).rglob("*.py"):
            rel = str(path.relative_to(ROOT))
            if "torch" in imports(path) and rel not in TORCH_OK:
                bad.append(rel)
    assert not bad, bad
