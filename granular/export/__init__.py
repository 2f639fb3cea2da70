"""Export granular run files to the anisotropic-particle ecosystem, and render them.

* :mod:`granular.export.gsd` — HOOMD's GSD format (HOOMD-blue, OVITO, freud,
  fresnel, signac tools): :func:`export_gsd`, :func:`write_gsd`,
  :func:`read_gsd_state`, and the box conventions (:func:`upper_triangular`,
  :func:`box_from_cell`, :func:`cell_from_box`).
* :mod:`granular.export.xyz` — extended XYZ (ASE, OVITO): :func:`export_xyz`,
  :func:`write_xyz`, :func:`read_xyz_state`.
* :mod:`granular.export.render` — a headless matplotlib picture of a packing:
  :func:`render_run`, :func:`render_state`.

Conventions (see ``docs/export.md``): granular's cell ``h`` has the lattice
vectors as *columns*; GSD/freud/LAMMPS use an upper-triangular box, reached by
the rotation ``R`` of ``h = R h_tri`` (QR with a positive diagonal), and every
position and orientation is rotated by ``Rᵀ``.  Extended XYZ takes a general
cell, written with the lattice vectors as *rows* and no rotation.

Importing this package is cheap: nothing (not even NumPy) loads until a
function is used; ``gsd`` and ``matplotlib`` load only inside the functions
that need them.
"""
from __future__ import annotations

from .._lazy import lazy_attributes

_LAZY = {
    "export_gsd": "granular.export.gsd",
    "write_gsd": "granular.export.gsd",
    "read_gsd_state": "granular.export.gsd",
    "gsd_frame_data": "granular.export.gsd",
    "upper_triangular": "granular.export.gsd",
    "box_from_cell": "granular.export.gsd",
    "cell_from_box": "granular.export.gsd",
    "rotate_quaternions": "granular.export.gsd",
    "type_names": "granular.export.gsd",
    "type_shape": "granular.export.gsd",
    "export_xyz": "granular.export.xyz",
    "write_xyz": "granular.export.xyz",
    "read_xyz_state": "granular.export.xyz",
    "render_run": "granular.export.render",
    "render_state": "granular.export.render",
}

__all__ = sorted(_LAZY)


__getattr__, __dir__ = lazy_attributes(__name__, _LAZY)
