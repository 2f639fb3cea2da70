"""Contact types of polyhedra and the constraint count per grain (``constraints``).

Rule (fixed before looking at any packing)
------------------------------------------
For a contact of grains A and B let ``n`` be the contact normal from A to B (the direction of
the contact force on B, the branch vector where it vanishes).  The *feature* of A in the
contact is the set of A's vertices within ``t_A = 2 R_A sin θ_tol`` of A's supporting plane
normal to ``n`` (``R_A`` its circumradius, so a face — at most ``2 R_A`` across — tilted by
less than ``θ_tol`` from the contact plane is still a face); that of B likewise along ``−n``.
The feature's dimension is that of the affine hull of its vertices: 0 (a vertex), 1 (an edge,
or collinear vertices), 2 (a face).  The type follows from the pair of dimensions:

==============  =========  ===========  =====================================================
dimensions      type        constraints  reason
==============  =========  ===========  =====================================================
(0, 2)          vertex-face       1      a point contact: one normal constraint
(1, 1) crossing edge-edge         1      point contact of two crossing edges
(1, 2)          edge-face         2      line contact: normal motion and one tilt
(2, 2)          face-face         3      area contact: normal motion and two tilts
(0, 0), (0, 1)  degenerate        1      vertex–vertex, vertex–edge: point contacts
(1, 1) parallel degenerate        2      parallel edges (within ``θ_tol``): a line contact
==============  =========  ===========  =====================================================

Every contact counts for both its grains, so the constraint number per grain is
``z_c = 2 Σ_c w_c / N`` (rattlers removed, :func:`granular.contacts.rattlers`), to be set
beside the isostatic 12 of rigid frictionless polyhedra, as the contact number ``Z`` is.  The
default ``θ_tol`` = 1° is the paper's face–face threshold (``face-contacts``).  The rule reads
the geometry of the contacting features, not the overlap depth: it classifies the contact the
grains would make at vanishing overlap.
"""
from __future__ import annotations

import numpy as np
from pydantic import Field

from .._plugin import Parameters
from .base import Analysis, AnalysisInput, contacts_of

__all__ = ["Constraints", "classify_contact", "TYPES", "WEIGHTS"]

#: Contact types, in the order of the summary's counts.
TYPES = ("vertex-face", "edge-edge", "edge-face", "face-face", "vertex-vertex", "vertex-edge",
         "edge-edge-parallel")
#: Constraints of each type.
WEIGHTS = {"vertex-face": 1, "edge-edge": 1, "edge-face": 2, "face-face": 3, "vertex-vertex": 1,
           "vertex-edge": 1, "edge-edge-parallel": 2}
DEGENERATE = ("vertex-vertex", "vertex-edge", "edge-edge-parallel")


def _feature(vertices: np.ndarray, direction: np.ndarray, tol: float):
    """Vertices of the supporting feature along ``direction``; its dimension and, for an edge,
    its unit direction."""
    h = vertices @ direction
    f = vertices[h >= h.max() - tol]
    if len(f) == 1:
        return 0, None
    c = f - f.mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False)
    _, _, vt = np.linalg.svd(c)
    size = float(sv[0])
    if len(sv) < 2 or sv[1] <= 1e-6 * size + tol:
        return 1, vt[0]
    return 2, None


def classify_contact(vertices_a, vertices_b, normal, tol_a: float, tol_b: float,
                     parallel_deg: float = 1.0) -> str:
    """Type of one contact (module docstring).

    Parameters
    ----------
    vertices_a, vertices_b : ndarray (Va, 3), (Vb, 3)
        Lab-frame vertices of A and B (B at its image position).
    normal : ndarray (3,)
        Unit contact normal from A to B.
    tol_a, tol_b : float
        Height tolerances of the features (length).
    parallel_deg : float
        Two edges within this angle are parallel.
    """
    n = np.asarray(normal, dtype=float)
    da, ea = _feature(np.asarray(vertices_a, dtype=float), n, tol_a)
    db, eb = _feature(np.asarray(vertices_b, dtype=float), -n, tol_b)
    lo, hi = sorted((da, db))
    if (lo, hi) == (0, 2):
        return "vertex-face"
    if (lo, hi) == (1, 2):
        return "edge-face"
    if (lo, hi) == (2, 2):
        return "face-face"
    if (lo, hi) == (1, 1):
        s = float(np.linalg.norm(np.cross(ea, eb)))
        return "edge-edge-parallel" if s < np.sin(np.radians(parallel_deg)) else "edge-edge"
    if (lo, hi) == (0, 0):
        return "vertex-vertex"
    return "vertex-edge"


