"""The package's layering: no import cycles (scripts/import-cycles.py)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "import-cycles.py"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True,
                          text=True, cwd=ROOT)


def test_no_import_cycles_in_the_project():
    r = run()
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 import cycle(s) not allowed" in r.stdout


def test_the_check_finds_a_cycle(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from . import b\n")
    (pkg / "b.py").write_text("def f():\n    from .a import x\n")
    r = run("--root", str(tmp_path), "pkg")
    assert r.returncode == 1
    assert "pkg.b -> pkg.a (deferred)" in r.stdout
