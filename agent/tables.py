"""TOML tables, read with one-line errors and written back: scenarios and fault plans.

:class:`TableReader` gives typed access to one table of a document and remembers which keys
were read, so that anything left over is reported as an unknown key. Every problem is raised
as one line ``file: table.field: problem`` of the caller's error class (a scenario's or a
fault plan's). :func:`dumps_toml` writes the TOML-shaped data both readers accept.
"""

from __future__ import annotations

import math
from typing import Callable


def checked_number(value: object, fail: Callable[[str], Exception], low: float | None = None,
                   high: float | None = None, positive: bool = False) -> float:
    """``value`` (a TOML number) as a finite float within the bounds; otherwise the
    exception ``fail(problem)`` is raised, the problem said as ``must be > 0, got -1``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise fail(f"expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise fail(f"must be finite, got {value}")
    if positive and not value > 0:
        raise fail(f"must be > 0, got {value:g}")
    if low is not None and value < low:
        raise fail(f"must be >= {low:g}, got {value:g}")
    if high is not None and value > high:
        raise fail(f"must be <= {high:g}, got {value:g}")
    return value


class TableReader:
    """Typed access to one TOML table (``data``, at ``where`` in file ``source``).

    Parameters
    ----------
    data : dict
        The table as :mod:`tomllib` returns it.
    where : str
        Its dotted name in the document (``""``: the top level).
    source : str
        The file (or label) errors name first.
    error : type
        The exception class of every problem (one-line message).
    """

    def __init__(self, data: dict, where: str, source: str, error: type[Exception] = ValueError):
        self.data, self.where, self.source, self.error = data, where, source, error
        self.used: set[str] = set()

    def child(self, data: dict, where: str) -> "TableReader":
        """A reader of the same kind for a nested table."""
        return type(self)(data, where, self.source, self.error)

    def path(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key: str | None, problem: str) -> Exception:
        name = self.path(key) if key else (self.where or "<top>")
        return self.error(f"{self.source}: {name}: {problem}")

    def has(self, key: str) -> bool:
        return key in self.data

    def get(self, key: str, default=None):
        """The raw value (``default`` when absent); the key counts as read."""
        self.used.add(key)
        return self.data.get(key, default)

    def number(self, key: str, default: float | None = None, *, low: float | None = None,
               high: float | None = None, positive: bool = False) -> float:
        if key not in self.data:
            if default is None:
                raise self.fail(key, "missing")
            return default
        return self.checked(key, self.get(key), low, high, positive)

    def optional_number(self, key: str, *, positive: bool = False) -> float | None:
        return self.number(key, positive=positive) if key in self.data else None

    def checked(self, key: str, value: object, low: float | None = None, high: float | None = None,
                positive: bool = False) -> float:
        """:func:`checked_number` with the problem said at ``key`` of this table."""
        return checked_number(value, lambda problem: self.fail(key, problem), low, high, positive)

    def integer(self, key: str, default: int | None = None, low: int | None = None) -> int:
        if key not in self.data:
            if default is None:
                raise self.fail(key, "missing")
            return default
        value = self.get(key)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"expected an integer, got {value!r}")
        if low is not None and value < low:
            raise self.fail(key, f"must be >= {low}, got {value}")
        return value

    def string(self, key: str, default: str | None = None, choices: tuple[str, ...] | None = None) -> str:
        if key not in self.data:
            if default is None:
                raise self.fail(key, "missing")
            return default
        value = self.get(key)
        if not isinstance(value, str):
            raise self.fail(key, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.fail(key, f"{value!r} is not one of {', '.join(choices)}")
        return value

    def boolean(self, key: str, default: bool) -> bool:
        if key not in self.data:
            return default
        value = self.get(key)
        if not isinstance(value, bool):
            raise self.fail(key, f"expected true or false, got {value!r}")
        return value

    def table(self, key: str, required: bool = True, expected: str = "a table") -> "TableReader":
        """The nested table ``key`` (an empty one when absent and not ``required``);
        ``expected`` says what it should look like when it is no table."""
        if key not in self.data:
            if required:
                raise self.fail(key, "missing table")
            return self.child({}, self.path(key))
        value = self.get(key)
        if not isinstance(value, dict):
            raise self.fail(key, f"expected {expected}, got {value!r}")
        return self.child(value, self.path(key))

    def tables(self, key: str) -> list["TableReader"]:
        """The array of tables ``[[key]]`` (empty when absent)."""
        value = self.get(key, [])
        if not isinstance(value, list) or any(not isinstance(v, dict) for v in value):
            raise self.fail(key, f"expected [[{self.path(key)}]] tables")
        return [self.child(v, f"{self.path(key)}[{i}]") for i, v in enumerate(value)]

    def pair(self, key: str) -> tuple[float, float]:
        value = self.get(key)
        ok = isinstance(value, list) and len(value) == 2
        if not ok or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in value):
            raise self.fail(key, f"expected [x, y], two finite numbers, got {value!r}")
        return float(value[0]), float(value[1])

    def matrix(self, key: str, columns: int, rows: int | None = None):
        """A non-empty list of ``columns``-number rows as a float array (rows, columns)."""
        import numpy as np  # here: the agent process reads no matrices and holds no numpy

        value = self.get(key)
        if value is None:
            raise self.fail(key, "missing")
        if not isinstance(value, list) or not value:
            raise self.fail(key, f"expected a non-empty list of {columns}-element lists")
        for r, row in enumerate(value):
            ok = isinstance(row, list) and len(row) == columns
            if not ok or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in row):
                raise self.fail(f"{key}[{r}]", f"expected {columns} numbers, got {row!r}")
            if not all(math.isfinite(x) for x in row):
                raise self.fail(f"{key}[{r}]", f"must be finite, got {row!r}")
        if rows is not None and len(value) != rows:
            raise self.fail(key, f"expected {rows} rows (one per agent), got {len(value)}")
        return np.array(value, dtype=float)

    def ids(self, key: str, n: int | None, low: int = 1, unique: bool = False) -> list[int]:
        """A list of agent ids in ``low..n`` (``n`` None: not bounded above); the world is id 0."""
        if key not in self.data:
            raise self.fail(key, "missing")
        value = self.get(key)
        if not isinstance(value, list) or any(isinstance(x, bool) or not isinstance(x, int) for x in value):
            raise self.fail(key, f"expected a list of agent ids, got {value!r}")
        for x in value:
            if x < low or (n is not None and x > n):
                raise self.fail(key, f"agent id {x} out of range {low}..{n if n is not None else 'n'}")
        if unique and len(set(value)) != len(value):
            raise self.fail(key, f"repeated agent id in {value}")
        return value

    def reject_unknown(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.fail(unknown[0], "unknown key")


# --------------------------------------------------------------------------------------
# Writing


def dumps_toml(data: dict) -> str:
    """TOML-shaped ``data`` as a document: top-level values, then one ``[table]`` per dict;
    inside a table, lists of dicts become ``[[table.key]]`` arrays of tables (after the
    table's other values) and other dicts inline tables."""
    lines = [f"{_key(k)} = {toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for name, table in data.items():
        if not isinstance(table, dict):
            continue
        lines.append(f"\n[{name}]")
        lines.extend(f"{_key(k)} = {toml_value(v)}" for k, v in table.items() if not _is_table_list(v))
        for key, entries in table.items():
            if _is_table_list(entries):
                for entry in entries:
                    lines.append(f"\n[[{name}.{key}]]")
                    lines.extend(f"{_key(k)} = {toml_value(v)}" for k, v in entry.items())
    return "\n".join(lines).lstrip("\n") + "\n"  # a document of tables only starts with one


def toml_value(v) -> str:
    """One TOML value (scalars, lists, inline tables)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(float(v))  # inf and nan as TOML spells them
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {v!r} as TOML")


def _is_table_list(value) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def _key(k: str) -> str:
    return k if k.replace("_", "").isalnum() else toml_value(k)
