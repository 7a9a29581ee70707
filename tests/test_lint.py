"""Lint and types as part of the suite, so the README's test command (and ``.ci/run``) runs them.

* ``ruff check .``: the rule families and limits in ``pyproject.toml`` ([tool.ruff]: pyflakes,
  pycodestyle, bugbear, pyupgrade, simplify, complexity <= 15, import order), over the whole tree.
* ``mypy`` over the packages and modules that are type-clean today (``TYPED_PACKAGES``): the
  control core, the config loaders, the shared models, the MAVLink wire layer, the metrics,
  and the simulator's bridge with its autopilot, links, vehicle, scenarios and truth log,
  with everything they import. The rest of the tree is configured in
  ``[tool.mypy]`` and checked by ``mypy`` with no arguments, but not clean yet (issue 14);
  a package joins the list here when it is.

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
TYPED_PACKAGES = ("sanm_companion/core", "sanm_companion/config", "sanm_companion/common", "sanm_companion/mavlink",
                  "sanm_companion/metrics.py", "sim_bridge/bridge.py", "sim_bridge/autopilot", "sim_bridge/link",
                  "sim_bridge/vehicle", "sim_bridge/scenario.py", "sim_bridge/sim_setup.py", "sim_bridge/truth_log.py")


def _tool(name: str) -> None:
    if importlib.util.find_spec(name) is None:
        pytest.skip(f"{name} is not installed (it comes with the 'test' extra: pip install -e '.[test]')")


def test_ruff_is_clean():
    _tool("ruff")
    r = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "."], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]


def test_mypy_is_clean_on_the_typed_packages(tmp_path):
    _tool("mypy")
    r = subprocess.run([sys.executable, "-m", "mypy", "--cache-dir", str(tmp_path / "mypy"), *TYPED_PACKAGES],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]
