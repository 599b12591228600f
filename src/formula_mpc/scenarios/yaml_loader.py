"""A safe YAML loader that reads numbers and booleans as YAML 1.2 does, refusing the
YAML 1.1 readings that surprise.

PyYAML implements YAML 1.1: ``safe_load`` reads ``010`` as 8 (octal), ``1:30`` as 90
(base 60), ``1_000`` as 1000, ``yes``/``on`` as true, and ``1e3`` as a string. This loader
is :class:`yaml.SafeLoader` (no Python objects, no arbitrary tags: only plain data) with
the implicit resolvers of the YAML 1.2 core schema for numbers, booleans and null:

* integers ``[-+]?[0-9]+`` (decimal), ``0o17`` (octal), ``0x1F`` (hex);
* floats ``[-+]?(.5 | 1. | 1.5)([eE][-+]?[0-9]+)?`` and ``1e3``, ``.inf``, ``-.inf``,
  ``.nan`` (also ``inf``, ``nan`` in any case, so that NaN is named as NaN);
* ``true``/``false`` and ``null``/``~`` (in lower, title or upper case);
* no implicit timestamps: ``2026-01-01`` is a string.

A plain scalar that YAML 1.1 would read as a number or a boolean but YAML 1.2 would not
(or would read as another number) is refused with its line and column:
``010`` (octal in 1.1), ``1:30`` (base 60), ``0b101``, ``1_000``, ``yes``, ``no``,
``on``, ``off``. Quote it to mean the string.
"""

from __future__ import annotations

import math
import re
from typing import Any

import yaml

_INT = re.compile(r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$")
_FLOAT = re.compile(
    r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
    r"|[-+]?\.?(?:inf|Inf|INF)|\.?(?:nan|NaN|NAN))$"
)
_BOOL = re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$")
_NULL = re.compile(r"^(?:~|null|Null|NULL|)$")
_AMBIGUOUS = re.compile(
    r"^(?:[-+]?0[0-9]+"  # 010: octal in YAML 1.1
    r"|[-+]?[0-9][0-9_]*(?::[0-5]?[0-9])+(?:\.[0-9_]*)?"  # 1:30: base 60 in YAML 1.1
    r"|[-+]?0b[01_]+"  # binary in YAML 1.1
    r"|[-+]?(?:[0-9][0-9_]*)?\.?[0-9_]*_[0-9_]*(?:[eE][-+]?[0-9]+)?"  # 1_000
    r"|yes|Yes|YES|no|No|NO|on|On|ON|off|Off|OFF)$"
)

_INT_TAG = "tag:yaml.org,2002:int"
_FLOAT_TAG = "tag:yaml.org,2002:float"
_BOOL_TAG = "tag:yaml.org,2002:bool"
_NULL_TAG = "tag:yaml.org,2002:null"
_AMBIGUOUS_TAG = "tag:formula-mpc,2026:ambiguous"
_TIMESTAMP_TAG = "tag:yaml.org,2002:timestamp"
_REPLACED = {_INT_TAG, _FLOAT_TAG, _BOOL_TAG, _NULL_TAG, _TIMESTAMP_TAG}


class StrictSafeLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` with YAML 1.2 core-schema scalars; see the module docstring."""


class StrictSafeDumper(yaml.SafeDumper):
    """``yaml.SafeDumper`` that quotes every string :class:`StrictSafeLoader` would read as
    something else (``1e3``, ``010``, ``yes``), so that what it writes reads back equal."""


_RESOLVERS = {
    first: [(tag, regexp) for tag, regexp in resolvers if tag not in _REPLACED]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
StrictSafeLoader.yaml_implicit_resolvers = _RESOLVERS
StrictSafeDumper.yaml_implicit_resolvers = _RESOLVERS
for _tag, _regexp, _first in (
    (_AMBIGUOUS_TAG, _AMBIGUOUS, list("-+0123456789.yYnNoO")),
    (_BOOL_TAG, _BOOL, list("tTfF")),
    (_INT_TAG, _INT, list("-+0123456789")),
    (_FLOAT_TAG, _FLOAT, list("-+0123456789.iInN")),
    (_NULL_TAG, _NULL, ["~", "n", "N", ""]),
):
    StrictSafeLoader.add_implicit_resolver(_tag, _regexp, _first)


MAX_INT_DIGITS = 100
"""Longest integer literal read [digits] (Python refuses to convert some 4300 and more)."""


def _construct_int(loader: StrictSafeLoader, node: yaml.ScalarNode) -> int:
    text = str(loader.construct_scalar(node))
    if len(text) > MAX_INT_DIGITS:
        raise yaml.constructor.ConstructorError(
            None, None, f"an integer of {len(text)} digits is too long", node.start_mark
        )
    if text.startswith(("0o", "0x")):
        return int(text, 0)
    return int(text, 10)


def _construct_float(loader: StrictSafeLoader, node: yaml.ScalarNode) -> float:
    text = str(loader.construct_scalar(node))
    word = text.lower().lstrip("+-.")
    if word == "inf":
        return -math.inf if text.startswith("-") else math.inf
    if word == "nan":
        return math.nan
    return float(text)


def _construct_ambiguous(loader: StrictSafeLoader, node: yaml.ScalarNode) -> Any:
    text = str(loader.construct_scalar(node))
    try:
        old = repr(yaml.safe_load(text))
    except yaml.YAMLError:  # pragma: no cover - every ambiguous scalar is YAML 1.1 data
        old = "a number"
    raise yaml.constructor.ConstructorError(
        None,
        None,
        f"{text!r} is ambiguous (YAML 1.1 reads it as {old}); write a plain decimal number, "
        "true or false, or quote it to mean the text",
        node.start_mark,
    )


StrictSafeLoader.add_constructor(_INT_TAG, _construct_int)
StrictSafeLoader.add_constructor(_FLOAT_TAG, _construct_float)
StrictSafeLoader.add_constructor(_AMBIGUOUS_TAG, _construct_ambiguous)


def load_yaml(text: str | bytes) -> Any:
    """Parse one YAML document with :class:`StrictSafeLoader` (plain data only).

    Raises:
        yaml.YAMLError: for invalid YAML, a tag other than the standard ones, or an
            ambiguous scalar (with its position).
    """
    # StrictSafeLoader derives from yaml.SafeLoader: plain data only, like yaml.safe_load.
    return yaml.load(text, Loader=StrictSafeLoader)


def dump_yaml(data: Any, **options: Any) -> str:
    """YAML text of plain data that :func:`load_yaml` reads back equal (``sort_keys=False``
    unless given)."""
    options.setdefault("sort_keys", False)
    return yaml.dump(data, Dumper=StrictSafeDumper, **options)
