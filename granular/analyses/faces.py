"""Face–face contacts and face–face clusters of polyhedral grains (paper, Secs. III A–C).

:class:`FaceContacts` (``face-contacts``) measures, for every contact of two
polyhedra, the face–face alignment angle ``θ_ff``; counts face–face contacts
(``θ_ff < 1°`` by default, as in the paper), ``⟨Z_ff⟩ = 2 n_ff / N``; estimates
the distribution of ``θ_ff`` (bounded kernel density); and finds the clusters
of grains joined by face–face contacts, their sizes, whether they *span* the
cell and whether they *percolate* (wrap around the periodic cell).

Contact faces and ``θ_ff``
    For a contact ``(A, B)`` let ``n_c`` be the contact normal, the unit
    direction of the contact force on ``B`` (for the overlap-volume potential
    the gradient of the intersection volume, ``Σ area · normal`` over the faces
    of the intersection polyhedron, pointing from ``A`` to ``B``; the branch
    vector where the force vanishes).  The contact face of ``A`` is the face
    whose outward normal is most aligned with ``n_c``, that of ``B`` the face
    most aligned with ``−n_c``; faces within ``1e-9`` of the best cosine all
    count (symmetric ties such as the two faces at an edge).  ``θ_ff`` is the
    smallest angle between ``n_f`` and ``−n_g`` over those candidate pairs.
    Face–face: ``θ = 0``; a 2° tilt: 2°; a cube edge on a face: 45°; a cube
    corner on a face: 54.7°.  Taking instead the minimum over *all* faces that
    bound the intersection polyhedron is not robust: when one grain overhangs
    the other, thin strips of their side faces bound the intersection too, and
    two parallel side faces would report ``θ = 0`` for a tilted contact.  The
    force direction is dominated by the faces that carry the contact.

Clusters, spanning and percolation
    Clusters are the connected components of the graph whose edges are the
    face–face contacts (``scipy.sparse.csgraph``; every grain belongs to one,
    isolated grains are clusters of size 1, so the sizes sum to ``N``).  A
    breadth-first search gives every grain of a cluster an integer image
    offset ``o`` (``o_j = o_i + n`` along an edge ``i → j`` with image shift
    ``n``).  An edge that closes a cycle has the net shift ``o_i + n − o_j``;
    a non-zero one means the cluster connects a grain to its own periodic image:
    the cluster **wraps** (percolates).  ``wrap_rank`` (0–3) is the rank of the
    set of such lattice vectors (1: wraps along one lattice direction, a
    "string"; 2: a sheet; 3: a 3-D network).  A cluster **spans** lattice
    direction ``a`` when its unwrapped grains (centroids at ``h (s + o)`` plus
    each grain's own support along the normal of the lattice planes
    ``s_a = const``) extend over at least the perpendicular width ``w_a``, or
    when it wraps along a vector with ``n_a ≠ 0``.  Spanning the cell does not
    imply percolation (physics.md; paper Ref. [36]).

Distribution of ``θ_ff``
    A Gaussian kernel density estimate bounded to ``[0, θ_max]`` by the
    reflection method (each datum also reflected about 0 and about ``θ_max``),
    bandwidth by Scott's rule ``h = σ n^(−1/5)`` (``σ`` the sample standard
    deviation, ``ddof = 1``; scipy's ``gaussian_kde`` default), unless given.
    Angles above ``θ_max`` are left out (and counted).
"""
from __future__ import annotations

from collections import deque

import numpy as np
from pydantic import Field

from .._plugin import Parameters
from .base import Analysis, AnalysisInput, contacts_of

__all__ = ["FaceContacts", "face_alignment_angles", "bounded_kde", "face_clusters"]

#: Cosine tolerance within which faces tie for the contact face.
TIE_TOLERANCE = 1e-9


