"""Named configurations: one registry, and one base class for the kit's configuration dataclasses.

Every stage's settings are a dataclass deriving from :class:`Config`, which gives it
:meth:`~Config.to_dict` (JSON-ready), :meth:`~Config.from_dict` (nested configs rebuilt, unknown keys
refused), :meth:`~Config.replace` (field overrides, nested ones as dicts, unknown names refused) and
validation on construction (:meth:`~Config.validate`, run by every constructor, ``replace`` included).

Named configurations live in one registry, by kind. A name is turned into a config object once
(at the command line, or in a notebook) and the object is passed down:

=============  ===============================  ==========================================
kind           config class                     registered by
=============  ===============================  ==========================================
city           ``mmn.scene.CityConfig``         ``mmn.scene``
world          ``mmn.world.WorldConfig``        ``mmn.world``
map            ``mmn.lidar_map.MapConfig``      ``mmn.lidar_map``
mining         ``mmn.mining.MiningConfig``      ``mmn.mining``
model          ``mmn.network.ModelConfig``      ``mmn.network``
train          ``mmn.train.TrainConfig``        ``mmn.train``
localization   ``mmn.localize.LocalizationSettings``  ``mmn.localize``
=============  ===============================  ==========================================

A kind's names are registered when the module that owns it is imported; :func:`get` and
:func:`names` import that module on first use (as ``python -m mmn`` imports only the stage it runs),
so ``mmn.configs`` itself depends on nothing above the foundations.

Example:
    >>> from mmn import configs
    >>> configs.get("mining", "paper", occlusion=False).occlusion
    False
    >>> "small" in configs.names("world")
    True
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import typing
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from .errors import ConfigError

KIND_OWNERS = {
    "city": "mmn.scene",
    "world": "mmn.world",
    "map": "mmn.lidar_map",
    "mining": "mmn.mining",
    "model": "mmn.network",
    "train": "mmn.train",
    "localization": "mmn.localize",
}


class Config:
    """Base of the configuration dataclasses (``@dataclass class XConfig(Config): ...``).

    Subclasses put their checks in :meth:`validate` (raise :class:`~mmn.errors.ConfigError`); it runs
    after every construction. Fields whose default is a tuple come back as tuples from
    :meth:`from_dict`, and fields typed as a :class:`Config` subclass are rebuilt from their dicts.
    """

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Raise :class:`~mmn.errors.ConfigError` when a field is out of range (default: no check)."""

    def to_dict(self) -> dict[str, Any]:
        """Every field, nested configs as dicts, tuples as lists (``json.dumps``-ready)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]):
        """The config a :meth:`to_dict` dict describes.

        Raises:
            ConfigError: a key that is not a field of the class.
        """
        if not isinstance(d, Mapping):
            raise ConfigError(f"{cls.__name__}: expected a mapping of fields, got {type(d).__name__}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(fields))
        if unknown:
            raise ConfigError(f"{cls.__name__}: unknown field(s) {unknown}; fields are {sorted(fields)}")
        return cls(**{k: _field_value(cls, fields[k], v) for k, v in d.items()})

    def replace(self, **overrides):
        """A copy with some fields changed (validated); a nested config's field may be given as a dict.

        Raises:
            ConfigError: a name that is not a field, or a value that fails validation.
        """
        fields = {f.name: f for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - set(fields))
        if unknown:
            raise ConfigError(f"{type(self).__name__}: unknown field(s) {unknown}; "
                              f"fields are {sorted(fields)}")
        values = {}
        for k, v in overrides.items():
            current = getattr(self, k)
            if isinstance(current, Config) and isinstance(v, Mapping):
                v = current.replace(**v)
            values[k] = _field_value(type(self), fields[k], v)
        return dataclasses.replace(self, **values)


def _field_value(cls, f: dataclasses.Field, value):
    hint = typing.get_type_hints(cls).get(f.name)
    if isinstance(hint, type) and issubclass(hint, Config) and isinstance(value, Mapping):
        return hint.from_dict(value)
    default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
    if isinstance(default, tuple) and isinstance(value, list):
        return _as_tuples(value)
    return value


def _as_tuples(value):
    return tuple(_as_tuples(v) for v in value) if isinstance(value, (list, tuple)) else value


# ------------------------------------------------------------------------------------ the registry
@dataclass(frozen=True)
class Entry:
    """One named configuration: how to make it, and a line saying what it is for."""

    kind: str
    name: str
    make: Callable[..., Config]
    description: str = ""


_REGISTRY: dict[str, dict[str, Entry]] = {}


def register(kind: str, name: str, value: Config | Callable[..., Config], description: str = "") -> None:
    """Register a named configuration of ``kind``.

    Args:
        kind: one of :data:`KIND_OWNERS`.
        name: the name users pass (``--world-preset small``).
        value: the config object (overrides go through :meth:`Config.replace`), or a function
            ``(**overrides) -> Config`` for configs derived from their arguments.
        description: one line for ``--help`` and error messages.
    """
    if kind not in KIND_OWNERS:
        raise ConfigError(f"unknown configuration kind {kind!r}; kinds are {sorted(KIND_OWNERS)}")
    if isinstance(value, Config):
        obj = value

        def make(**overrides):
            return obj.replace(**overrides) if overrides else obj
    elif callable(value):
        make = value
    else:
        raise ConfigError(f"register({kind!r}, {name!r}): expected a Config or a factory, got {type(value).__name__}")
    _REGISTRY.setdefault(kind, {})[name] = Entry(kind, name, make, description)


def _entries(kind: str) -> dict[str, Entry]:
    if kind not in KIND_OWNERS:
        raise ConfigError(f"unknown configuration kind {kind!r}; kinds are {sorted(KIND_OWNERS)}")
    if kind not in _REGISTRY:
        importlib.import_module(KIND_OWNERS[kind])     # registers its names on import
    return _REGISTRY.get(kind, {})


def names(kind: str) -> list[str]:
    """The registered names of ``kind``, in registration order."""
    return list(_entries(kind))


def entry(kind: str, name: str) -> Entry:
    """The registry entry of one name.

    Raises:
        ConfigError: an unknown kind or name (the message lists the known names).
    """
    entries = _entries(kind)
    if name not in entries:
        raise ConfigError(f"unknown {kind} configuration {name!r}; choose one of {list(entries)}")
    return entries[name]


def get(kind: str, name: str, **overrides) -> Config:
    """The configuration registered as ``name`` for ``kind``, with field overrides.

    Example:
        >>> get("map", "paper").ground
        'plane'
    """
    return entry(kind, name).make(**overrides)


def describe(kind: str) -> dict[str, str]:
    """``{name: description}`` of ``kind`` (for ``--help``)."""
    return {n: e.description for n, e in _entries(kind).items()}
