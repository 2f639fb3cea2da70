"""One strict, lazy registry over Python entry points.

Every concrete shape, potential, cell strategy, optimizer, protocol, broad
phase and analysis - granular's own included - is found through an
entry-point group named ``granular.<role>``.  Nothing is imported until a spec
names it.  Unknown names and names registered twice are errors that list what
is available; there is no silent fallback and no warning-only path, because a
run spec must mean the same thing on every machine.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib.metadata import EntryPoint, entry_points

#: Role name → entry-point group.
GROUPS: dict[str, str] = {
    "shapes": "granular.shapes",
    "potentials": "granular.potentials",
    "cells": "granular.cells",
    "optimizers": "granular.optimizers",
    "protocols": "granular.protocols",
    "broadphases": "granular.broadphases",
    "analyses": "granular.analyses",
}


class RegistryError(LookupError):
    """A plugin name is unknown, registered twice, or fails to load."""


@dataclass(frozen=True)
class PluginInfo:
    """Where a registered plugin comes from (recorded in every output file)."""

    role: str
    name: str
    value: str
    distribution: str
    version: str


def _dist(ep: EntryPoint) -> tuple[str, str]:
    dist = getattr(ep, "dist", None)
    if dist is None:
        return "unknown", "unknown"
    return dist.metadata["Name"], dist.version


@lru_cache(maxsize=None)
def _entries(role: str) -> dict[str, tuple[EntryPoint, PluginInfo]]:
    if role not in GROUPS:
        raise RegistryError(f"unknown plugin role {role!r}; roles are: {', '.join(GROUPS)}")
    found: dict[str, tuple[EntryPoint, PluginInfo]] = {}
    for ep in entry_points(group=GROUPS[role]):
        name, version = _dist(ep)
        info = PluginInfo(role, ep.name, ep.value, name, version)
        if ep.name in found and found[ep.name][0].value != ep.value:
            other = found[ep.name][1]
            raise RegistryError(
                f"{role} plugin {ep.name!r} is registered twice: by {other.distribution} "
                f"({other.value}) and by {name} ({ep.value}); uninstall one of them")
        found[ep.name] = (ep, info)
    return found


def refresh() -> None:
    """Forget cached entry points (after installing a plugin in-process)."""
    _entries.cache_clear()
    _load.cache_clear()


def available(role: str) -> list[str]:
    """Sorted names registered for ``role``."""
    return sorted(_entries(role))


def info(role: str, name: str) -> PluginInfo:
    """Provenance of one plugin, without importing it."""
    return _lookup(role, name)[1]


def _lookup(role: str, name: str) -> tuple[EntryPoint, PluginInfo]:
    entries = _entries(role)
    if name not in entries:
        names = ", ".join(sorted(entries)) or "(none)"
        singular = role[:-1] if role.endswith("s") else role
        raise RegistryError(f"unknown {singular} {name!r}; available: {names}")
    return entries[name]


@lru_cache(maxsize=None)
def _load(role: str, name: str) -> type:
    ep, _ = _lookup(role, name)
    try:
        cls = ep.load()
    except Exception as exc:  # a broken plugin is an error, not a warning
        raise RegistryError(f"{role} plugin {name!r} ({ep.value}) failed to import: {exc}") from exc
    # The entry-point name is the spec name ("kind").  A class that does not
    # declare its own kind takes the name it is registered under; a class
    # registered under a second name (an alias) gets a subclass per extra name.
    own = cls.__dict__.get("kind", "")
    if not own:
        cls.kind = name
    elif own != name:
        cls = type(cls.__name__, (cls,), {"kind": name, "__module__": cls.__module__,
                                          "__qualname__": cls.__qualname__, "__doc__": cls.__doc__})
    return cls


def load(role: str, name: str) -> type:
    """Import and return the class registered as ``name`` for ``role``."""
    return _load(role, name)


def create(role: str, spec: dict):
    """Build a plugin object from a spec dictionary ``{"kind": name, **params}``."""
    spec = dict(spec)
    try:
        name = spec.pop("kind")
    except KeyError:
        raise RegistryError(f"a {role} entry needs a 'kind'; available: {', '.join(available(role))}") from None
    return load(role, name)(**spec)


def all_plugins() -> dict[str, list[PluginInfo]]:
    """Every registered plugin, by role (imports nothing)."""
    return {role: [info for _, info in sorted(_entries(role).values(), key=lambda t: t[1].name)]
            for role in GROUPS}
