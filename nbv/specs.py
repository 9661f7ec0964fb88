"""The one crossing from the Hydra config to the typed specs that the wings take.

``recon/``, ``planning/``, ``learn/`` and ``geometry/`` never see a ``DictConfig``: each defines the
frozen dataclasses it needs (its *specs*, e.g. :class:`nbv.recon.grid.GridSettings`), and a stage
builds them once from its config with :func:`build`. Lists become tuples and mappings become
read-only :class:`Frozen` mappings, so a spec is hashable data that no callee can change.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, TypeVar

T = TypeVar("T")


class Frozen(Mapping):
    """A read-only mapping (a frozen spec's mapping-valued field); hashable when its values are.
    (``types.MappingProxyType`` cannot be subclassed.)"""

    __slots__ = ("_data",)

    def __init__(self, data: Any = ()):
        self._data = dict(data)

    def __getitem__(self, key):
        return self._data[key]

    def __iter__(self):
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __hash__(self) -> int:
        return hash(tuple(self._data.items()))

    def __repr__(self) -> str:
        return f"Frozen({self._data!r})"


def known(cls: type, data: Mapping) -> dict:
    """The items of the plain mapping ``data`` that name a field of the dataclass ``cls`` (what a
    spec's ``from_config`` takes of its config group; the other keys are another's)."""
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in data.items() if k in names}


def plain(node: Any) -> Any:
    """A config node (or plain value) as plain Python data: mappings as dicts, lists as lists,
    interpolations resolved."""
    from omegaconf import DictConfig, ListConfig, OmegaConf    # here: a spec's user needs none

    if isinstance(node, (DictConfig, ListConfig)):
        return OmegaConf.to_container(node, resolve=True)
    return node


def frozen(value: Any) -> Any:
    """``value`` with lists as tuples and dicts as read-only mappings, recursively."""
    value = plain(value)
    if isinstance(value, dict):
        return Frozen({k: frozen(v) for k, v in value.items()})
    if isinstance(value, (list, tuple)):
        return tuple(frozen(v) for v in value)
    return value


def thawed(value: Any) -> Any:
    """The inverse of :func:`frozen`: read-only mappings as dicts, tuples as lists (for JSON,
    MLflow parameters and fingerprints that must read exactly as the config did)."""
    if isinstance(value, Mapping):
        return {k: thawed(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [thawed(v) for v in value]
    return value


def build(cls: type[T], node: Any, **extra: Any) -> T:
    """An instance of the dataclass ``cls`` from the config mapping ``node``: every field of
    ``cls`` that ``node`` has (keys ``cls`` has no field for are ignored; fields ``node`` lacks
    keep their defaults), then ``extra``, each value :func:`frozen`."""
    data = plain(node) or {}
    names = {f.name for f in dataclasses.fields(cls)}
    kw = {k: frozen(v) for k, v in data.items() if k in names}
    kw.update({k: frozen(v) for k, v in extra.items()})
    return cls(**kw)


def as_dict(spec: Any) -> dict:
    """A spec's fields as plain data (see :func:`thawed`)."""
    return {f.name: thawed(getattr(spec, f.name)) for f in dataclasses.fields(spec)}
