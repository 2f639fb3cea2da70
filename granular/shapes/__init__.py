"""Grain shapes.  Use :func:`create` to build any registered shape by name.

>>> from granular import shapes
>>> shapes.create("octahedral", s=0.5).volume
1.0
"""
from __future__ import annotations

from .base import Shape


def create(kind: str, **params) -> Shape:
    """Build the shape registered as ``kind`` with the given parameters.

    Parameters
    ----------
    kind : str
        A name from ``granular plugins`` (group shapes): ``sphere``,
        ``tetrahedron``, ``cube``, ``octahedron``, ``dodecahedron``,
        ``icosahedron``, ``octahedral`` (``s=``), ``polyhedron``
        (``vertices=``), ``mesh`` (``path=``), or a third party's.
    **params
        The shape's parameters (see ``granular schema``).
    """
    from ..registry import create as _create

    return _create("shapes", {"kind": kind, **params})


__all__ = ["Shape", "create"]
