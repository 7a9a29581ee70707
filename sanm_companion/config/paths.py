"""Where the built-in configuration files live, in a checkout and in an installed wheel.

The top-level ``configs/`` folder is shipped as the package ``sanm_companion.configs``
(see pyproject.toml), so the same lookup works from the repository and from a wheel.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["configs_dir", "resolve_config"]


def configs_dir() -> Path:
    """The folder holding ``vehicles/``, ``controllers/``, ``scenarios/`` and ``suites/``."""
    try:
        import sanm_companion.configs as pkg  # installed wheel or editable install

        return Path(pkg.__file__).resolve().parent
    except ModuleNotFoundError:  # running from a checkout without installing
        return Path(__file__).resolve().parents[2] / "configs"


def resolve_config(name_or_path: str | os.PathLike, kind: str, relative_to: Path | None = None) -> Path:
    """Find a config file given a path or a built-in name.

    Args:
        name_or_path: an existing path, a path relative to ``relative_to``, or the stem of a
            built-in file (``"iris"`` -> ``configs/vehicles/iris.toml``).
        kind: built-in folder to search: ``"vehicles"``, ``"controllers"``, ``"scenarios"``
            or ``"suites"``.
        relative_to: folder of the file that named this one (relative references).

    Returns the path; existence of a built-in name is checked, of a path it is left to the
    loader so that its error names the file.
    """
    p = Path(name_or_path)
    if p.suffix == ".toml" or os.sep in str(name_or_path) or "/" in str(name_or_path):
        if not p.is_absolute() and relative_to is not None and (relative_to / p).exists():
            return relative_to / p
        if not p.is_absolute() and not p.exists():
            builtin = configs_dir() / kind / p.name
            if builtin.exists() and p.parent in (Path("."), Path(kind), Path("configs") / kind):
                return builtin
        return p
    return configs_dir() / kind / f"{name_or_path}.toml"
