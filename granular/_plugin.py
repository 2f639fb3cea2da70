"""Base class shared by every pluggable role (shape, potential, cell, ...).

A plugin is behaviour; its parameters are data, held in a pydantic model
declared by the class (``Params``, ``extra="forbid"``).  ``to_spec()`` writes
the plugin back as the dictionary a run spec holds, so objects → spec → objects
round-trips.
"""
from __future__ import annotations

from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict


class Parameters(BaseModel):
    """Base of every plugin parameter model: strict about unknown fields."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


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
