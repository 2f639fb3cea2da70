"""One strict, lazy registry over Python entry points and in-process registrations.

Every concrete shape, potential, cell strategy, optimizer, protocol, broad
phase and analysis - granular's own included - is found through an
entry-point group named ``granular.<role>``, or registered in-process with
:func:`register` (notebooks, tests).  Nothing is imported until a spec names
it.  Unknown names and names registered twice are errors that list what is
available; there is no silent fallback and no warning-only path, because a
run spec must mean the same thing on every machine.

The roles are listed once, in :data:`ROLES`; every other list of roles
(:data:`GROUPS`, the spec's entry types, the JSON Schema, provenance) is
derived from it.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib.metadata import EntryPoint, entry_points
from typing import Union


@dataclass(frozen=True)
class Role:
    """One plugin role.

    Attributes
    ----------
    name : str
        Registry name of the role (``"shapes"``), the first argument of
        :func:`available`, :func:`load`, :func:`create`, :func:`register`.
    group : str
        Entry-point group (``"granular.shapes"``).
    field : str
        Where entries of this role sit in a run spec: a top-level field of
        :class:`granular.spec.RunSpec`, ``[]`` marking a list
        (``"grains[].shape"``, ``"analyses[]"``).
    singular, plural : str
        One plugin of the role and several, in words (``"broad phase"``,
        ``"broad phases"``), used in messages and documentation.
    """

    name: str
    group: str
    field: str
    singular: str
    plural: str

    @property
    def entry_type(self) -> str:
        """Name of the spec entry type and of its JSON Schema definition (``"BroadPhaseEntry"``)."""
        return "".join(w.capitalize() for w in self.singular.split()) + "Entry"


#: Every plugin role, once.  Everything else that lists roles is derived from this table.
ROLES: tuple[Role, ...] = (
    Role("shapes", "granular.shapes", "grains[].shape", "shape", "shapes"),
    Role("potentials", "granular.potentials", "potential", "potential", "potentials"),
    Role("cells", "granular.cells", "cell", "cell", "cells"),
    Role("optimizers", "granular.optimizers", "optimizer", "optimizer", "optimizers"),
    Role("protocols", "granular.protocols", "protocol", "protocol", "protocols"),
    Role("broadphases", "granular.broadphases", "broad_phase", "broad phase", "broad phases"),
    Role("analyses", "granular.analyses", "analyses[]", "analysis", "analyses"),
)

#: Role name → :class:`Role`.
ROLE: dict[str, Role] = {r.name: r for r in ROLES}

#: Role name → entry-point group (derived from :data:`ROLES`).
GROUPS: dict[str, str] = {r.name: r.group for r in ROLES}

#: ``PluginInfo.source`` of a plugin found through an entry point / registered with :func:`register`.
ENTRY_POINT = "entry-point"
IN_PROCESS = "in-process"


class RegistryError(LookupError):
    """A plugin name is unknown, registered twice, or fails to load."""


@dataclass(frozen=True)
class PluginInfo:
    """Where a registered plugin comes from (recorded in every output file).

    Attributes
    ----------
    role, name : str
        The role and the spec name (``kind``).
    value : str
        ``module:qualname`` of the class.
    distribution, version : str
        The distribution that declares the entry point and its version; for an
        in-process registration the class's module (``"__main__"`` in a script
        or notebook) and ``"in-process"``.
    source : str
        ``"entry-point"`` or ``"in-process"``.
    """

    role: str
    name: str
    value: str
    distribution: str
    version: str
    source: str = ENTRY_POINT


def role(name: str) -> Role:
    """The :class:`Role` named ``name``; a :class:`RegistryError` listing the roles otherwise."""
    try:
        return ROLE[name]
    except (KeyError, TypeError):
        raise RegistryError(f"unknown plugin role {name!r}; roles are: {', '.join(ROLE)}") from None


def article(word: str) -> str:
    """``word`` with its indefinite article (``"an analysis"``, ``"a cell"``)."""
    return f"{'an' if word[:1] in 'aeiou' else 'a'} {word}"


def _dist(ep: EntryPoint) -> tuple[str, str]:
    dist = getattr(ep, "dist", None)
    if dist is None:
        return "unknown", "unknown"
    return dist.metadata["Name"], dist.version


#: Classes registered in-process, by role: name → (class, info, may shadow an entry point).
_REGISTERED: dict[str, dict[str, tuple[type, PluginInfo, bool]]] = {r.name: {} for r in ROLES}
#: Loaded classes, by (role, name).
_LOADED: dict[tuple[str, str], type] = {}

_Source = Union[EntryPoint, type]   # an entry point (any EntryPoint-like object) or a class


@lru_cache(maxsize=None)
def _entry_point_entries(role_name: str) -> dict[str, tuple[EntryPoint, PluginInfo]]:
    group = role(role_name).group
    found: dict[str, tuple[EntryPoint, PluginInfo]] = {}
    for ep in entry_points(group=group):
        name, version = _dist(ep)
        info = PluginInfo(role_name, ep.name, ep.value, name, version)
        if ep.name in found and found[ep.name][0].value != ep.value:
            other = found[ep.name][1]
            raise RegistryError(
                f"{role_name} plugin {ep.name!r} is registered twice: by {other.distribution} "
                f"({other.value}) and by {name} ({ep.value}); uninstall one of them")
        found[ep.name] = (ep, info)
    return found


def _entries(role_name: str) -> dict[str, tuple[_Source, PluginInfo]]:
    """Every plugin of the role: entry points, then in-process registrations over them.

    An entry point that appeared after a registration of the same name (without
    ``replace=True``) is a clash, like two entry points of the same name."""
    found: dict[str, tuple[_Source, PluginInfo]] = dict(_entry_point_entries(role_name))
    for name, (cls, info, shadow) in _REGISTERED[role_name].items():
        if name in found and not shadow:
            other = found[name][1]
            raise RegistryError(
                f"{role_name} plugin {name!r} is registered twice: in-process ({info.value}) and by "
                f"{other.distribution} ({other.value}); unregister the first or register it with "
                f"replace=True")
        found[name] = (cls, info)
    return found


def refresh() -> None:
    """Forget cached entry points and loaded classes (after installing a plugin in-process).

    In-process registrations are kept (remove them with :func:`unregister`)."""
    _entry_point_entries.cache_clear()
    _LOADED.clear()


def register(role_name: str, name: str, cls: type, *, replace: bool = False) -> PluginInfo:
    """Register ``cls`` as the plugin ``name`` of ``role_name`` in this process.

    For notebooks and tests: the class becomes visible to :func:`available`,
    :func:`load`, :func:`create`, :func:`info`, :func:`all_plugins`, spec
    validation and ``granular plugins`` run in the same process, exactly like
    an entry point.  It is recorded as in-process in provenance (see
    :class:`PluginInfo`).

    Parameters
    ----------
    role_name : str
        A role of :data:`ROLES` (``"shapes"``, ``"potentials"``, ...).
    name : str
        The spec name (``kind``).
    cls : type
        A :class:`granular._plugin.Plugin` subclass (a class with a ``Params`` model
        and ``to_spec``).
    replace : bool, default False
        Allow ``name`` to shadow an entry point or replace an earlier
        registration of the same name.

    Returns
    -------
    PluginInfo
        The provenance recorded for the plugin.

    Raises
    ------
    RegistryError
        Unknown role, an empty name, ``cls`` not a plugin class, or ``name``
        already taken (by an entry point or an earlier registration) and
        ``replace`` false; the message names the other plugin.
    """
    r = role(role_name)
    if not isinstance(name, str) or not name:
        raise RegistryError(f"{article(r.singular)} plugin needs a non-empty string name, got {name!r}")
    # Duck-typed (the registry imports no granular module: plugins import it, not the reverse).
    if not (isinstance(cls, type) and isinstance(getattr(cls, "Params", None), type)
            and callable(getattr(cls, "to_spec", None))):
        raise RegistryError(f"{r.singular} plugin {name!r}: {cls!r} is not a granular plugin class "
                            f"(a subclass of granular._plugin.Plugin, with its Params model)")
    if not replace:
        taken = _entries(r.name).get(name)
        if taken is not None:
            other = taken[1]
            how = "registered in-process" if other.source == IN_PROCESS else "an entry point"
            raise RegistryError(f"{r.singular} plugin {name!r} already exists ({how}: {other.value}, "
                                f"from {other.distribution}); pass replace=True to replace it")
    module = getattr(cls, "__module__", "__main__") or "__main__"
    info = PluginInfo(r.name, name, f"{module}:{cls.__qualname__}", module, IN_PROCESS, IN_PROCESS)
    _REGISTERED[r.name][name] = (cls, info, replace)
    _LOADED.pop((r.name, name), None)
    return info


def unregister(role_name: str, name: str) -> None:
    """Remove an in-process registration (an entry point it shadowed becomes visible again).

    Raises
    ------
    RegistryError
        ``name`` was not registered in-process for the role (entry points
        cannot be unregistered: uninstall their distribution).
    """
    r = role(role_name)
    if name not in _REGISTERED[r.name]:
        names = ", ".join(sorted(_REGISTERED[r.name])) or "(none)"
        raise RegistryError(f"{r.singular} {name!r} was not registered in-process; "
                            f"registered in-process: {names}")
    del _REGISTERED[r.name][name]
    _LOADED.pop((r.name, name), None)


def available(role_name: str) -> list[str]:
    """Sorted names registered for ``role_name`` (entry points and in-process)."""
    return sorted(_entries(role_name))


def info(role_name: str, name: str) -> PluginInfo:
    """Provenance of one plugin, without importing it."""
    return _lookup(role_name, name)[1]


def _lookup(role_name: str, name: str) -> tuple[_Source, PluginInfo]:
    entries = _entries(role_name)
    if name not in entries:
        names = ", ".join(sorted(entries)) or "(none)"
        raise RegistryError(f"unknown {role(role_name).singular} {name!r}; available: {names}")
    return entries[name]


def _load(role_name: str, name: str) -> type:
    key = (role_name, name)
    if key in _LOADED:
        return _LOADED[key]
    source, info_ = _lookup(role_name, name)
    if isinstance(source, type):            # registered in-process
        cls = source
    else:                                   # an entry point (of importlib.metadata or its backport)
        try:
            cls = source.load()
        except Exception as exc:  # a broken plugin is an error, not a warning
            raise RegistryError(f"{role_name} plugin {name!r} ({source.value}) failed to import: "
                                f"{exc}") from exc
    # The registered name is the spec name ("kind").  A class that does not
    # declare its own kind takes the name it is registered under; a class
    # registered under a second name (an alias) gets a subclass per extra name.
    own = cls.__dict__.get("kind", "")
    if not own:
        cls.kind = name
    elif own != name:
        cls = type(cls.__name__, (cls,), {"kind": name, "__module__": cls.__module__,
                                          "__qualname__": cls.__qualname__, "__doc__": cls.__doc__})
    _LOADED[key] = cls
    return cls


def load(role_name: str, name: str) -> type:
    """Import and return the class registered as ``name`` for ``role_name``."""
    return _load(role_name, name)


def create(role_name: str, spec: dict):
    """Build a plugin object from a spec dictionary ``{"kind": name, **params}``."""
    spec = dict(spec)
    try:
        name = spec.pop("kind")
    except KeyError:
        raise RegistryError(f"{article(role(role_name).singular)} entry needs a 'kind'; available: "
                            f"{', '.join(available(role_name))}") from None
    return load(role_name, name)(**spec)


def all_plugins() -> dict[str, list[PluginInfo]]:
    """Every registered plugin, by role (imports nothing)."""
    return {r.name: [i for _, i in sorted(_entries(r.name).values(), key=lambda t: t[1].name)]
            for r in ROLES}
