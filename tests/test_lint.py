"""Lint and types as part of the suite, so the README's test command (and ``.ci/run``) runs them.

* ``ruff check .``: the rule families and limits in ``pyproject.toml`` ([tool.ruff]: pyflakes,
  pycodestyle, bugbear, pyupgrade, simplify, complexity <= 15, import order), over the whole tree.
* ``mypy`` with no arguments: the whole tree as ``[tool.mypy]`` configures it (the two
  packages, the tests, the benches and the configs), with no file excluded.

Both tools come with the ``test`` extra, pinned; without them (a bare ``pip install -e .``)
these tests skip, saying so.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tool(name: str) -> None:
    if importlib.util.find_spec(name) is None:
        pytest.skip(f"{name} is not installed (it comes with the 'test' extra: pip install -e '.[test]')")


def test_ruff_is_clean():
    _tool("ruff")
    r = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "."], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]


def test_mypy_is_clean(tmp_path):
    _tool("mypy")
    r = subprocess.run([sys.executable, "-m", "mypy", "--cache-dir", str(tmp_path / "mypy")],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]
