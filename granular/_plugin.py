"""Base class shared by every pluggable role (shape, potential, cell, ...).

A plugin is behaviour; its parameters are data, held in a pydantic model
declared by the class (``Params``, ``extra="forbid"``).  ``to_spec()`` writes
the plugin back as the dictionary a run spec holds, so objects → spec → objects
round-trips.

A parameter that is itself a plugin entry (a shear protocol's ``shear_cell``)
is declared with :func:`PluginField`, the same type the run spec uses for its
own plugin fields, so that it is validated (and its defaults filled) when the
spec is, not when the object is first used.
"""
from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar

from pydantic import BaseModel, BeforeValidator, ConfigDict, ValidationError, field_validator
from pydantic.json_schema import WithJsonSchema

from . import registry

#: JSON Schema keyword marking a plugin entry (``granular.spec.run_spec_schema`` turns every
#: node carrying it into a reference to the role's entry definition).
SCHEMA_ROLE_KEY = "x-granular-role"


@dataclass(frozen=True)
class PluginRole:
    """Marker in the metadata of a :func:`PluginField` type: the role of its entries."""

    role: str


def _error_text(exc: ValidationError, kind: str) -> str:
    parts = []
    for e in exc.errors():
        msg = e["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        loc = ".".join(str(p) for p in e["loc"])
        parts.append(f"{loc}: {msg}" if loc else msg)  # the caller prefixes the kind
    return "; ".join(parts)


def validate_entry(role: str, value: Any) -> dict:
    """Validate one plugin entry ``{"kind": name, **params}`` of ``role``.

    Parameters
    ----------
    role : str
        A registry role (``"cells"``, ...).
    value : Any
        The entry as found in a spec.

    Returns
    -------
    dict
        The normalized entry: ``{"kind": name, **params}`` with every default
        filled in and nested plugin entries normalized too (JSON-safe values).

    Raises
    ------
    ValueError
        Not an object, no ``kind``, an unknown or broken plugin, or parameters
        the plugin's ``Params`` refuses; the message names the field.
    """
    r = registry.role(role)
    if not isinstance(value, dict):
        raise ValueError(f"expected an object (a JSON dictionary) with a 'kind' naming "
                         f"{registry.article(r.singular)}, got {type(value).__name__} {value!r:.40}")
    value = dict(value)
    kind = value.pop("kind", None)
    if not isinstance(kind, str):
        raise ValueError(f"needs a 'kind'; available: {', '.join(registry.available(role))}")
    try:
        cls = registry.load(role, kind)
    except registry.RegistryError as exc:
        raise ValueError(str(exc)) from None
    try:
        params = cls.Params(**value)
    except ValidationError as exc:
        raise ValueError(f"{kind}: {_error_text(exc, kind)}") from None
    return {"kind": kind, **params.model_dump(mode="json")}


def PluginField(role: str) -> Any:
    """Type of a field holding one plugin entry of ``role``: ``{"kind": name, **params}``.

    Usable in any pydantic model, a plugin's ``Params`` included::

        class ShearParams(Parameters):
            shear_cell: PluginField("cells") = Field(default_factory=lambda: {"kind": "variable"},
                                                     validate_default=True)

    The value is validated against the named plugin's own parameter model and
    stored normalized (a ``dict``, every default filled); its JSON Schema is
    the role's entry definition (``#/$defs/CellEntry`` in ``granular schema``).
    Give a default factory ``validate_default=True`` so that the default is
    normalized as well (otherwise a spec does not round-trip).

    Parameters
    ----------
    role : str
        A role of :data:`granular.registry.ROLES`.

    Raises
    ------
    granular.registry.RegistryError
        ``role`` is not a role (checked when the type is made, not when it is used).
    """
    r = registry.role(role)
    schema = {"type": "object", "required": ["kind"],
              "properties": {"kind": {"type": "string", "description": f"A registered {r.singular}."}},
              SCHEMA_ROLE_KEY: r.name}
    return Annotated[dict[str, Any], BeforeValidator(lambda v, _role=r.name: validate_entry(_role, v)),
                     WithJsonSchema(schema), PluginRole(r.name)]


def _roles_in(annotation: Any) -> tuple[str | None, bool]:
    """(role, many) of an annotation built from :func:`PluginField` (``X``, ``X | None``,
    ``list[X]``); (None, False) for any other annotation."""
    if typing.get_origin(annotation) is Annotated:
        for m in getattr(annotation, "__metadata__", ()):
            if isinstance(m, PluginRole):
                return m.role, False
        return _roles_in(typing.get_args(annotation)[0])
    origin = typing.get_origin(annotation)
    many = origin in (list, tuple)
    for arg in typing.get_args(annotation):
        found, inner_many = _roles_in(arg)
        if found is not None:
            return found, many or inner_many
    return None, False


def plugin_fields(model: type[BaseModel]) -> dict[str, tuple[str, bool]]:
    """Fields of ``model`` declared with :func:`PluginField`: name → (role, is a list)."""
    out = {}
    for name, info in model.model_fields.items():
        role = next((m.role for m in info.metadata if isinstance(m, PluginRole)), None)
        many = False
        if role is None:
            role, many = _roles_in(info.annotation)
        if role is not None:
            out[name] = (role, many)
    return out


def nested_entries(role: str, entry: dict) -> list[tuple[str, dict]]:
    """The plugin entries inside a validated entry's parameters, depth first.

    Parameters
    ----------
    role : str
        Role of ``entry``.
    entry : dict
        A normalized entry (the output of :func:`validate_entry`).

    Returns
    -------
    list of (role, entry)
        Each nested entry (and the entries nested in it), not ``entry`` itself.
    """
    cls = registry.load(role, entry["kind"])
    out: list[tuple[str, dict]] = []
    for name, (sub_role, many) in plugin_fields(cls.Params).items():
        value = entry.get(name)
        for item in (value or []) if many else ([] if value is None else [value]):
            out.append((sub_role, item))
            out.extend(nested_entries(sub_role, item))
    return out


class Parameters(BaseModel):
    """Base of every plugin parameter model: strict about unknown fields."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_coercion(cls, value, info):  # "s": "0.5", "precondition": 1 are errors (granular._strict)
        from ._strict import refuse_coercion

        return refuse_coercion(cls, value, info)


class Plugin:
    """A registered, parametrized object.

    Subclasses set ``Params`` (a :class:`Parameters` subclass).  The registry
    sets ``kind`` to the entry-point name the class was loaded under, so the
    spec name and the class cannot drift apart; classes used without the
    registry fall back to ``default_kind``.
    """

    Params: ClassVar[type[Parameters]] = Parameters
    kind: ClassVar[str] = ""

    def __init__(self, params: Parameters | dict | None = None, **kwargs: Any) -> None:
        if params is None:
            params = self.Params(**kwargs)
        elif isinstance(params, dict):
            params = self.Params(**{**params, **kwargs})
        elif kwargs:
            params = params.model_copy(update=kwargs)
        if not isinstance(params, self.Params):
            raise TypeError(f"{type(self).__name__} expects {self.Params.__name__}, got {type(params).__name__}")
        self.params = params

    @classmethod
    def example_params(cls) -> dict:
        """Parameters of a small, valid instance, used by the plugin contract tests.

        Plugins whose parameters have no defaults (a polyhedron's vertices, a
        mesh's path) override this."""
        return {}

    def to_spec(self) -> dict:
        """The spec dictionary (``{"kind": ..., **params}``) that rebuilds this object."""
        return {"kind": self.kind, **self.params.model_dump(mode="json")}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.params.model_dump().items())
        return f"{type(self).__name__}({args})"
