"""No silent type coercion in specs: ``"pressure": true`` and ``"count": "8"`` are errors.

pydantic's lax mode turns ``true`` into ``1.0``, ``"8"`` into ``8`` and ``"no"`` into
``False``; its strict mode refuses what a JSON file must be allowed to say (a list for a
tuple, ``1`` for a float).  :func:`refuse_coercion` sits between the two: run before a
model validates (``field_validator("*", mode="before")``), it refuses, for every field whose
type is a number, a bool, or a list/tuple/optional of those,

* a ``bool`` where a number is expected (``true`` is not 1),
* a string where a number or a bool is expected (``"8"`` is not 8),
* a number where a bool is expected (``1`` is not ``true``),

and leaves everything else (an int for a float, ``1e5`` for an int, lists for tuples,
nested models, plugin entries) to pydantic.  The run spec's models and every plugin's
``Params`` use it.
"""
from __future__ import annotations

import types
import typing
from typing import Annotated, Any, Literal, Union

__all__ = ["refuse_coercion"]

_NUMBER = (int, float)


def _problem(annotation: Any, value: Any) -> str | None:
    """Why ``value`` would be coerced to ``annotation`` (None when it is not)."""
    origin = typing.get_origin(annotation)
    if origin is Annotated:
        return _problem(typing.get_args(annotation)[0], value)
    if origin in (Union, types.UnionType):
        args = typing.get_args(annotation)
        if value is None and type(None) in args:
            return None
        problems = [_problem(a, value) for a in args if a is not type(None)]
        return None if any(p is None for p in problems) else problems[0]
    if origin in (list, tuple, set, frozenset):
        if not isinstance(value, (list, tuple)):
            return None  # pydantic says what is wrong
        args = [a for a in typing.get_args(annotation) if a is not Ellipsis]
        if not args:
            return None
        for i, v in enumerate(value):
            arg = args[min(i, len(args) - 1)] if origin is tuple and len(args) > 1 else args[0]
            p = _problem(arg, v)
            if p is not None:
                return f"entry {i}: {p}"
        return None
    if origin is Literal or origin is not None:
        return None
    if annotation is bool:
        if not isinstance(value, bool):
            return f"expected true or false, got {_show(value)}"
        return None
    if annotation in _NUMBER:
        kind = "an integer" if annotation is int else "a number"
        if isinstance(value, bool):
            return f"expected {kind}, got {_show(value)} (a boolean is not a number)"
        if isinstance(value, str):
            return f"expected {kind}, got the string {_show(value)} (write the number without quotes)"
        return None
    return None


def _show(value: Any) -> str:
    import json

    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def refuse_coercion(model: type, value: Any, info) -> Any:
    """``value`` unchanged, or a ``ValueError`` if pydantic would coerce it to the type of
    the field ``info.field_name`` of ``model``.

    Use as ``field_validator("*", mode="before")`` of a pydantic model class, so the error
    names the field.
    """
    field = model.model_fields.get(info.field_name)
    if field is None:
        return value
    p = _problem(field.annotation, value)
    if p is not None:
        raise ValueError(p)
    return value
