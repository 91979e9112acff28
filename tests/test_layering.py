"""The packages stack: core at the bottom, drivers and vision on it, rover (the daemon and the upload)
on top, tools (command lines) and bench above everything. A package never imports one above it:
read from the source itself, every import statement, top-level or inside a function."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# package -> the packages it must never import
FORBIDDEN = {
    "core": {"drivers", "vision", "rover", "tools", "bench"},
    "drivers": {"rover", "tools", "bench"},
    "vision": {"rover", "tools", "bench"},
    "rover": {"tools", "bench"},
}


def imported_tops(path: Path) -> set[tuple[str, int]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {(a.name.split(".")[0], node.lineno) for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add((node.module.split(".")[0], node.lineno))
    return out


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_a_package_never_imports_one_above_it(package):
    bad = [f"{p.relative_to(ROOT)}:{line} imports {top}"
           for p in sorted((ROOT / package).rglob("*.py"))
           for top, line in sorted(imported_tops(p)) if top in FORBIDDEN[package]]
    assert not bad, "\n".join(bad)


def test_the_checker_sees_an_import_inside_a_function(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def f():\n    from tools.hfr import main\n    import bench.bench_hfr\n")
    assert {t for t, _ in imported_tops(f)} == {"tools", "bench"}
