"""Spheres: analytic, no orientation."""
from __future__ import annotations

import math

from pydantic import Field

from .._plugin import Parameters
from .base import Shape


class SphereParams(Parameters):
    diameter: float = Field(1.0, ge=1e-10, le=1e10, description="Diameter, in length units (1e-10 … 1e10).")


class Sphere(Shape):
    """A sphere of the given diameter.  Carries no orientation variables."""

    Params = SphereParams
    kind = "sphere"
    has_orientation = False

    @property
    def diameter(self) -> float:
        return self.params.diameter

    @property
    def volume(self) -> float:
        return math.pi / 6.0 * self.params.diameter ** 3

    @property
    def circumradius(self) -> float:
        return 0.5 * self.params.diameter

    @property
    def inradius(self) -> float:
        return 0.5 * self.params.diameter

    def species_record(self) -> dict:
        return {**super().species_record(), "diameter": self.params.diameter}
