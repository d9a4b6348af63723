"""``benchmarks/*.py`` import the package (installed, or ``PYTHONPATH=.`` as on the device machine
after ``source /tmp/twins-env.sh``) and never edit ``sys.path``: a script that put its own tree
first would shadow the copy a device job runs from."""

from __future__ import annotations

import ast
import subprocess
import sys

from _bench import BENCHMARKS, script_env


def _edits_sys_path(node: ast.AST) -> bool:
    """``sys.path.insert(...)`` / ``.append`` / ``.extend``, or an assignment to ``sys.path``."""
    def is_sys_path(n: ast.AST) -> bool:
        return (isinstance(n, ast.Attribute) and n.attr == "path" and isinstance(n.value, ast.Name)
                and n.value.id == "sys")
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
        return is_sys_path(node.func.value) and node.func.attr in ("insert", "append", "extend")
    if isinstance(node, (ast.Assign, ast.AugAssign)):
        targets = node.targets if isinstance(node, ast.Assign) else [node.target]
        return any(is_sys_path(t) for t in targets)
    return False


def test_no_benchmark_script_edits_sys_path():
    found = [f"{p.name}:{n.lineno}" for p in sorted(BENCHMARKS.glob("*.py"))
             for n in ast.walk(ast.parse(p.read_text())) if _edits_sys_path(n)]
    assert found == []
    assert _edits_sys_path(ast.parse("sys.path.insert(0, 'x')").body[0].value)  # the check sees one


def test_a_script_runs_from_elsewhere_with_the_package_on_pythonpath(tmp_path):
    """``python3 benchmarks/x.py`` puts benchmarks/ first on sys.path, not the tree: the package
    comes from PYTHONPATH (or the install). compile_time.py imports it at the top, without torch."""
    res = subprocess.run([sys.executable, str(BENCHMARKS / "compile_time.py"), "--help"], cwd=tmp_path,
                         env=script_env(), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "usage" in res.stdout, res.stderr
