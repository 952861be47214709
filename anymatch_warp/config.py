"""Typed configs from plain mappings (parsed YAML/TOML, JSON): the one way every stage does it."""

from __future__ import annotations

from dataclasses import fields
from typing import Any, Callable, Mapping

from anymatch_warp.errors import ConfigError


def config_from_dict(
    cls: type, values: Mapping[str, Any], section: str, nested: Mapping[str, Callable[[Mapping[str, Any]], Any]] | None = None
) -> Any:
    """Build the config dataclass ``cls`` from a mapping.

    Unknown keys are a ConfigError naming ``section`` and the known keys; a missing required key
    too. Lists become tuples (configs are frozen). ``nested`` maps a key to the builder of its
    value when that value is itself a mapping (e.g. ``{"network": NetworkConfig.from_dict}``).
    Value checks stay in each config's ``__post_init__``.
    """
    if not isinstance(values, Mapping):
        raise ConfigError(f"{section}: expected a mapping, got {type(values).__name__}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"{section}: unknown keys {unknown}; known: {sorted(known)}")
    kwargs = {}
    for key, value in values.items():
        build = (nested or {}).get(key)
        if build is not None and isinstance(value, Mapping):
            value = build(value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except TypeError as exc:  # a required key is missing
        raise ConfigError(f"{section}: {exc}") from None
