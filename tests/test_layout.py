"""The layout (docs/index.md, "Layout"): imports point downward only, taichigran modules are imported at module
top, and nothing cites a file outside the repository."""
import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "taichigran"


def test_imports_point_downward():
    pytest.importorskip("importlinter", reason="import-linter not installed (pip install -e '.[test]')")
    run = subprocess.run([sys.executable, "-c", "import sys; from importlinter.cli import lint_imports; "
                          "sys.exit(lint_imports(config_filename='pyproject.toml'))"],
                         cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0 and "0 broken" in run.stdout, run.stdout[-2000:] + run.stderr[-2000:]


def test_no_function_level_package_imports():
    found = []
    for path in PACKAGE.rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for sub in ast.walk(node):
                    if isinstance(sub, ast.ImportFrom) and (sub.level or (sub.module or "").startswith("taichigran")):
                        found.append(f"{path.relative_to(ROOT)}:{sub.lineno}")
    assert not found, f"imports of taichigran modules inside functions: {found}"


def test_nothing_cites_files_outside_the_repository():
    cites = re.compile(r"PHYSICS\.md|MEASURED\.md|STYLE\.md|\.\./shared|paper\.md")
    hits = [f"{p.relative_to(ROOT)}:{k + 1}" for p in [*PACKAGE.rglob("*.py"), *(ROOT / "tests").glob("*.py"),
                                                       *ROOT.glob("*.md"), *(ROOT / "docs").glob("*.md")]
            if p.name != "test_layout.py"
            for k, line in enumerate(p.read_text().splitlines()) if cites.search(line)]
    assert not hits, f"citations of files outside the repository: {hits}"
