"""One rule per configuration value: its kind, its allowed range and the message when it is wrong.

A ``Field`` checks a value as read from TOML (or set by a sweep, a CLI option, a tuner) and
returns it in its stored form (float, int, bool, str, tuple of floats, tuple of rows), or
raises ``ValueError("plant.J_l must be > 0, got -0.2")`` naming the value's path. Kinds:

    number    a finite real; ``range`` e.g. "> 0", ">= 0", "in (0, 1)", "in [0, 1]" ("" = any)
    integer   an int (never a bool or 1.0) within ``range``
    bool      true or false
    choice    one of ``choices`` (strings)
    string    any string
    vector    ``n`` numbers, each checked by ``elem``; one number sets every entry (``broadcast``)
    matrix    n×n numbers given as one number, one row of n (every row) or n rows of n
    list      1 to ``n`` numbers checked by ``elem``
    rows      1 to ``n`` rows, column j checked by ``elem[j]`` (``note`` names the columns)
"""
from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any

import numpy as np

_SEQ = (list, tuple, np.ndarray)


@dataclasses.dataclass(frozen=True)
class Field:
    kind: str
    range: str = ""  # allowed interval of a number, integer or of each entry
    n: int = 0  # vector: length; matrix: n×n; list / rows: at most n entries
    elem: Any = None  # vector, matrix, list: rule of an entry; rows: rules of the columns
    choices: tuple = ()
    note: str = ""  # why the range is what it is (appended to the message)
    unit: str = ""
    doc: str = ""  # what it is, when the name does not say it
    funnel: bool = False  # a funnel field: tables of controllers without funnels of their own omit it
    stored: bool = True  # False: a runtime switch of the class, never in a preset file
    default: Any = None  # tables without a class behind them ([run.reference])
    broadcast: bool = True  # vector / matrix: a single number sets every entry

    def __post_init__(self):
        if self.kind not in _CHECK:
            raise TypeError(f"unknown Field kind {self.kind!r}; one of {list(_CHECK)}")
        _in_range(self.range, 0.0)  # a malformed range fails when the rule is written, not when used

    def check(self, where: str, v):
        """``v`` in its stored form, or ValueError naming ``where``, the value and what is allowed."""
        return _CHECK[self.kind](self, where, v)

    def element(self) -> "Field":
        """The rule of one index level (``anfc.k[0]``, ``anfc.lam[1]``, ``anfc.lam[1][2]``)."""
        if self.kind == "matrix":
            return Field("vector", n=self.n, elem=self.elem, broadcast=False)
        if self.kind == "vector":
            return self.elem
        raise ValueError(f"a {self.kind} takes no index")

    def shape(self) -> tuple:
        return {"vector": (self.n,), "matrix": (self.n, self.n)}.get(self.kind, ())

    def plain(self, v):
        """A stored value as plain Python (float, int, lists) for TOML and JSON; no checks."""
        if self.kind == "number":
            return float(v)
        if self.kind == "integer":
            return int(v)
        if self.kind in ("vector", "list"):
            return [float(x) for x in np.asarray(v, float).reshape(-1)]
        if self.kind in ("matrix", "rows"):
            return [[float(x) for x in row] for row in np.asarray(v, float)]
        return v


# ------------------------------------------------------------------------------ constructors

def number(range: str = "", unit: str = "", note: str = "", **kw) -> Field:
    return Field("number", range, unit=unit, note=note, **kw)


def integer(range: str = ">= 0", unit: str = "", **kw) -> Field:
    return Field("integer", range, unit=unit, **kw)


def flag(**kw) -> Field:
    return Field("bool", **kw)


def choice(choices, **kw) -> Field:
    return Field("choice", choices=tuple(choices), **kw)


def string(**kw) -> Field:
    return Field("string", **kw)


def vector(n: int, range: str = "", unit: str = "", note: str = "", **kw) -> Field:
    return Field("vector", n=n, elem=number(range, unit), unit=unit, note=note, **kw)


def matrix(n: int, range: str = "", unit: str = "", **kw) -> Field:
    return Field("matrix", n=n, elem=number(range, unit), unit=unit, **kw)


def numbers_list(n: int, range: str = "", unit: str = "", **kw) -> Field:
    return Field("list", n=n, elem=number(range, unit), unit=unit, **kw)


def rows(n: int, columns: tuple, note: str, **kw) -> Field:
    return Field("rows", n=n, elem=tuple(columns), note=note, **kw)


# ------------------------------------------------------------------------------ checks

def _show(v) -> str:
    if isinstance(v, np.ndarray):
        return str(v.tolist())
    if isinstance(v, np.generic):
        return repr(v.item())
    return repr(v)


def _in_range(rng: str, x) -> bool:
    if not rng:
        return True
    if rng.startswith("in "):
        lo_b, body, hi_b = rng[3], rng[4:-1], rng[-1]
        lo, hi = (float(s) for s in body.split(","))
        return (x > lo if lo_b == "(" else x >= lo) and (x < hi if hi_b == ")" else x <= hi)
    op, bound = rng.split()
    bound = float(bound)
    return {">": x > bound, ">=": x >= bound, "<": x < bound, "<=": x <= bound}[op]


