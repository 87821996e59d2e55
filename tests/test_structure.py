"""Module boundaries that keep the library one-way: checked on the source itself."""

import ast
from pathlib import Path

ROOT = Path(__file__).parent.parent


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def test_minari_is_reached_only_through_oppo_sb_minari_io():
    sources = [p for folder in ("oppo_sb", "envs", "cli") for p in (ROOT / folder).rglob("*.py")]
    sources.append(ROOT / "benchmarks" / "harness.py")  # d3rlpy_baselines.py runs apart
    users = [p.relative_to(ROOT).as_posix() for p in sources
             if any(m == "minari" or m.startswith("minari.") for m in imported_modules(p))]
    assert users == ["oppo_sb/minari_io.py"]


def test_the_library_never_imports_the_envs_package():
    offenders = [p.name for p in (ROOT / "oppo_sb").glob("*.py")
                 if any(m.startswith("oppo_sb.envs") for m in imported_modules(p))]
    assert offenders == []