class ConstraintParams(Parameters):
    angle_deg: float = Field(1.0, gt=0, lt=45, description="Tilt below which a face (edge) still counts "
                             "as a face (edge) of the contact, and edges count as parallel (degrees).")
    min_contacts: int | None = Field(None, ge=1, description="Rattler threshold (default 7 for grains "
                                     "with orientations, 4 for spheres).")


class Constraints(Analysis):
    """Contact types and constraints per grain of a packing of polyhedra (module docstring).

    Returns ``type_counts`` (per type, in the order of :data:`TYPES`: vertex-face, edge-edge,
    edge-face, face-face, vertex-vertex, vertex-edge, edge-edge-parallel), ``contact_type`` (index into
    :data:`TYPES` per contact, with ``contact_i``, ``contact_j``), ``constraint_number``
    ``z_c = 2 Σ w / N`` and the contact number ``Z`` (non-rattlers), ``constraint_deficit``
    ``12 − z_c``, ``contact_deficit`` ``12 − Z``, ``grain_constraints`` (per grain, 0 for
    rattlers), ``n_degenerate``.  Without polyhedra: ``{"applicable": False}``.
    """

    Params = ConstraintParams
    cost = "cheap"                 # a few vertex tests per contact: 1.3 s for 1600 cubes
    applies_to = "polyhedra"

    def compute(self, data: AnalysisInput) -> dict:
        from ..contacts import default_min_contacts, rattlers
        from ..geometry import is_polyhedron
        from ..kernels.rotation import quat_to_matrix_np

        st = data.state
        poly = np.array([bool(getattr(s, "has_orientation", False)) and is_polyhedron(s) for s in st.shapes],
                        dtype=bool)
        if st.orientations is None or not poly[st.species].all():
            return {"applicable": False}
        c = contacts_of(data)
        zmin = self.params.min_contacts or default_min_contacts(st)
        rat = rattlers(st.n_grains, c, zmin)
        ci, cj = np.asarray(c.i, dtype=np.int64), np.asarray(c.j, dtype=np.int64)
        force = np.asarray(c.force, dtype=float).reshape(-1, 3)
        branch = np.asarray(c.branch, dtype=float).reshape(-1, 3)
        R = quat_to_matrix_np(st.orientations)
        sin_t = np.sin(np.radians(self.params.angle_deg))
        types = np.zeros(len(ci), dtype=np.int64)
        for k in range(len(ci)):
            a, b = ci[k], cj[k]
            sa, sb = st.shapes[st.species[a]], st.shapes[st.species[b]]
            va = np.asarray(sa.vertices) @ R[a].T
            vb = np.asarray(sb.vertices) @ R[b].T + branch[k]
            fnorm = np.linalg.norm(force[k])
            nvec = force[k] / fnorm if fnorm > 0 else branch[k] / np.linalg.norm(branch[k])
            t = classify_contact(va, vb, nvec, 2.0 * float(sa.circumradius) * sin_t,
                                 2.0 * float(sb.circumradius) * sin_t, self.params.angle_deg)
            types[k] = TYPES.index(t)
        w = np.array([WEIGHTS[t] for t in TYPES])[types] if len(types) else np.zeros(0, dtype=np.int64)
        alive = rat.alive
        keep = alive[ci] & alive[cj]
        per_grain = (np.bincount(ci[keep], weights=w[keep], minlength=st.n_grains)
                     + np.bincount(cj[keep], weights=w[keep], minlength=st.n_grains))
        n_alive = int(alive.sum())
        zc = float(per_grain[alive].mean()) if n_alive else 0.0
        counts = np.bincount(types[keep], minlength=len(TYPES)) if len(types) else np.zeros(len(TYPES), int)
        out = {"applicable": True, "n_grains": int(st.n_grains), "n_rattlers": int(rat.n_rattlers),
               "n_contacts": int(keep.sum()), "contact_number": float(rat.contact_number),
               "constraint_number": zc, "constraint_deficit": 12.0 - zc,
               "contact_deficit": 12.0 - float(rat.contact_number),
               "type_counts": counts,
               "n_degenerate": int(sum(counts[TYPES.index(t)] for t in DEGENERATE)),
               "contact_i": ci, "contact_j": cj, "contact_type": types,
               "grain_constraints": per_grain, "angle_deg": float(self.params.angle_deg)}
        for name, n in zip(TYPES, counts):
            out["n_" + name.replace("-", "_")] = int(n)
        return out
