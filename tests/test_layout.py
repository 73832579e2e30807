"""The code's shape: no import cycles, small modules, the library never imports the CLI, and
the studio's training runner works without viser."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from import_graph import find_cycles, import_graph

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 600


def test_no_import_cycles_counting_function_level_and_type_checking_imports():
    graph = import_graph(ROOT)
    assert len(graph) > 40  # the scan found the package
    assert find_cycles(graph) == []


def test_a_planted_cycle_is_found(tmp_path):
    pkg = tmp_path / "studio"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from studio.b import g\n")
    (pkg / "b.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import studio.a\n")
    assert find_cycles(import_graph(tmp_path)) != []


def test_only_the_entry_point_imports_the_cli():
    graph = import_graph(ROOT)
    users = sorted(m for m, deps in graph.items() if "studio.cli" in deps)
    assert users == ["studio.__main__"]


def test_no_module_over_600_lines():
    sizes = {str(f.relative_to(ROOT)): len(f.read_text().splitlines()) for f in (ROOT / "studio").rglob("*.py")}
    assert {f: n for f, n in sizes.items() if n > MAX_LINES} == {}


def test_the_runner_and_run_folders_load_without_viser():
    code = (
        "import sys; import studio.ui.runner, studio.runfolder, studio.evaluation, studio.ui.inspect; "
        "print('viser' in sys.modules, 'studio.nds.session' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.split()[0] == "False"
    code = "import sys; import studio.runfolder, studio.evaluation; print('studio.nds.session' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "False"  # scoring and run folders do not load the training loop
