"""Abstract grain shape.

A shape is geometry only: it knows its volume, its bounding radius and, for
grains with orientations, the body-frame data its potential's kernels need.
It never computes interactions (that is a :class:`granular.potentials.base.Potential`).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar


from .._plugin import Plugin


class Shape(Plugin, ABC):
    """A grain shape.

    Attributes
    ----------
    has_orientation : bool
        Whether grains of this shape carry an orientation (and rotation
        variables).  Spheres do not.
    """

    has_orientation: ClassVar[bool] = True

    @property
    @abstractmethod
    def volume(self) -> float:
        """Volume of one grain, in length units cubed."""

    @property
    @abstractmethod
    def circumradius(self) -> float:
        """Radius of the smallest centroid-centred sphere containing the grain."""

    @property
    @abstractmethod
    def inradius(self) -> float:
        """Radius of the largest centroid-centred sphere inside the grain."""

    def species_record(self) -> dict:
        """Datasets and attributes describing the shape in an output file.

        Returns a dictionary of plain values (numbers, strings, arrays); the
        HDF5 writer stores arrays as datasets and the rest as attributes of
        ``/species/<k>``.  ``kind`` and the spec parameters are always there.
        """
        return {"kind": self.kind, "spec": self.to_spec()}

    def __eq__(self, other) -> bool:
        return type(other) is type(self) and other.params == self.params

    def __hash__(self) -> int:
        return hash((type(self).__name__, self.params))