def _is_number(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_))


def _scalar(v):
    return v.item() if isinstance(v, np.ndarray) and v.ndim == 0 else v


def _number(f: Field, where: str, v):
    v = _scalar(v)
    if not _is_number(v):
        raise ValueError(f"{where} must be a number{' ' + f.range if f.range else ''}, got {_show(v)}")
    x = float(v)
    if not math.isfinite(x):
        raise ValueError(f"{where} must be finite, got {_show(v)}")
    if not _in_range(f.range, x):
        raise ValueError(f"{where} must be {f.range}{f' ({f.note})' if f.note else ''}, got {_show(v)}")
    return x


def _integer(f: Field, where: str, v):
    v = _scalar(v)
    if not (isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_))) or not _in_range(f.range, v):
        raise ValueError(f"{where} must be an integer {f.range}{f' ({f.note})' if f.note else ''}, got {_show(v)}")
    return int(v)


def _bool(f: Field, where: str, v):
    if not isinstance(v, (bool, np.bool_)):
        raise ValueError(f"{where} must be true or false, got {_show(v)}")
    return bool(v)


def _choice(f: Field, where: str, v):
    if not isinstance(v, str) or v not in f.choices:
        raise ValueError(f"{where} must be one of {list(f.choices)}, got {_show(v)}")
    return v


def _string(f: Field, where: str, v):
    if not isinstance(v, str):
        raise ValueError(f"{where} must be a string, got {_show(v)}")
    return v


def _entries(f: Field, where: str, v) -> tuple:
    return tuple(f.elem.check(f"{where}[{i}]", x) for i, x in enumerate(v))


def _vector(f: Field, where: str, v):
    v = _scalar(v)
    if f.broadcast and _is_number(v):
        return (f.elem.check(where, v),) * f.n
    if not isinstance(v, _SEQ) or len(v) != f.n:
        what = f"a number or a list of {f.n} numbers" if f.broadcast else f"a list of {f.n} numbers"
        raise ValueError(f"{where} must be {what}{f' {f.note}' if f.note else ''}, got {_show(v)}")
    return _entries(f, where, v)


def _matrix(f: Field, where: str, v):
    row = Field("vector", n=f.n, elem=f.elem, broadcast=False)
    v = _scalar(v)
    if _is_number(v):
        return ((f.elem.check(where, v),) * f.n,) * f.n
    if isinstance(v, _SEQ) and len(v) == f.n and all(_is_number(_scalar(x)) for x in v):
        return (row.check(where, v),) * f.n
    if isinstance(v, _SEQ) and len(v) == f.n and all(isinstance(r, _SEQ) for r in v):
        return tuple(row.check(f"{where}[{i}]", r) for i, r in enumerate(v))
    raise ValueError(f"{where} must be a number, a list of {f.n} numbers (every row) or {f.n} rows of "
                     f"{f.n} numbers, got {_show(v)}")


def _list(f: Field, where: str, v):
    if not isinstance(v, _SEQ) or not 1 <= len(v) <= f.n:
        raise ValueError(f"{where} must be a list of 1 to {f.n} numbers, got {_show(v)}")
    return _entries(f, where, v)


def _rows(f: Field, where: str, v):
    w = len(f.elem)
    if not isinstance(v, _SEQ) or not 1 <= len(v) <= f.n or not all(isinstance(r, _SEQ) and len(r) == w for r in v):
        raise ValueError(f"{where} must be a list of 1 to {f.n} rows {f.note}, got {_show(v)}")
    return tuple(tuple(c.check(f"{where}[{i}][{j}]", x) for j, (c, x) in enumerate(zip(f.elem, r)))
                 for i, r in enumerate(v))


_CHECK = {"number": _number, "integer": _integer, "bool": _bool, "choice": _choice, "string": _string,
          "vector": _vector, "matrix": _matrix, "list": _list, "rows": _rows}


def check_keys(where: str, got, allowed, what: str = "preset") -> None:
    """ValueError naming the first key of ``got`` that is not in ``allowed``."""
    unknown = sorted(set(got) - set(allowed))
    if unknown:
        raise ValueError(f"unknown key {where}.{unknown[0]}{' in ' + what if what else ''}; "
                         f"allowed keys of [{where}]: {sorted(allowed)}")


def check_table(where: str, v) -> dict:
    if not isinstance(v, dict):
        raise ValueError(f"[{where}] must be a table, got {_show(v)}")
    return v


def check_names(what: str, noun: str, names, allowed) -> tuple:
    """A non-empty tuple of distinct names from ``allowed``, or ValueError saying which is wrong."""
    names = tuple(names)
    if not names:
        raise ValueError(f"{what}: give at least one of {list(allowed)}")
    for n in names:
        if n not in allowed:
            raise ValueError(f"unknown {noun} {n!r}; choose from {list(allowed)}")
    if len(set(names)) != len(names):
        raise ValueError(f"{what}: each {noun} at most once, got {list(names)}")
    return names
