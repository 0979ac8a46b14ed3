"""Typed tables: a TOML or JSON table made into a configuration dataclass, or one line saying what is wrong.

Every value is coerced to its field's annotation (no bool for an int, no list for a string, integers a
database column can hold) and then held to the field's check; an unknown or missing key names the keys
that are allowed.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from collections.abc import Mapping
from typing import Any, Literal

from ppdac_core.config.schema import EFFECTS, INT64, ConfigError, JSONTable, Lever


def convert(value: Any, annotation: Any, key: str, where: str) -> Any:
    """Coerce a TOML value to the field's type, or raise a one-line ConfigError."""
    origin = typing.get_origin(annotation)
    if annotation is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: {key} = {value!r}; allowed: true or false")
    if annotation is int:
        number = value
        if isinstance(value, float) and value.is_integer():
            number = int(value)
        if isinstance(number, int) and not isinstance(number, bool):
            if INT64[0] <= number <= INT64[1]:
                return number
            raise ConfigError(f"{where}: {key} = {short(value)}; allowed: an integer from -2**63 to 2**63 - 1")
        raise ConfigError(f"{where}: {key} = {short(value)}; allowed: an integer")
    if annotation is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            try:
                number = float(value)
            except OverflowError:
                number = math.inf
            if math.isfinite(number):
                return number
        raise ConfigError(f"{where}: {key} = {short(value)}; allowed: a finite number")
    if annotation is JSONTable:
        table = value
        if isinstance(value, str):  # as stored
            try:
                table = json.loads(value)
            except json.JSONDecodeError:
                table = None
        if isinstance(table, dict):
            try:
                return JSONTable(json.dumps(table, sort_keys=True, allow_nan=False))
            except (TypeError, ValueError):
                pass
        raise ConfigError(f"{where}: {key} = {short(value)}; allowed: a table of strings, numbers, booleans and lists")
    if annotation is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: {key} = {value!r}; allowed: a string")
    if origin is Literal:
        choices = typing.get_args(annotation)
        if isinstance(value, str) and value in choices:
            return value
        raise ConfigError(f"{where}: {key} = {short(value)}; allowed: {' or '.join(json.dumps(c) for c in choices)}")
    if origin is tuple:
        (item_type, _ellipsis) = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: {key} = {value!r}; allowed: a list")
        if item_type is Lever:
            return tuple(_lever(item, f"{key}[{i}]", where) for i, item in enumerate(value))
        return tuple(convert(item, item_type, key, where) for item in value)
    raise TypeError(f"unsupported config annotation {annotation!r}")


def short(value: Any) -> str:
    """repr of a value, cut short (TOML integers may have hundreds of digits)."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def as_table(value: Any, key: str, where: str) -> dict[str, Any]:
    """`value` if it is a TOML table, else a one-line ConfigError."""
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: {key} = {short(value)}; allowed: a table")
    return value


def _distribution(value: Any, key: str, where: str) -> tuple[float, ...]:
    probs = convert(value, tuple[float, ...], key, where)
    if len(probs) != len(EFFECTS) or min(probs) < 0 or abs(sum(probs) - 1.0) > 1e-6:
        raise ConfigError(
            f"{where}: {key} = {list(value)!r}; allowed: 4 probabilities >= 0 of "
            f"[{', '.join(EFFECTS)}] summing to 1"
        )
    return probs


def _lever(value: Any, key: str, where: str) -> Lever:
    if not isinstance(value, Mapping) or set(value) != {"self", "other"}:
        raise ConfigError(f"{where}: {key} = {value!r}; allowed: a table with keys self and other")
    return Lever(
        own=_distribution(value["self"], f"{key}.self", where),
        other=_distribution(value["other"], f"{key}.other", where),
    )


def build(cls: type, table: Mapping[str, Any], where: str, prefix: str = "") -> Any:
    """Construct dataclass `cls` from a TOML table, checking keys, types and bounds."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key {prefix}{unknown[0]}; allowed: {', '.join(sorted(fields))}"
        )
    values: dict[str, Any] = {}
    for name, spec in fields.items():
        if name not in table:
            if spec.default is dataclasses.MISSING and spec.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{where}: missing key {prefix}{name}")
            continue
        value = convert(table[name], hints[name], prefix + name, where)
        if "check" in spec.metadata and not spec.metadata["check"](value):
            raise ConfigError(
                f"{where}: {prefix}{name} = {short(table[name])}; allowed: {spec.metadata['allowed']}"
            )
        values[name] = value
    try:
        return cls(**values)
    except ConfigError as err:
        raise ConfigError(f"{where}: {prefix}{err}") from None
