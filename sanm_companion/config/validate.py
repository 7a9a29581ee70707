"""Reading and validating TOML configuration tables.

Every loader in the project goes through :class:`Table`, so every refusal names the
file and the dotted key at fault, and unknown keys are refused rather than ignored
(a misspelt ``mass_kg`` must not silently fall back to a default).

Usage::

    t = Table.load(path)                    # ConfigError if the file is missing or not TOML
    v = t.section("vehicle")
    mass = v.float("mass_kg", lo=0.0, lo_open=True)
    J = v.vector("inertia_kg_m2", 3, lo=0.0, lo_open=True)
    v.done()                                # ConfigError on any key not read
"""

from __future__ import annotations

import builtins
import math
import os
import stat
import sys
from collections.abc import Iterable, Sequence
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib as _toml
else:  # pragma: no cover - Python 3.10
    import tomli as _toml

import numpy as np

__all__ = ["ConfigError", "Table"]

_MISSING = object()

MAX_FILE_BYTES = 1 << 20
"""Largest configuration file read, bytes (the shipped ones are a few kB)."""

MAX_DEPTH = 8
"""Deepest nesting of tables and arrays accepted (the formats use at most 4)."""


def _depth(x, level: int = 0) -> int:
    """Nesting depth of parsed TOML (tables and arrays), stopping early past MAX_DEPTH."""
    if level > MAX_DEPTH:
        return level
    if isinstance(x, dict):
        return max((_depth(v, level + 1) for v in x.values()), default=level + 1)
    if isinstance(x, list):
        return max((_depth(v, level + 1) for v in x), default=level + 1)
    return level


class ConfigError(ValueError):
    """A configuration file or value was refused.

    Attributes:
        file: path of the file at fault (or ``"<dict>"`` for in-memory tables).
        key: dotted key at fault, or ``""`` for the whole file.
    """

    def __init__(self, file: str, key: str, message: str):
        self.file = str(file)
        self.key = key
        where = f"{self.file}: {key}" if key else self.file
        super().__init__(f"{where}: {message}")