# --------------------------------------------------------------------------- geometry
def face_alignment_angles(normals_a: np.ndarray, normals_b: np.ndarray, contact_normal: np.ndarray):
    """``θ_ff`` (degrees) of contacts from lab-frame face normals and contact normals.

    Parameters
    ----------
    normals_a, normals_b : ndarray (M, Fa, 3) and (M, Fb, 3)
        Outward unit face normals of grains A and B, lab frame.
    contact_normal : ndarray (M, 3)
        Unit contact normals pointing from A to B.

    Returns
    -------
    theta : ndarray (M,), degrees
    face_a, face_b : ndarray of int (M,)
        The contact faces attaining ``theta``.
    """
    na = np.asarray(normals_a, dtype=float)
    nb = np.asarray(normals_b, dtype=float)
    c = np.asarray(contact_normal, dtype=float)
    m = len(c)
    if m == 0:
        return np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    ca = np.einsum("mfk,mk->mf", na, c)
    cb = -np.einsum("mgk,mk->mg", nb, c)
    cand_a = ca >= ca.max(axis=1, keepdims=True) - TIE_TOLERANCE
    cand_b = cb >= cb.max(axis=1, keepdims=True) - TIE_TOLERANCE
    cos = -np.einsum("mfk,mgk->mfg", na, nb)                  # cos of the angle between n_f and −n_g
    cos = np.where(cand_a[:, :, None] & cand_b[:, None, :], cos, -np.inf)
    flat = cos.reshape(m, -1).argmax(axis=1)
    fa, fb = np.divmod(flat, nb.shape[1])
    best = np.clip(cos[np.arange(m), fa, fb], -1.0, 1.0)
    # arccos loses digits near 0: use the cross product there
    cr = np.linalg.norm(np.cross(na[np.arange(m), fa], -nb[np.arange(m), fb]), axis=1)
    theta = np.degrees(np.arctan2(cr, best))
    return theta, fa.astype(np.int64), fb.astype(np.int64)


def bounded_kde(x, upper: float, grid_points: int = 181, bandwidth: float | None = None):
    """Gaussian KDE on ``[0, upper]`` by reflection at both bounds; Scott bandwidth by default.

    Returns ``(grid, density, bandwidth, n_used)``; ``density`` integrates to
    1 over ``[0, upper]`` (up to double reflections, negligible for ``h ≪ upper``);
    zeros when there is no datum.
    """
    x = np.asarray(x, dtype=float)
    x = x[(x >= 0.0) & (x <= upper)]
    grid = np.linspace(0.0, upper, grid_points)
    n = len(x)
    if n == 0:
        return grid, np.zeros(grid_points), float(bandwidth or 0.0), 0
    if bandwidth is None:
        sigma = float(np.std(x, ddof=1)) if n > 1 else 0.0
        bandwidth = sigma * n ** (-0.2) if sigma > 0 else 0.01 * upper
    h = float(bandwidth)
    dens = np.zeros(grid_points)
    for mirrored in (x, -x, 2.0 * upper - x):
        z = (grid[:, None] - mirrored[None, :]) / h
        dens += np.exp(-0.5 * z * z).sum(axis=1)
    dens /= n * h * np.sqrt(2.0 * np.pi)
    return grid, dens, h, n


