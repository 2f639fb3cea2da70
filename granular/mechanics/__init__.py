"""Mechanics of a jammed packing: Hessian of the enthalpy, elastic moduli, vibrational modes.

* :mod:`granular.mechanics.hessian` — the sparse Hessian of ``H`` in the flat variables
  ``[s | ω | ε]`` by coloured central differences of the exact gradient.
* :mod:`granular.mechanics.moduli` — the relaxed (non-affine) elastic tensor, bulk and shear
  moduli, as stress–strain coefficients of a stress step.
* :mod:`granular.mechanics.modes` — the mass/inertia-weighted spectrum, participation ratios
  and the zero modes of the stiffness part of the Hessian.

See docs/mechanics.md for the conventions and the validations.  Nothing here is imported by
the run loop; the analyses ``hessian``, ``moduli`` and ``modes`` run only when named.
"""