class Table:
    """A view on one TOML table that records which keys were read.

    Args:
        data: the parsed table.
        file: file name used in error messages.
        prefix: dotted path of this table inside the file ("" at top level).
    """

    def __init__(self, data: dict, file: str = "<dict>", prefix: str = ""):
        if not isinstance(data, dict):
            raise ConfigError(file, prefix, f"expected a table, got {type(data).__name__}")
        self.data = data
        self.file = str(file)
        self.prefix = prefix
        self._read: set[str] = set()

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, path: str | os.PathLike) -> Table:
        """Parse a TOML file; refuse a missing, unreadable or malformed file by name."""
        path = os.fspath(path)
        try:
            st = os.stat(path)
            if stat.S_ISDIR(st.st_mode):
                raise IsADirectoryError(path)
            if not stat.S_ISREG(st.st_mode):   # a FIFO or a device would block or never end
                raise ConfigError(path, "", "not a regular file (a FIFO, socket or device), expected a "
                                  "TOML file")
            if st.st_size > MAX_FILE_BYTES:
                raise ConfigError(path, "", f"{st.st_size} bytes, larger than any configuration file "
                                  f"({MAX_FILE_BYTES} bytes at most)")
            with open(path, "rb") as fh:
                data = _toml.load(fh)
        except FileNotFoundError:
            raise ConfigError(path, "", "file not found") from None
        except IsADirectoryError:
            raise ConfigError(path, "", "is a directory, expected a TOML file") from None
        except PermissionError:
            raise ConfigError(path, "", "permission denied") from None
        except _toml.TOMLDecodeError as exc:
            raise ConfigError(path, "", f"not valid TOML: {exc}") from None
        except UnicodeDecodeError as exc:
            raise ConfigError(path, "", f"not valid UTF-8 text: {exc}") from None
        except RecursionError:
            raise ConfigError(path, "", "not valid TOML: nested too deeply") from None
        except OSError as exc:
            raise ConfigError(path, "", f"cannot read: {exc.strerror or exc}") from None
        depth = _depth(data)
        if depth > MAX_DEPTH:
            raise ConfigError(path, "", f"nested {depth} levels deep, more than any configuration file "
                              f"({MAX_DEPTH} at most)")
        return cls(data, path)

    # ------------------------------------------------------------------ helpers
    def key_path(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(self.file, self.key_path(key) if key else self.prefix, message)

    def has(self, key: str) -> bool:
        return key in self.data

    def _get(self, key: str, default: Any) -> Any:
        self._read.add(key)
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise self.error(key, "required key is missing")
        return default

    def done(self) -> None:
        """Refuse any key of this table that no accessor read."""
        unknown = sorted(set(self.data) - self._read)
        if unknown:
            raise self.error(unknown[0], f"unknown key (known keys: {', '.join(sorted(self._read)) or 'none'})")

    # ------------------------------------------------------------------ accessors
    def section(self, key: str, default: Any = _MISSING) -> Table:
        """A sub-table; ``default={}`` makes it optional."""
        value = self._get(key, default)
        if not isinstance(value, dict):
            raise self.error(key, f"expected a table, got {type(value).__name__}")
        return Table(value, self.file, self.key_path(key))

    def sections(self, key: str, default: Any = _MISSING) -> list[Table]:
        """An array of tables (``[[key]]``); ``default=[]`` makes it optional."""
        value = self._get(key, default)
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.error(key, "expected an array of tables ([[...]])")
        return [Table(v, self.file, f"{self.key_path(key)}[{i}]") for i, v in enumerate(value)]

    def float(self, key: str, default: Any = _MISSING, *, lo: float | None = None,
              hi: float | None = None, lo_open: bool = False, hi_open: bool = False) -> float:
        """A finite real number (TOML int or float) inside the given range."""
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"expected a number, got {type(value).__name__} {value!r}")
        value = float(value)
        _check_range(self, key, value, lo, hi, lo_open, hi_open)
        return value

    def int(self, key: str, default: Any = _MISSING, *, lo: int | None = None,
            hi: int | None = None) -> int:
        value = self._get(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"expected an integer, got {type(value).__name__} {value!r}")
        _check_range(self, key, float(value), lo, hi, False, False)
        return int(value)

    def bool(self, key: str, default: Any = _MISSING) -> bool:
        value = self._get(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"expected true or false, got {value!r}")
        return value

    def str(self, key: str, default: Any = _MISSING, *, choices: Iterable[str] | None = None) -> str:
        value = self._get(key, default)
        if not isinstance(value, str):
            raise self.error(key, f"expected a string, got {type(value).__name__} {value!r}")
        if choices is not None:
            choices = list(choices)
            if value not in choices:
                raise self.error(key, f"{value!r} is not one of {', '.join(map(repr, choices))}")
        return value

    # below, str/int/float/bool in annotations would name the methods above: builtins. spelled out
    def vector(self, key: builtins.str, n: builtins.int | None, default: Any = _MISSING, *,
               lo: builtins.float | None = None, hi: builtins.float | None = None, lo_open: builtins.bool = False,
               hi_open: builtins.bool = False) -> np.ndarray:
        """A list of ``n`` finite numbers (any length if ``n`` is None), as float64 array."""
        value = self._get(key, default)
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not isinstance(value, (list, tuple)):
            raise self.error(key, f"expected a list of numbers, got {type(value).__name__}")
        if n is not None and len(value) != n:
            raise self.error(key, f"expected {n} numbers, got {len(value)}")
        out = np.empty(len(value))
        for i, item in enumerate(value):
            if isinstance(item, bool) or not isinstance(item, (int, float)):
                raise self.error(key, f"element {i} is not a number: {item!r}")
            out[i] = float(item)
            _check_range(self, f"{key}[{i}]", out[i], lo, hi, lo_open, hi_open)
        return out

    def matrix(self, key: builtins.str, shape: Sequence[builtins.int | None], default: Any = _MISSING) -> np.ndarray:
        """A list of equal-length number lists, as a float64 2-D array of ``shape``."""
        value = self._get(key, default)
        if not isinstance(value, (list, tuple)) or not all(isinstance(r, (list, tuple)) for r in value):
            raise self.error(key, "expected a list of lists of numbers")
        rows, cols = shape
        if rows is not None and len(value) != rows:
            raise self.error(key, f"expected {rows} rows, got {len(value)}")
        widths = {len(r) for r in value}
        if len(widths) > 1 or (cols is not None and widths and widths != {cols}):
            raise self.error(key, f"expected rows of {cols if cols is not None else 'equal'} numbers")
        out = np.empty((len(value), widths.pop() if widths else 0))
        for i, row in enumerate(value):
            for k, item in enumerate(row):
                if isinstance(item, bool) or not isinstance(item, (int, float)) or not math.isfinite(item):
                    raise self.error(key, f"element [{i}][{k}] is not a finite number: {item!r}")
                out[i, k] = float(item)
        return out

    def raw(self, key: builtins.str, default: Any = _MISSING) -> Any:
        """The value as parsed, for keys whose type depends on another key."""
        return self._get(key, default)


def _check_range(t: Table, key: str, value: float, lo, hi, lo_open: bool, hi_open: bool) -> None:
    if not math.isfinite(value):
        raise t.error(key, f"must be finite, got {value!r}")
    if lo is not None and (value < lo or (lo_open and value == lo)):
        raise t.error(key, f"must be {'>' if lo_open else '>='} {lo}, got {value!r}")
    if hi is not None and (value > hi or (hi_open and value == hi)):
        raise t.error(key, f"must be {'<' if hi_open else '<='} {hi}, got {value!r}")