# --------------------------------------------------------------------------- clusters
def face_clusters(n_grains: int, i, j, shift, fractional=None, cell=None, support=None) -> dict:
    """Connected components of a contact graph on a periodic cell, with spanning and wrapping.

    Parameters
    ----------
    n_grains : int
    i, j : int arrays (E,)
        Edges (contacts) ``i — j``.
    shift : ndarray (E, 3)
        Integer image vector ``n`` of ``j`` for each edge (separation
        ``r_j − r_i + h n``).
    fractional : ndarray (N, 3), optional
        Lattice coordinates, for spanning (without them nothing spans unless it wraps).
    cell : ndarray (3, 3), optional
    support : ndarray (N, 3, 2), optional
        Extent of each grain below (``[..., 0]``, ≥ 0) and above (``[..., 1]``)
        its centroid along the unit normal of the lattice planes ``s_a = const``,
        in length units; default 0 (centroids only).

    Returns
    -------
    dict with ``labels`` (N,), ``cluster_sizes`` (C,), ``grain_cluster_size``
    (N,), ``offsets`` (N, 3, the BFS image offsets), ``wrap_rank`` (C,),
    ``wrap_vectors`` (C, 3, 3; rows a basis of the wrapping lattice vectors,
    zero rows beyond the rank), ``span_directions`` (C, 3) and ``spans`` (C,).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = int(n_grains)
    i = np.asarray(i, dtype=np.int64).reshape(-1)
    j = np.asarray(j, dtype=np.int64).reshape(-1)
    sh = np.rint(np.asarray(shift, dtype=float).reshape(-1, 3)).astype(np.int64)
    if n == 0:
        z = np.zeros(0, dtype=np.int64)
        return {"labels": z, "cluster_sizes": z, "grain_cluster_size": z, "offsets": np.zeros((0, 3), np.int64),
                "wrap_rank": z, "wrap_vectors": np.zeros((0, 3, 3), np.int64),
                "span_directions": np.zeros((0, 3), bool), "spans": np.zeros(0, bool)}
    graph = coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    n_comp, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels, minlength=n_comp)

    # adjacency with signed shifts (both directions)
    src = np.concatenate([i, j])
    dst = np.concatenate([j, i])
    dsh = np.concatenate([sh, -sh])
    order = np.argsort(src, kind="stable")
    src, dst, dsh = src[order], dst[order], dsh[order]
    start = np.searchsorted(src, np.arange(n + 1))

    offsets = np.zeros((n, 3), dtype=np.int64)
    seen = np.zeros(n, dtype=bool)
    basis = [[] for _ in range(n_comp)]
    for root in range(n):
        if seen[root]:
            continue
        c = labels[root]
        seen[root] = True
        queue = deque([root])
        while queue:
            a = queue.popleft()
            for e in range(start[a], start[a + 1]):
                b = dst[e]
                target = offsets[a] + dsh[e]
                if not seen[b]:
                    seen[b] = True
                    offsets[b] = target
                    queue.append(b)
                else:
                    cyc = target - offsets[b]
                    if cyc.any() and len(basis[c]) < 3:
                        trial = np.array(basis[c] + [cyc], dtype=float)
                        if np.linalg.matrix_rank(trial) > len(basis[c]):
                            basis[c].append(cyc.copy())
    wrap_rank = np.array([len(b) for b in basis], dtype=np.int64)
    wrap_vectors = np.zeros((n_comp, 3, 3), dtype=np.int64)
    for c, b in enumerate(basis):
        if b:
            wrap_vectors[c, :len(b)] = np.array(b)

    span = np.zeros((n_comp, 3), dtype=bool)
    span |= np.any(wrap_vectors != 0, axis=1)                 # wraps along a vector with n_a != 0
    if fractional is not None and cell is not None:
        h = np.asarray(cell, dtype=float)
        s = np.asarray(fractional, dtype=float) + offsets
        inv = np.linalg.inv(h)
        norm = np.linalg.norm(inv, axis=1)                     # 1 / w_a
        proj = s / norm[None, :]                               # distance along the unit plane normal
        sup = np.zeros((n, 3, 2)) if support is None else np.asarray(support, dtype=float)
        lo = proj - sup[:, :, 0]
        hi = proj + sup[:, :, 1]
        width = 1.0 / norm
        mins = np.full((n_comp, 3), np.inf)
        maxs = np.full((n_comp, 3), -np.inf)
        np.minimum.at(mins, labels, lo)
        np.maximum.at(maxs, labels, hi)
        span |= (maxs - mins) >= width[None, :] * (1.0 - 1e-12)
    return {"labels": labels.astype(np.int64), "cluster_sizes": sizes.astype(np.int64),
            "grain_cluster_size": sizes[labels].astype(np.int64), "offsets": offsets,
            "wrap_rank": wrap_rank, "wrap_vectors": wrap_vectors,
            "span_directions": span, "spans": span.any(axis=1)}


def _support_along_plane_normals(state) -> np.ndarray:
    """(N, 3, 2): each grain's extent below/above its centroid along the unit normals of the lattice planes."""
    from ..kernels.rotation import quat_to_matrix_np

    inv = np.linalg.inv(state.cell)
    u = inv / np.linalg.norm(inv, axis=1, keepdims=True)       # (3, 3) rows: unit normals
    n = state.n_grains
    out = np.zeros((n, 3, 2))
    for k, shape in enumerate(state.shapes):
        idx = np.flatnonzero(state.species == k)
        if not len(idx):
            continue
        verts = getattr(shape, "vertices", None)
        if verts is None or state.orientations is None or not shape.has_orientation:
            out[idx] = float(shape.circumradius)
            continue
        R = quat_to_matrix_np(state.orientations[idx])        # (m, 3, 3)
        p = np.einsum("mkl,vl,ak->mva", R, np.asarray(verts), u)   # (m, V, 3)
        out[idx, :, 0] = -p.min(axis=1)
        out[idx, :, 1] = p.max(axis=1)
    return out


