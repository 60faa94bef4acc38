"""Named parameter sets (``paper``, ``default``, ...) and their TOML form.

A preset (``spec.Preset``) holds everything a run needs. Files are read with the standard
library (tomllib) and checked by the one schema (``schema.py``: unknown keys, kinds and ranges
are errors naming the field); they are written with tomli-w, atomically.
"""
from __future__ import annotations

import os
import re
import tomllib

import tomli_w

from .. import files
from . import schema
from .spec import DSCSpec, ESNSpec, Preset, SensorSpec
from .builtins import BUILTIN


def names() -> list[str]:
    return sorted(BUILTIN)


def get(name: str) -> Preset:
    try:
        return BUILTIN[name]()
    except (KeyError, TypeError):
        raise ValueError(f"unknown preset {name!r}; choose one of {names()} or give a .toml path") from None


def _is_path(name: str) -> bool:
    return name.endswith(".toml") or os.path.sep in name or os.path.exists(name)


def load(name_or_path: str) -> Preset:
    """A built-in preset by name, or a preset TOML file by path."""
    if name_or_path in BUILTIN or not _is_path(name_or_path):
        return get(name_or_path)
    return from_toml_file(name_or_path)


def _base(name: str, origin: str | None, chain: tuple) -> Preset:
    """The preset a ``base`` key names: a built-in name, or a preset file, relative to the
    folder of the file that includes it (``origin``; the working folder without one)."""
    if name in BUILTIN:
        return get(name)
    path = name if origin is None or os.path.isabs(name) else os.path.join(os.path.dirname(origin), name)
    if not (name.endswith(".toml") or os.path.sep in name or os.path.exists(path)):
        raise ValueError(f"base: unknown preset {name!r}; choose one of {names()} or give a .toml path")
    if os.path.realpath(path) in chain:
        cycle = [*chain[chain.index(os.path.realpath(path)):], os.path.realpath(path)]
        raise ValueError(f"base: preset files include each other in a cycle: {' -> '.join(cycle)}")
    try:
        return from_toml_file(path, _chain=chain)
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith("base: preset files include") else f"base {name!r}: {msg}") from None


def from_dict(d: dict, base: Preset | None = None, origin: str | None = None, _chain: tuple = ()) -> Preset:
    """Build and validate a preset; missing keys are taken from ``base`` (default: the preset
    that ``d["base"]`` names, else ``default``). ``base`` in ``d`` is a built-in name or the
    path of a preset file, relative to ``origin`` (the file ``d`` was read from); files that
    include each other in a cycle are refused."""
    schema.check_table("preset", d)
    if "base" in d:
        base = _base(schema.TOP["base"].check("base", d["base"]), origin, _chain)
    return schema.parse_preset(d, base or get("default"))


def to_dict(p: Preset) -> dict:
    """Plain Python values of every table (what the TOML file and JSON records hold)."""
    return schema.to_dict(p)


def from_toml(text: str, source: str = "<string>", _chain: tuple = ()) -> Preset:
    """A preset from TOML text; ``source`` names it in messages and, when it is a file's path,
    is the folder a relative ``base`` file is found in."""
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{source}: not valid TOML: {exc}") from None
    return from_dict(d, origin=None if source.startswith("<") else source, _chain=_chain)


def from_toml_file(path: str, _chain: tuple = ()) -> Preset:
    return from_toml(files.read_text(path, "preset file"), path, (*_chain, os.path.realpath(path)))


# tomli-w writes every array one entry per line; arrays of numbers (and of such arrays) are put
# back on one line. An entry is a number or an inline array of numbers, so no string is touched.
_ITEM = r"(?:[-+]?(?:inf|nan|[0-9][0-9_.eE+-]*)|\[[-+0-9_.eEinfa, ]*\])"
_ARRAY = re.compile(rf"\[\n((?:[ ]*{_ITEM},\n)+)[ ]*\]")


def _inline(m: re.Match) -> str:
    return "[" + ", ".join(line.strip()[:-1] for line in m.group(1).splitlines()) + "]"


def to_toml(p: Preset) -> str:
    """The preset as a TOML document; identical λ rows (one value for every stage) collapse to one row."""
    d = to_dict(p)
    for section, rules in schema.SECTIONS.items():
        for name, f in rules.items():
            v = d[section][name]
            if f.kind == "matrix" and all(row == v[0] for row in v):
                d[section][name] = v[0]
    text = tomli_w.dumps(d)
    while True:
        text, n = _ARRAY.subn(_inline, text)
        if not n:
            return text


def save(p: Preset, path: str) -> None:
    """Write atomically (temp file + rename)."""
    files.write_text(path, to_toml(p))


__all__ = ["DSCSpec", "ESNSpec", "Preset", "SensorSpec", "from_dict", "from_toml", "from_toml_file", "get",
           "load", "names", "save", "to_dict", "to_toml"]
