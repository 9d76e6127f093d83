"""The layer rules of docs/architecture.md, checked on every import statement of the source tree.

factors/      imports nothing from app
app/core/     imports no family and nothing above it
app/<family>/ imports only app.core, factors and itself
app/cli.py    is imported by nothing (the console script is its only user)
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FAMILIES = ("planar", "rgbd", "vislam")


def _modules() -> list[tuple[str, Path]]:
    out = []
    for top in ("app", "factors"):
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out.append((".".join(parts), path))
    return out


def _imports(path: Path, module: str) -> list[tuple[int, str]]:
    """Every imported module name (absolute; relative imports resolved against ``module``)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = module.split(".") if is_pkg else module.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([base] if base else []))
            found.append((node.lineno, base))
            # ``from app.x import y`` may import the submodule app.x.y
            found.extend((node.lineno, f"{base}.{a.name}") for a in node.names if a.name != "*")
    return found


def _layer(module: str) -> str:
    parts = module.split(".")
    if parts[0] == "factors":
        return "factors"
    if len(parts) > 1 and parts[1] == "core":
        return "core"
    if len(parts) > 1 and parts[1] in FAMILIES:
        return parts[1]
    return "top"


MODULES = _modules()


def _violations(modules: list[tuple[str, Path]]) -> list[str]:
    known = {m for m, _ in modules}
    bad = []
    for module, path in modules:
        layer = _layer(module)
        for lineno, name in _imports(path, module):
            if not (name.startswith("app") or name.startswith("factors")):
                continue
            if name not in known and not name.split(".")[0] in ("app", "factors"):
                continue
            if name not in known:
                # ``from app.core.errors import ConfigError`` also yields app.core.errors.ConfigError
                name = name.rsplit(".", 1)[0]
                if name not in known:
                    continue
            target = _layer(name)
            where = f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}:{lineno} imports {name}"
            if name == "app.cli":
                bad.append(where + " (only the console script may import app.cli)")
            elif layer == "factors" and target != "factors":
                bad.append(where + " (factors imports nothing from app)")
            elif layer == "core" and target not in ("core", "factors") and name != "app":
                bad.append(where + " (core imports no family and nothing above it)")
            elif layer in FAMILIES and target not in ("core", "factors", layer) and name != "app":
                bad.append(where + f" (family {layer} imports only app.core, factors and itself)")
    return bad


def test_layer_rules_hold_for_every_import():
    assert _violations(MODULES) == []


def test_rule_checker_sees_a_violation(tmp_path):
    """Control: a family module importing another family is reported (the checker can fail)."""
    fake = tmp_path / "app" / "planar" / "fake.py"
    fake.parent.mkdir(parents=True)
    fake.write_text("from app.rgbd.frontend.tracker import DirectVO\nimport app.cli\n")
    bad = _violations(MODULES + [("app.planar.fake", fake)])
    assert any("fake.py:1" in b and "family planar" in b for b in bad)
    assert any("fake.py:2" in b and "app.cli" in b for b in bad)


@pytest.mark.parametrize("layer_dir", ["app/core", "app/planar", "app/rgbd", "app/vislam", "factors"])
def test_no_dynamic_imports_below_the_top_layer(layer_dir):
    """Classes are never swapped by importlib (e.g. from an environment variable) inside families or core."""
    offenders = [str(p.relative_to(ROOT)) for p in (ROOT / layer_dir).rglob("*.py")
                 if "importlib" in p.read_text()]
    assert offenders == []