# --------------------------------------------------------------------------- analysis
class FaceContactParams(Parameters):
    angle_deg: float = Field(1.0, gt=0, le=180, description="A contact with θ_ff below this angle "
                                                            "(degrees) is face–face (paper: 1°).")
    theta_max_deg: float = Field(90.0, gt=0, le=180, description="Upper bound of the θ_ff density "
                                                                 "estimate (degrees).")
    grid_points: int = Field(181, ge=2, le=100000, description="Points of the density grid on "
                                                               "[0, theta_max_deg].")
    bandwidth_deg: float | None = Field(None, gt=0, description="Kernel bandwidth (degrees); default "
                                                                "Scott's rule σ n^(-1/5).")


class FaceContacts(Analysis):
    """Face–face alignment angles, ``⟨Z_ff⟩``, their density and face–face clusters.

    See the module docstring for the criteria.  Uses contacts between grains
    that are convex polyhedra (``contacts_of``: pairs with positive overlap).
    ``⟨Z_ff⟩ = 2 n_ff / N_p`` with ``N_p`` the number of polyhedral grains.

    Returns (numbers and arrays only): ``applicable``, ``n_grains``,
    ``n_contacts``, ``theta_deg`` (per contact), ``contact_i``, ``contact_j``,
    ``contact_shift``, ``face_i``, ``face_j``, ``face_face`` (per contact),
    ``n_face_face``, ``Z_ff``, ``z_ff`` (per grain: its face–face contacts),
    ``angle_deg``; ``kde_theta_deg``, ``kde_density``,
    ``kde_bandwidth_deg``, ``n_beyond_theta_max``; ``n_clusters``,
    ``cluster_sizes`` (largest first), ``size_distribution_sizes`` /
    ``size_distribution_counts``, ``largest_cluster``,
    ``largest_cluster_fraction``, ``cluster_size`` and ``cluster_label`` (per
    grain), ``cluster_spans``, ``cluster_span_directions``,
    ``cluster_wrap_rank``, ``cluster_percolates`` (per cluster, same order as
    ``cluster_sizes``), ``n_spanning``, ``spans``, ``n_percolating``,
    ``percolates``, ``max_wrap_rank``, ``largest_spans``, ``largest_wrap_rank``.
    On a state without polyhedra: ``{"applicable": False, "n_grains": 0}``.
    """

    Params = FaceContactParams
    cost = "cheap"
    applies_to = "polyhedra"

    def compute(self, data: AnalysisInput) -> dict:
        from ..kernels.rotation import quat_to_matrix_np
        from ..geometry import is_polyhedron

        st = data.state
        poly = np.array([bool(getattr(s, "has_orientation", False)) and is_polyhedron(s) for s in st.shapes],
                        dtype=bool)
        if st.orientations is None or not poly[st.species].any():
            return {"applicable": False, "n_grains": 0}
        try:
            c = contacts_of(data)
        except NotImplementedError:
            return {"applicable": False, "n_grains": 0}
        ci, cj = np.asarray(c.i, dtype=np.int64), np.asarray(c.j, dtype=np.int64)
        csh = np.asarray(c.shift, dtype=float).reshape(-1, 3)
        keep = poly[st.species[ci]] & poly[st.species[cj]]
        ci, cj, csh = ci[keep], cj[keep], csh[keep]
        force = np.asarray(c.force, dtype=float).reshape(-1, 3)[keep]
        branch = np.asarray(c.branch, dtype=float).reshape(-1, 3)[keep]
        m = len(ci)
        fn = np.linalg.norm(force, axis=1)
        bn = np.linalg.norm(branch, axis=1)
        normal = np.where((fn > 0)[:, None], force / np.where(fn > 0, fn, 1.0)[:, None],
                          branch / np.where(bn > 0, bn, 1.0)[:, None])

        theta = np.zeros(m)
        fa = np.zeros(m, dtype=np.int64)
        fb = np.zeros(m, dtype=np.int64)
        R = quat_to_matrix_np(st.orientations)
        sa, sb = st.species[ci], st.species[cj]
        for ka, kb in {(int(a), int(b)) for a, b in zip(sa, sb)}:
            sel = np.flatnonzero((sa == ka) & (sb == kb))
            na = np.einsum("mkl,fl->mfk", R[ci[sel]], np.asarray(st.shapes[ka].face_normals))
            nb = np.einsum("mkl,gl->mgk", R[cj[sel]], np.asarray(st.shapes[kb].face_normals))
            theta[sel], fa[sel], fb[sel] = face_alignment_angles(na, nb, normal[sel])

        p = self.params
        ff = theta < p.angle_deg
        n_poly = int(poly[st.species].sum())
        grid, dens, bw, used = bounded_kde(theta, p.theta_max_deg, p.grid_points, p.bandwidth_deg)

        cl = face_clusters(st.n_grains, ci[ff], cj[ff], csh[ff], st.fractional, st.cell,
                           _support_along_plane_normals(st))
        sizes = cl["cluster_sizes"]
        order = np.lexsort((np.arange(len(sizes)), -sizes))       # largest first, stable
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        sd_sizes, sd_counts = np.unique(sizes, return_counts=True)
        wrap = cl["wrap_rank"][order]
        spans = cl["spans"][order]
        return {
            "applicable": True, "n_grains": n_poly, "n_contacts": int(m),
            "theta_deg": theta, "contact_i": ci, "contact_j": cj, "contact_shift": csh,
            "face_i": fa, "face_j": fb, "face_face": ff,
            "n_face_face": int(ff.sum()), "Z_ff": 2.0 * float(ff.sum()) / n_poly, "angle_deg": p.angle_deg,
            # per grain: its face–face contacts (their mean over the polyhedra is Z_ff)
            "z_ff": np.bincount(np.concatenate([ci[ff], cj[ff]]), minlength=st.n_grains).astype(np.int64),
            "kde_theta_deg": grid, "kde_density": dens, "kde_bandwidth_deg": float(bw),
            "n_beyond_theta_max": int(m - used),
            "n_clusters": int(len(sizes)), "cluster_sizes": sizes[order],
            "size_distribution_sizes": sd_sizes, "size_distribution_counts": sd_counts,
            "largest_cluster": int(sizes.max()), "largest_cluster_fraction": float(sizes.max() / st.n_grains),
            "cluster_size": cl["grain_cluster_size"], "cluster_label": rank[cl["labels"]],
            "cluster_spans": spans, "cluster_span_directions": cl["span_directions"][order],
            "cluster_wrap_rank": wrap, "cluster_percolates": wrap > 0,
            "n_spanning": int(spans.sum()), "spans": bool(spans.any()),
            "n_percolating": int((wrap > 0).sum()), "percolates": bool((wrap > 0).any()),
            "max_wrap_rank": int(wrap.max()), "largest_spans": bool(spans[0]),
            "largest_wrap_rank": int(wrap[0]),
        }
