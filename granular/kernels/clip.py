"""Intersection volume of two convex polyhedra and its exact gradient (numba, float64).

The clipper follows r3d (Powell & Abel, J. Comput. Phys. 297, 340 (2015)): a
polyhedron is a vertex graph in which every vertex has exactly three
neighbours, ordered so that a face is traced by the rule "arriving at ``v``
from ``nbr[v, k]``, leave along ``nbr[v, (k + 1) % 3]``".  Vertices of higher
degree are split into coincident degree-3 vertices joined by zero-length
edges.  Clipping by a plane computes one signed distance per vertex
(``s = n·x − d``, outside when ``s > 0``, no epsilon), interpolates each new
vertex from the inside end of a cut edge toward the outside end, links the new
vertices around the cap face and compacts the graph.  Because every decision
is a single sign test on a single number, the graph stays a closed, 3-regular
surface in every degenerate case (coplanar faces, edge on face, vertex on
vertex, coincident grains): no polygon is lost or doubled.

Each directed edge ``v → nbr[v, k]`` carries the label ``flab[v, k]`` of the
face it bounds: ``0 … F_A − 1`` for faces of polyhedron A, ``−1 − k`` for the
clipping plane ``k`` of polyhedron B.  One traversal of the clipped graph then
gives, face by face, the area vector ``a_f = n_f area_f`` and first moment
``∫_f x dA``, hence

* ``V = (1/3) Σ_f ∫_f x·n dA``;
* ``∂V/∂t_B = Σ_{f from B} a_f`` (translation of B), ``∂V/∂t_A = −∂V/∂t_B``;
* ``∂V/∂ω_B = Σ_{f from B} ∫_f (x − c_B) dA × n_f`` (small lab-frame rotation of
  B about its centroid), and the same over A's faces about ``c_A`` for A.

Plane data convention: a polyhedron is ``{x : n_f·x ≤ d_f}``, normals outward
and unit.  All geometry of a pair is expressed in a frame centred on A's
centroid (A at the origin, B at ``dvec``), which keeps coordinates small.

Packed shape arrays (see :func:`pack_polyhedron`):

``verts`` (V, 3)
    body-frame vertices (centroid at the origin);
``normals`` (F, 3), ``offsets`` (F,)
    body-frame face planes;
``gvmap`` (G,)
    for each graph vertex (after splitting), its vertex in ``verts``;
``gnbr`` (G, 3), ``gflab`` (G, 3)
    graph neighbours and directed-edge face labels.

Several species are concatenated with offset arrays (:func:`pack_species`).

References
----------
D. Powell, T. Abel, "An exact general remeshing scheme applied to physically
conservative voxelization", J. Comput. Phys. 297, 340 (2015) (r3d).
"""
from __future__ import annotations

import numpy as np

from .._numba import jit, prange
from .borrow import borrow
from .pairs import add_pair, add_pair_torques
from .rotation import quat_to_matrix

#: Length of the result vector written by :func:`clip_reduce` / :func:`pair_overlap`:
#: ``[V, ∂V/∂t_B (3), Σ_A a_f (3), ∂V/∂ω_A (3), ∂V/∂ω_B (3)]``.
RESULT_SIZE = 13


# --------------------------------------------------------------------------------------
# packing (plain Python, once per species)
# --------------------------------------------------------------------------------------
def pack_polyhedron(vertices, faces, normals, offsets):
    """Pack a convex polyhedron into the arrays the clip kernel reads.

    Parameters
    ----------
    vertices : array_like, shape (V, 3)
        Body-frame vertices, centroid at the origin.
    faces : sequence of int arrays
        Vertex indices of each face, counter-clockwise seen from outside.
    normals : array_like, shape (F, 3)
        Outward unit normals.
    offsets : array_like, shape (F,)
        Plane offsets: the inside is ``n·x ≤ d``.

    Returns
    -------
    dict
        ``verts, normals, offsets, gvmap, gnbr, gflab`` (float64 / int64,
        contiguous).  Every graph vertex has degree 3: a vertex of degree
        ``k > 3`` becomes ``k − 2`` coincident graph vertices joined by
        zero-length edges (as r3d's initialisation does).
    """
    verts = np.ascontiguousarray(vertices, dtype=np.float64)
    normals = np.ascontiguousarray(normals, dtype=np.float64)
    offsets = np.ascontiguousarray(offsets, dtype=np.float64)
    nv = verts.shape[0]
    succ = [dict() for _ in range(nv)]   # succ[v][a] = b: around v, b follows a
    elab = [dict() for _ in range(nv)]   # elab[v][b] = face holding the directed edge v→b
    for f, face in enumerate(faces):
        face = [int(x) for x in face]
        m = len(face)
        if m < 3:
            raise ValueError(f"face {f} has fewer than three vertices")
        for k in range(m):
            a, v, b = face[k - 1], face[k], face[(k + 1) % m]
            if a in succ[v] or b in elab[v]:
                raise ValueError("faces are not a consistently oriented closed surface")
            succ[v][a] = b
            elab[v][b] = f
    cycles = []
    for v in range(nv):
        if len(succ[v]) < 3:
            raise ValueError(f"vertex {v} has degree {len(succ[v])} < 3")
        start = min(succ[v])
        cyc = [start]
        while True:
            nxt = succ[v][cyc[-1]]
            if nxt == start:
                break
            cyc.append(nxt)
            if len(cyc) > len(succ[v]):
                break
        if len(cyc) != len(succ[v]) or set(cyc) != set(succ[v].values()):
            raise ValueError(f"the faces around vertex {v} do not form a single fan")
        cycles.append(cyc)
    # graph vertices: copies of each vertex
    base = np.zeros(nv + 1, dtype=np.int64)
    for v in range(nv):
        base[v + 1] = base[v] + max(1, len(cycles[v]) - 2)
    ng = int(base[nv])
    holder = [dict() for _ in range(nv)]   # holder[v][u] = graph vertex (copy of v) adjacent to u
    entries = [None] * ng                  # per graph vertex: list of ("o", u) or ("c", g)
    labels = np.zeros((ng, 3), dtype=np.int64)
    gvmap = np.zeros(ng, dtype=np.int64)
    for v in range(nv):
        n = cycles[v]
        d = len(n)
        L = [elab[v][u] for u in n]
        c = [int(base[v]) + i for i in range(max(1, d - 2))]
        for g in c:
            gvmap[g] = v
        if d == 3:
            entries[c[0]] = [("o", n[0]), ("o", n[1]), ("o", n[2])]
            labels[c[0]] = L
            for u in n:
                holder[v][u] = c[0]
            continue
        for i, g in enumerate(c):
            if i == 0:
                entries[g] = [("o", n[0]), ("o", n[1]), ("c", c[1])]
                labels[g] = [L[0], L[1], L[2]]
            elif i == d - 3:
                entries[g] = [("c", c[i - 1]), ("o", n[d - 2]), ("o", n[d - 1])]
                labels[g] = [L[0], L[d - 2], L[d - 1]]
            else:
                entries[g] = [("c", c[i - 1]), ("o", n[i + 1]), ("c", c[i + 1])]
                labels[g] = [L[0], L[i + 1], L[i + 2]]
        holder[v][n[0]] = c[0]
        holder[v][n[1]] = c[0]
        for k in range(2, d - 2):
            holder[v][n[k]] = c[k - 1]
        holder[v][n[d - 2]] = c[d - 3]
        holder[v][n[d - 1]] = c[d - 3]
    gnbr = np.zeros((ng, 3), dtype=np.int64)
    for g in range(ng):
        v = gvmap[g]
        for k, (kind, u) in enumerate(entries[g]):
            gnbr[g, k] = holder[u][v] if kind == "o" else u
    return dict(verts=verts, normals=normals, offsets=offsets, gvmap=gvmap,
                gnbr=np.ascontiguousarray(gnbr), gflab=np.ascontiguousarray(labels))


def pack_shape(shape):
    """:func:`pack_polyhedron` of a shape with ``vertices``, ``faces``, ``face_normals``, ``face_offsets``."""
    return pack_polyhedron(shape.vertices, shape.faces, shape.face_normals, shape.face_offsets)


def pack_species(packed):
    """Concatenate packed polyhedra (a list of :func:`pack_polyhedron` dicts).

    Returns
    -------
    dict
        ``voff, verts, foff, normals, offsets, goff, gvmap, gnbr, gflab``: species
        ``s`` owns rows ``voff[s]:voff[s+1]`` of ``verts``, ``foff[s]:foff[s+1]``
        of ``normals``/``offsets`` and ``goff[s]:goff[s+1]`` of the graph arrays
        (whose indices are local to the species).
    """
    def offs(key):
        o = np.zeros(len(packed) + 1, dtype=np.int64)
        for s, p in enumerate(packed):
            o[s + 1] = o[s] + p[key].shape[0]
        return o

    return dict(
        voff=offs("verts"), verts=np.ascontiguousarray(np.concatenate([p["verts"] for p in packed])),
        foff=offs("normals"), normals=np.ascontiguousarray(np.concatenate([p["normals"] for p in packed])),
        offsets=np.ascontiguousarray(np.concatenate([p["offsets"] for p in packed])),
        goff=offs("gvmap"), gvmap=np.ascontiguousarray(np.concatenate([p["gvmap"] for p in packed])),
        gnbr=np.ascontiguousarray(np.concatenate([p["gnbr"] for p in packed])),
        gflab=np.ascontiguousarray(np.concatenate([p["gflab"] for p in packed])),
    )


# --------------------------------------------------------------------------------------
# kernels
#
# The inner kernels read the per-grain lab-frame tables directly (``rv[g, v, :]``,
# ``rn[g, f, :]``) with explicit offsets instead of slicing, and are inlined into
# the pair loop: array views and many-argument calls cost ~0.1 µs each per pair.
# --------------------------------------------------------------------------------------
@jit(inline=True)
def _link_cap(nbr, flab, onv, nv):
    """Link new vertices ``onv … nv − 1`` around the cap face (r3d); set their labels."""
    for vstart in range(onv, nv):
        vcur = vstart
        vnext = nbr[vcur, 0]
        while True:
            np_ = 0
            while nbr[vnext, np_] != vcur:
                np_ += 1
            vcur = vnext
            np_ += 1
            if np_ == 3:
                np_ = 0
            vnext = nbr[vcur, np_]
            if vcur >= onv:
                break
        nbr[vstart, 2] = vcur
        nbr[vcur, 1] = vstart
        flab[vstart, 0] = flab[vcur, 1]


@jit(inline=True)
def clip_reduce(rv, a, nva, gvmap, gnbr, gflab, g0, ng, rn, b, pd, order, nord, dx, dy, dz,
                pos, nbr, flab, sd, idx, out):
    """Clip polyhedron A by planes of B and reduce the result in one pass.

    Parameters
    ----------
    rv : (N, Vmax, 3) float64
        Lab-frame vertices of every grain relative to its centroid; A is grain ``a``.
    a, nva : int
        A's grain index and vertex count.
    gvmap, gnbr, gflab : (ΣG,), (ΣG, 3), (ΣG, 3) int64
        Species vertex graphs; A's graph is rows ``g0 : g0 + ng`` (indices local).
    rn : (N, Fmax, 3) float64
        Lab-frame face normals of every grain; B is grain ``b``.
    pd : (≥ F_B,) float64
        B's plane offsets in the pair frame (A's centroid at the origin).
    order : (≥ nord,) int64
        B's planes to clip by, in order (others are skipped).
    dx, dy, dz : float
        B's centroid in the pair frame.
    pos, nbr, flab, sd, idx : work buffers (cap, 3), (cap, 3), (cap, 3), (cap,), (cap, 3)
    out : (13,) float64
        Written: ``[V, ∂V/∂t_B (3), Σ_{A faces} a_f (3), ∂V/∂ω_A (about A's
        centroid, 3), ∂V/∂ω_B (about B's centroid, 3)]``.

    Returns
    -------
    int
        0 on success (including an empty intersection), 1 if the work buffers
        overflowed (``out`` is then zero).
    """
    for q in range(RESULT_SIZE):
        out[q] = 0.0
    cap = pos.shape[0]
    if ng > cap or nva > cap:
        return 1
    if nord == 0:
        # A lies inside every plane of B: A itself is the intersection
        for v in range(ng):
            o = gvmap[g0 + v]
            pos[v, 0] = rv[a, o, 0]
            pos[v, 1] = rv[a, o, 1]
            pos[v, 2] = rv[a, o, 2]
            nbr[v, 0] = gnbr[g0 + v, 0]
            nbr[v, 1] = gnbr[g0 + v, 1]
            nbr[v, 2] = gnbr[g0 + v, 2]
            flab[v, 0] = gflab[g0 + v, 0]
            flab[v, 1] = gflab[g0 + v, 1]
            flab[v, 2] = gflab[g0 + v, 2]
        nv = ng
    else:
        # first (most separating) plane: clip straight from the species graph, copying
        # only the kept vertices (no copy and compaction of the whole of A)
        k = order[0]
        nx = rn[b, k, 0]
        ny = rn[b, k, 1]
        nz = rn[b, k, 2]
        d = pd[k]
        for v in range(nva):
            sd[v] = nx * rv[a, v, 0] + ny * rv[a, v, 1] + nz * rv[a, v, 2] - d
        cnt = 0
        for g in range(ng):
            if sd[gvmap[g0 + g]] > 0.0:
                idx[g, 0] = -1
            else:
                idx[g, 0] = cnt
                cnt += 1
        if cnt == 0:
            return 0
        onv = cnt
        nv = cnt
        for g in range(ng):
            t0 = idx[g, 0]
            if t0 < 0:
                continue
            o = gvmap[g0 + g]
            sv = sd[o]
            pos[t0, 0] = rv[a, o, 0]
            pos[t0, 1] = rv[a, o, 1]
            pos[t0, 2] = rv[a, o, 2]
            for p in range(3):
                u = gnbr[g0 + g, p]
                lab = gflab[g0 + g, p]
                flab[t0, p] = lab
                iu = idx[u, 0]
                if iu >= 0:
                    nbr[t0, p] = iu
                else:
                    if nv >= cap:
                        for q in range(RESULT_SIZE):
                            out[q] = 0.0
                        return 1
                    ou = gvmap[g0 + u]
                    t = sv / (sv - sd[ou])
                    pos[nv, 0] = rv[a, o, 0] + t * (rv[a, ou, 0] - rv[a, o, 0])
                    pos[nv, 1] = rv[a, o, 1] + t * (rv[a, ou, 1] - rv[a, o, 1])
                    pos[nv, 2] = rv[a, o, 2] + t * (rv[a, ou, 2] - rv[a, o, 2])
                    nbr[nv, 0] = t0
                    nbr[nv, 1] = -1
                    nbr[nv, 2] = -1
                    flab[nv, 1] = lab
                    flab[nv, 2] = -1 - k
                    nbr[t0, p] = nv
                    nv += 1
        _link_cap(nbr, flab, onv, nv)
    for kk in range(1, nord):
        k = order[kk]
        nx = rn[b, k, 0]
        ny = rn[b, k, 1]
        nz = rn[b, k, 2]
        d = pd[k]
        nout = 0
        for v in range(nv):
            s = nx * pos[v, 0] + ny * pos[v, 1] + nz * pos[v, 2] - d
            sd[v] = s
            if s > 0.0:
                nout += 1
        if nout == 0:
            continue
        if nout == nv:
            return 0
        onv = nv
        # new vertices on the cut edges, interpolated from the inside end
        for v in range(onv):
            sv = sd[v]
            if sv > 0.0:
                continue
            for p in range(3):
                o = nbr[v, p]
                so = sd[o]
                if so > 0.0:
                    if nv >= cap:
                        for q in range(RESULT_SIZE):
                            out[q] = 0.0
                        return 1
                    t = sv / (sv - so)
                    pos[nv, 0] = pos[v, 0] + t * (pos[o, 0] - pos[v, 0])
                    pos[nv, 1] = pos[v, 1] + t * (pos[o, 1] - pos[v, 1])
                    pos[nv, 2] = pos[v, 2] + t * (pos[o, 2] - pos[v, 2])
                    nbr[nv, 0] = v
                    nbr[nv, 1] = -1
                    nbr[nv, 2] = -1
                    flab[nv, 1] = flab[v, p]
                    flab[nv, 2] = -1 - k
                    sd[nv] = 0.0
                    nbr[v, p] = nv
                    nv += 1
        _link_cap(nbr, flab, onv, nv)
        # compact: drop the clipped vertices and re-index
        cnt = 0
        for v in range(nv):
            if sd[v] > 0.0:
                idx[v, 0] = -1
            else:
                if cnt != v:
                    pos[cnt, 0] = pos[v, 0]
                    pos[cnt, 1] = pos[v, 1]
                    pos[cnt, 2] = pos[v, 2]
                    nbr[cnt, 0] = nbr[v, 0]
                    nbr[cnt, 1] = nbr[v, 1]
                    nbr[cnt, 2] = nbr[v, 2]
                    flab[cnt, 0] = flab[v, 0]
                    flab[cnt, 1] = flab[v, 1]
                    flab[cnt, 2] = flab[v, 2]
                idx[v, 0] = cnt
                cnt += 1
        nv = cnt
        for v in range(nv):
            nbr[v, 0] = idx[nbr[v, 0], 0]
            nbr[v, 1] = idx[nbr[v, 1], 0]
            nbr[v, 2] = idx[nbr[v, 2], 0]

    # ---- reduction: walk every face once, about o = first vertex -------------------
    ox = pos[0, 0]
    oy = pos[0, 1]
    oz = pos[0, 2]
    for v in range(nv):
        idx[v, 0] = 0
        idx[v, 1] = 0
        idx[v, 2] = 0
    vol = 0.0
    sbx = 0.0
    sby = 0.0
    sbz = 0.0
    sax = 0.0
    say = 0.0
    saz = 0.0
    max_ = 0.0
    may = 0.0
    maz = 0.0
    mbx = 0.0
    mby = 0.0
    mbz = 0.0
    for v0 in range(nv):
        for p0 in range(3):
            if idx[v0, p0] != 0:
                continue
            lab = flab[v0, p0]
            idx[v0, p0] = 1
            x0 = pos[v0, 0] - ox
            y0 = pos[v0, 1] - oy
            z0 = pos[v0, 2] - oz
            vcur = v0
            vnext = nbr[v0, p0]
            ax_ = pos[vnext, 0] - ox - x0
            ay_ = pos[vnext, 1] - oy - y0
            az_ = pos[vnext, 2] - oz - z0
            cx = 0.0
            cy = 0.0
            cz = 0.0
            mx = 0.0
            my = 0.0
            mz = 0.0
            while True:
                np_ = 0
                while nbr[vnext, np_] != vcur:
                    np_ += 1
                vcur = vnext
                pc = np_ + 1
                if pc == 3:
                    pc = 0
                idx[vcur, pc] = 1
                vnext = nbr[vcur, pc]
                if vnext == v0:
                    break
                bx_ = pos[vnext, 0] - ox - x0
                by_ = pos[vnext, 1] - oy - y0
                bz_ = pos[vnext, 2] - oz - z0
                tx = ay_ * bz_ - az_ * by_
                ty = az_ * bx_ - ax_ * bz_
                tz = ax_ * by_ - ay_ * bx_
                cx += tx
                cy += ty
                cz += tz
                ux = ax_ + bx_
                uy = ay_ + by_
                uz = az_ + bz_
                mx += uy * tz - uz * ty
                my += uz * tx - ux * tz
                mz += ux * ty - uy * tx
                ax_ = bx_
                ay_ = by_
                az_ = bz_
            # triangle fan from x0: area vector c/2, first moment x0 × c/2 + Σ(a+b)×t/6 (× n
            # implied by t), volume x0·c/6
            vol += x0 * cx + y0 * cy + z0 * cz
            fx = 0.5 * (y0 * cz - z0 * cy) + mx / 6.0
            fy = 0.5 * (z0 * cx - x0 * cz) + my / 6.0
            fz = 0.5 * (x0 * cy - y0 * cx) + mz / 6.0
            if lab < 0:
                sbx += 0.5 * cx
                sby += 0.5 * cy
                sbz += 0.5 * cz
                mbx += fx
                mby += fy
                mbz += fz
            else:
                sax += 0.5 * cx
                say += 0.5 * cy
                saz += 0.5 * cz
                max_ += fx
                may += fy
                maz += fz
    out[0] = vol / 6.0
    out[1] = sbx
    out[2] = sby
    out[3] = sbz
    out[4] = sax
    out[5] = say
    out[6] = saz
    # moments about A's centroid (origin) and about B's centroid: M_c = M_o + (o − c) × S
    out[7] = max_ + (oy * saz - oz * say)
    out[8] = may + (oz * sax - ox * saz)
    out[9] = maz + (ox * say - oy * sax)
    qx = ox - dx
    qy = oy - dy
    qz = oz - dz
    out[10] = mbx + (qy * sbz - qz * sby)
    out[11] = mby + (qz * sbx - qx * sbz)
    out[12] = mbz + (qx * sby - qy * sbx)
    return 0


@jit
def species_inradius(foff, offsets):
    """Radius of the largest ball about each species' centroid inside it (its smallest plane offset)."""
    ns = foff.shape[0] - 1
    rin = np.empty(ns)
    for s in range(ns):
        m = np.inf
        for f in range(foff[s], foff[s + 1]):
            m = min(m, offsets[f])
        rin[s] = m
    return rin


@jit(inline=True)
def separating_test(rv, rn, offsets, a, nva, fa0, fa, ra, rina, b, nvb, fb0, fb, rb, rinb,
                    dx, dy, dz, pd, key, order):
    """Face-normal separating-axis test, and the planes of B that cut A, sorted.

    Parameters
    ----------
    rv, rn : (N, Vmax, 3), (N, Fmax, 3) float64
        Lab-frame vertices and normals of every grain, relative to its centroid.
    offsets : (ΣF,) float64
        Body-frame plane offsets of all species (invariant under rotation).
    a, nva, fa0, fa : int
        Grain A, its vertex count, the first row of its species in ``offsets``
        and its face count; the same for ``b``.
    ra, rb : float
        Bounding radii (circumradii) of A and B.  A plane whose distance from
        the other grain's centroid exceeds that grain's radius is decided
        without looping over vertices (the radius is inflated by 1e-12 so the
        shortcut never decides a case the vertex test would decide otherwise).
    rina, rinb : float
        In-radii about the centroids (smallest plane offsets).  Every plane
        through a point at depth ≥ ``rin`` inside a grain has a vertex of the
        grain on either side, so a plane with the other grain's centroid that
        deep neither separates nor misses it; such planes are decided without
        looping over vertices (the radius is deflated by 1e-12).
    dx, dy, dz : float
        ``c_B − c_A`` (the pair frame has A's centroid at the origin).
    pd, key, order : (≥ F_B,) float64, float64, int64
        Written: B's plane offsets in the pair frame; the cutting planes'
        ``min_A (n·x − d)`` and indices, most separating first.

    Returns
    -------
    int
        ``-1`` if a face normal of A or B separates the grains (``V = 0``),
        else the number of B's planes that cut A (a plane with every vertex of
        A inside cannot clip what remains of A, and is skipped).

    Notes
    -----
    The decisions are those of the exhaustive test (every vertex against every
    plane); the shortcuts only skip work whose outcome is certain.  B's planes
    are first screened by A's bounding sphere alone, then A's planes are tested
    (stopping at the first vertex of B inside), and last B's remaining planes
    are scanned for the sort key.
    """
    rra = ra * (1.0 + 1e-12)
    rrb = rb * (1.0 + 1e-12)
    sina = rina * (1.0 - 1e-12)
    sinb = rinb * (1.0 - 1e-12)
    # B's planes in the pair frame; rejection by A's bounding sphere alone
    for k in range(fb):
        d = offsets[fb0 + k] + rn[b, k, 0] * dx + rn[b, k, 1] * dy + rn[b, k, 2] * dz
        pd[k] = d
        if d < -rra:
            return -1
    # A's planes: plane k separates iff every vertex of B has n·x − d > 0
    for k in range(fa):
        nx = rn[a, k, 0]
        ny = rn[a, k, 1]
        nz = rn[a, k, 2]
        d = offsets[fa0 + k] - (nx * dx + ny * dy + nz * dz)
        if d >= -sinb:
            continue
        if d < -rrb:
            return -1
        sep = True
        for v in range(nvb):
            if nx * rv[b, v, 0] + ny * rv[b, v, 1] + nz * rv[b, v, 2] - d <= 0.0:
                sep = False
                break
        if sep:
            return -1
    # B's planes: min over A (rejection and sort key), max over A (does it cut?)
    nord = 0
    for k in range(fb):
        d = pd[k]
        if d > rra:
            continue
        nx = rn[b, k, 0]
        ny = rn[b, k, 1]
        nz = rn[b, k, 2]
        mn = np.inf
        if d <= sina:
            # A's centroid is at least rin_A from the plane, inside: the plane cuts A
            for v in range(nva):
                s = nx * rv[a, v, 0] + ny * rv[a, v, 1] + nz * rv[a, v, 2] - d
                if s < mn:
                    mn = s
            if mn > 0.0:
                return -1
        else:
            mx = -np.inf
            for v in range(nva):
                s = nx * rv[a, v, 0] + ny * rv[a, v, 1] + nz * rv[a, v, 2] - d
                if s < mn:
                    mn = s
                if s > mx:
                    mx = s
            if not mx > 0.0:
                continue
        j = nord
        while j > 0 and key[j - 1] < mn:
            key[j] = key[j - 1]
            order[j] = order[j - 1]
            j -= 1
        key[j] = mn
        order[j] = k
        nord += 1
    return nord


@jit
def rotate_species(voff, verts, foff, normals, species, orientations, rv, rn):
    """Rotate every grain's vertices and normals to the lab frame (about its centroid).

    ``rv`` (N, Vmax, 3) and ``rn`` (N, Fmax, 3) are written.
    """
    n = species.shape[0]
    for g in range(n):
        s = species[g]
        R = quat_to_matrix(orientations[g])
        v0 = voff[s]
        for v in range(voff[s + 1] - v0):
            x = verts[v0 + v, 0]
            y = verts[v0 + v, 1]
            z = verts[v0 + v, 2]
            rv[g, v, 0] = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z
            rv[g, v, 1] = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z
            rv[g, v, 2] = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z
        f0 = foff[s]
        for f in range(foff[s + 1] - f0):
            x = normals[f0 + f, 0]
            y = normals[f0 + f, 1]
            z = normals[f0 + f, 2]
            rn[g, f, 0] = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z
            rn[g, f, 1] = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z
            rn[g, f, 2] = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z


@jit
def _species_max(off):
    m = 1
    for s in range(off.shape[0] - 1):
        m = max(m, off[s + 1] - off[s])
    return m


@jit(inline=True)
def clip_buffer_rows(gmax, fmax):
    """Rows of the clip's work buffers (:func:`clip_reduce`'s ``pos``, ``nbr``, ``flab``, ``sd``,
    ``idx``) for vertex graphs of at most ``gmax`` vertices clipped by at most ``fmax`` planes.
    Every kernel that clips sizes its buffers here; a clip that would need more reports an
    overflow (never seen) instead of writing past them."""
    return 4 * (gmax + 4 * fmax) + 64


@jit
def pair_overlap(voff, verts, foff, normals, offsets, goff, gvmap, gnbr, gflab,
                 sa, qa, sb, qb, dvec, out):
    """Volume and gradients of ``A ∩ B`` for one pair (allocates its own buffers).

    Parameters
    ----------
    voff … gflab
        Species tables (:func:`pack_species`).
    sa, sb : int
        Species of A and B.
    qa, qb : (4,) float64
        Unit quaternions of A and B.
    dvec : (3,) float64
        ``c_B − c_A``.
    out : (13,) float64
        Written as in :func:`clip_reduce`.

    Returns
    -------
    int
        0, or 1 on buffer overflow.
    """
    vmax = _species_max(voff)
    fmax = _species_max(foff)
    gmax = _species_max(goff)
    species = np.empty(2, dtype=np.int64)
    species[0] = sa
    species[1] = sb
    ori = np.empty((2, 4))
    ori[0] = qa
    ori[1] = qb
    rv = np.empty((2, vmax, 3))
    rn = np.empty((2, fmax, 3))
    rotate_species(voff, verts, foff, normals, species, ori, rv, rn)
    pd = np.empty(fmax)
    key = np.empty(fmax)
    order = np.empty(fmax, dtype=np.int64)
    for q in range(RESULT_SIZE):
        out[q] = 0.0
    ra = 0.0
    for v in range(voff[sa], voff[sa + 1]):
        ra = max(ra, np.sqrt(verts[v, 0] ** 2 + verts[v, 1] ** 2 + verts[v, 2] ** 2))
    rb = 0.0
    for v in range(voff[sb], voff[sb + 1]):
        rb = max(rb, np.sqrt(verts[v, 0] ** 2 + verts[v, 1] ** 2 + verts[v, 2] ** 2))
    rin = species_inradius(foff, offsets)
    nord = separating_test(rv, rn, offsets,
                           0, voff[sa + 1] - voff[sa], foff[sa], foff[sa + 1] - foff[sa], ra, rin[sa],
                           1, voff[sb + 1] - voff[sb], foff[sb], foff[sb + 1] - foff[sb], rb, rin[sb],
                           dvec[0], dvec[1], dvec[2], pd, key, order)
    if nord < 0:
        return 0
    cap = clip_buffer_rows(gmax, fmax)
    pos = np.empty((cap, 3))
    nbr = np.empty((cap, 3), dtype=np.int64)
    flab = np.empty((cap, 3), dtype=np.int64)
    sd = np.empty(cap)
    idx = np.empty((cap, 3), dtype=np.int64)
    return clip_reduce(rv, 0, voff[sa + 1] - voff[sa], gvmap, gnbr, gflab, goff[sa], goff[sa + 1] - goff[sa], rn, 1, pd, order, nord,
                       dvec[0], dvec[1], dvec[2], pos, nbr, flab, sd, idx, out)


#: Columns of the per-pair results of :func:`pair_clip_results`, each computed by the
#: expression of the serial loop: ``[V, E_k, |F_k|, k_k, k_k |d_k|², F_k (3), τ_i (3),
#: τ_j (3), d_k (3)]`` (energy ``¼ Y V²/V_p``, force on ``j``, Gauss-Newton stiffness
#: ``½ Y |∂V/∂t|²/V_p``, torques on ``i`` and ``j``, branch vector).
PAIR_RESULT_SIZE = 17

#: Fewest candidate pairs for which the potential calls :func:`overlap_pair_loop_parallel`
#: (below, waking the thread pool costs more than it saves).
PARALLEL_MIN_PAIRS = 2048

#: Pairs per work item of :func:`pair_clip_results` (fixed, so that the split of the
#: work never depends on the thread count; each item allocates its own clip and culling
#: buffers), and per culling block of the serial :func:`overlap_pair_loop`: the bounding-sphere
#: and centroid-line tests run over a block before the rest of its narrow phase.
PAIR_CHUNK = 256


@jit(inline=True)
def centroid_axis_separates(rv, voff, i, si, j, sj, dx, dy, dz, d2):
    """Cheapest separating axis first: the centroid line.  If the supports of A along
    ``u = d/|d|`` and of B along ``-u`` do not reach each other, the pair is separated (any
    axis is a valid separating axis; strict ``<`` keeps touching pairs).  Rejects about half
    of the pairs whose bounding spheres overlap, at one dot product per vertex.

    ``rv`` (N, V, 3) lab-frame vertices, ``voff`` species vertex offsets, ``d = (dx, dy, dz)``
    the branch vector ``r_j − r_i + h n``, ``d2 = |d|²``.  Returns False for coincident centroids
    and for a NaN ``d2`` (the pair goes on to the face-normal test, as the callers rely on)."""
    if not d2 > 0.0:
        return False
    inv = 1.0 / np.sqrt(d2)
    ux = dx * inv
    uy = dy * inv
    uz = dz * inv
    ha = -np.inf
    for v in range(voff[si + 1] - voff[si]):
        t = rv[i, v, 0] * ux + rv[i, v, 1] * uy + rv[i, v, 2] * uz
        if t > ha:
            ha = t
    hb = -np.inf
    for v in range(voff[sj + 1] - voff[sj]):
        t = -(rv[j, v, 0] * ux + rv[j, v, 1] * uy + rv[j, v, 2] * uz)
        if t > hb:
            hb = t
    return ha + hb < d2 * inv


@jit(inline=True)
def _bounding_sphere_pass(k0, k1, sp_radius, species, positions, cell, pair_i, pair_j, pair_shift,
                          cand, dvec):
    """The pairs ``k0 … k1 − 1`` whose bounding spheres overlap, in pair order: their pair
    indices in ``cand`` and their branch vector and its square into ``dvec`` (rows ``[dx, dy, dz,
    |d|²]``); returns their number.  The same numbers and the same decisions (``not d² ≥
    (R_i + R_j)²``, so a NaN goes on to the later tests) as a loop that tests each pair
    before its narrow phase, but without a branch: about half of the candidates fail it,
    unpredictably, and a mispredicted branch per pair cost more than the test itself."""
    nc = 0
    for k in range(k0, k1):
        i = pair_i[k]
        j = pair_j[k]
        n0 = pair_shift[k, 0]
        n1 = pair_shift[k, 1]
        n2 = pair_shift[k, 2]
        dx = positions[j, 0] - positions[i, 0] + (cell[0, 0] * n0 + cell[0, 1] * n1 + cell[0, 2] * n2)
        dy = positions[j, 1] - positions[i, 1] + (cell[1, 0] * n0 + cell[1, 1] * n1 + cell[1, 2] * n2)
        dz = positions[j, 2] - positions[i, 2] + (cell[2, 0] * n0 + cell[2, 1] * n1 + cell[2, 2] * n2)
        rr = sp_radius[species[i]] + sp_radius[species[j]]
        d2 = dx * dx + dy * dy + dz * dz
        cand[nc] = k
        dvec[nc, 0] = dx
        dvec[nc, 1] = dy
        dvec[nc, 2] = dz
        dvec[nc, 3] = d2
        nc += not (d2 >= rr * rr)
    return nc


@jit(inline=True)
def _centroid_line_pass(nc, rv, voff, species, pair_i, pair_j, cand, dvec):
    """Drop from ``cand``/``dvec`` (the first ``nc`` rows, in place, order kept) the pairs
    that the centroid line separates (:func:`centroid_axis_separates`); returns how many
    are left.  Branch-free for the reason of :func:`_bounding_sphere_pass`."""
    kept = 0
    for ic in range(nc):
        k = cand[ic]
        i = pair_i[k]
        j = pair_j[k]
        dx = dvec[ic, 0]
        dy = dvec[ic, 1]
        dz = dvec[ic, 2]
        d2 = dvec[ic, 3]
        sep = centroid_axis_separates(rv, voff, i, species[i], j, species[j], dx, dy, dz, d2)
        cand[kept] = k
        dvec[kept, 0] = dx
        dvec[kept, 1] = dy
        dvec[kept, 2] = dz
        dvec[kept, 3] = d2
        kept += not sep
    return kept


@jit(inline=True)
def _clip_range(k0, k1, cap, fmax, voff, foff, offsets, goff, gvmap, gnbr, gflab, sp_volume, sp_radius,
                species, positions, cell, pair_i, pair_j, pair_shift, modulus, rv, rn, rin, res, status):
    """Narrow phase of pairs ``k0 … k1 − 1`` into ``res``/``status`` (own work buffers)."""
    pos = np.empty((cap, 3))
    nbr = np.empty((cap, 3), dtype=np.int64)
    flab = np.empty((cap, 3), dtype=np.int64)
    sd = np.empty(cap)
    idx = np.empty((cap, 3), dtype=np.int64)
    pdb = np.empty(fmax)
    key = np.empty(fmax)
    order = np.empty(fmax, dtype=np.int64)
    out = np.empty(RESULT_SIZE)
    cand = np.empty(k1 - k0, dtype=np.int64)
    dvec = np.empty((k1 - k0, 4))
    for k in range(k0, k1):
        status[k] = 0
    nc = _bounding_sphere_pass(k0, k1, sp_radius, species, positions, cell, pair_i, pair_j, pair_shift,
                               cand, dvec)
    nc = _centroid_line_pass(nc, rv, voff, species, pair_i, pair_j, cand, dvec)
    for ic in range(nc):
        k = cand[ic]
        i = pair_i[k]
        j = pair_j[k]
        si = species[i]
        sj = species[j]
        dx = dvec[ic, 0]
        dy = dvec[ic, 1]
        dz = dvec[ic, 2]
        nord = separating_test(rv, rn, offsets,
                               i, voff[si + 1] - voff[si], foff[si], foff[si + 1] - foff[si],
                               sp_radius[si], rin[si],
                               j, voff[sj + 1] - voff[sj], foff[sj], foff[sj + 1] - foff[sj],
                               sp_radius[sj], rin[sj],
                               dx, dy, dz, pdb, key, order)
        if nord < 0:
            continue
        st = clip_reduce(rv, i, voff[si + 1] - voff[si], gvmap, gnbr, gflab, goff[si],
                         goff[si + 1] - goff[si], rn, j, pdb, order, nord,
                         dx, dy, dz, pos, nbr, flab, sd, idx, out)
        if st != 0:
            status[k] = 2
            continue
        vol = out[0]
        if not vol > 0.0:
            continue
        status[k] = 1
        # the serial loop's expressions, term by term (_serial_narrow_phase); a shared scalar helper
        # for both gave the same bytes but made the serial loop 7-8 % slower (session 13), so the
        # two copies stay, held together by the loops' byte-equality tests (tests/test_threads.py)
        vp = 0.5 * (sp_volume[si] + sp_volume[sj])
        c = 0.5 * modulus * vol / vp
        fx = -c * out[1]
        fy = -c * out[2]
        fz = -c * out[3]
        kc = 0.5 * modulus * (out[1] * out[1] + out[2] * out[2] + out[3] * out[3]) / vp
        res[k, 0] = vol
        res[k, 1] = 0.25 * modulus * vol * vol / vp
        res[k, 2] = np.sqrt(fx * fx + fy * fy + fz * fz)
        res[k, 3] = kc
        res[k, 4] = kc * (dx * dx + dy * dy + dz * dz)
        res[k, 5] = fx
        res[k, 6] = fy
        res[k, 7] = fz
        for q in range(6):
            res[k, 8 + q] = -c * out[7 + q]
        res[k, 14] = dx
        res[k, 15] = dy
        res[k, 16] = dz


@jit(parallel=True)
def pair_clip_results(voff, foff, offsets, goff, gvmap, gnbr, gflab, sp_volume, sp_radius, species,
                      positions, cell, pair_i, pair_j, pair_shift, modulus, rv, rn, rin, res, status):
    """Narrow phase of every candidate pair, in parallel; per-pair outputs only.

    For pair ``k``: bounding-sphere check, centroid-line separating axis,
    face-normal separating-axis test, clip of grain ``i`` by the planes of ``j``.
    Work items are fixed chunks of :data:`PAIR_CHUNK` pairs shared among numba's
    threads; each pair's numbers are computed by the same code whatever the
    thread, so they do not depend on the thread count.

    Parameters
    ----------
    voff, foff, offsets, goff, gvmap, gnbr, gflab
        Species tables (:func:`pack_species`).
    sp_volume, sp_radius : (S,) float64
        Volume and circumradius of each species.
    species, positions, cell, pair_i, pair_j, pair_shift, modulus
        As :func:`overlap_pair_loop`.
    rv, rn : (N, Vmax, 3), (N, Fmax, 3) float64
        Lab-frame vertices and normals (:func:`rotate_species`).
    rin : (S,) float64
        In-radii (:func:`species_inradius`).
    res : (M, :data:`PAIR_RESULT_SIZE`) float64
        Written for pairs with ``status 1``: the pair's volume and its terms of every sum
        (:data:`PAIR_RESULT_SIZE`), each by the serial loop's expression.
    status : (M,) int8
        Written: 0 no overlap, 1 ``V > 0``, 2 the clip overflowed its buffers.
    """
    m = pair_i.shape[0]
    fmax = _species_max(foff)
    gmax = _species_max(goff)
    cap = clip_buffer_rows(gmax, fmax)
    nchunk = (m + PAIR_CHUNK - 1) // PAIR_CHUNK
    for c in prange(nchunk):
        _clip_range(c * PAIR_CHUNK, min(m, (c + 1) * PAIR_CHUNK), cap, fmax, voff, foff, offsets, goff,
                    gvmap, gnbr, gflab, sp_volume, sp_radius, species, positions, cell, pair_i, pair_j,
                    pair_shift, modulus, rv, rn, rin, res, status)


# not inlined, on purpose: it borrows its arguments, which are valid because the caller holds
# them until this call returns (granular.kernels.borrow)
@jit
def _serial_narrow_phase(voff, foff, offsets, goff, gvmap, gnbr, gflab, sp_volume, sp_radius, species,
                         positions, cell, pair_i, pair_j, pair_shift, modulus, per_pair, rv, rn, rin,
                         pos, nbr, flab, sd, idx, pdb, key, order, res, cand, dvec,
                         forces, torques, virial, pair_volume, pair_force, stiffness):
    """The pair loop of :func:`overlap_pair_loop` on the buffers it allocated: writes the
    forces, torques, virial, per-pair results and stiffness, returns ``(energy, contacts,
    force sum, bulk stiffness, overflows)``.  Every array is the caller's, so the loop works
    on borrowed views (:mod:`granular.kernels.borrow`: no reference counting per pair)."""
    voff = borrow(voff)
    foff = borrow(foff)
    offsets = borrow(offsets)
    goff = borrow(goff)
    gvmap = borrow(gvmap)
    gnbr = borrow(gnbr)
    gflab = borrow(gflab)
    sp_volume = borrow(sp_volume)
    sp_radius = borrow(sp_radius)
    species = borrow(species)
    positions = borrow(positions)
    cell = borrow(cell)
    pair_i = borrow(pair_i)
    pair_j = borrow(pair_j)
    pair_shift = borrow(pair_shift)
    rv = borrow(rv)
    rn = borrow(rn)
    rin = borrow(rin)
    pos = borrow(pos)
    nbr = borrow(nbr)
    flab = borrow(flab)
    sd = borrow(sd)
    idx = borrow(idx)
    pdb = borrow(pdb)
    key = borrow(key)
    order = borrow(order)
    res = borrow(res)
    cand = borrow(cand)
    dvec = borrow(dvec)
    forces = borrow(forces)
    torques = borrow(torques)
    virial = borrow(virial)
    pair_volume = borrow(pair_volume)
    pair_force = borrow(pair_force)
    stiffness = borrow(stiffness)
    m = pair_i.shape[0]
    energy = 0.0
    ncont = 0
    fsum = 0.0
    bulk = 0.0
    nover = 0
    # blocks of PAIR_CHUNK pairs: the bounding spheres of a block first, then the rest of
    # the narrow phase of the pairs that pass, in pair order
    for k0 in range(0, m, PAIR_CHUNK):
        nc = _bounding_sphere_pass(k0, min(m, k0 + PAIR_CHUNK), sp_radius, species, positions, cell,
                                   pair_i, pair_j, pair_shift, cand, dvec)
        nc = _centroid_line_pass(nc, rv, voff, species, pair_i, pair_j, cand, dvec)
        for ic in range(nc):
            k = cand[ic]
            i = pair_i[k]
            j = pair_j[k]
            si = species[i]
            sj = species[j]
            dx = dvec[ic, 0]
            dy = dvec[ic, 1]
            dz = dvec[ic, 2]
            nord = separating_test(rv, rn, offsets,
                                   i, voff[si + 1] - voff[si], foff[si], foff[si + 1] - foff[si],
                                   sp_radius[si], rin[si],
                                   j, voff[sj + 1] - voff[sj], foff[sj], foff[sj + 1] - foff[sj],
                                   sp_radius[sj], rin[sj],
                                   dx, dy, dz, pdb, key, order)
            if nord < 0:
                continue
            st = clip_reduce(rv, i, voff[si + 1] - voff[si], gvmap, gnbr, gflab, goff[si], goff[si + 1] - goff[si], rn, j, pdb, order, nord,
                             dx, dy, dz, pos, nbr, flab, sd, idx, res)
            if st != 0:
                nover += 1
                continue
            vol = res[0]
            if not vol > 0.0:
                continue
            vp = 0.5 * (sp_volume[si] + sp_volume[sj])
            energy += 0.25 * modulus * vol * vol / vp
            c = 0.5 * modulus * vol / vp
            # force on B (= j) is −c ∂V/∂t_B; on A (= i) the opposite
            fx = -c * res[1]
            fy = -c * res[2]
            fz = -c * res[3]
            add_pair(forces, virial, i, j, fx, fy, fz, dx, dy, dz)
            # torques −c ∂V/∂ω about each centroid (x − c·r and x + (−c)·r are the same IEEE number)
            add_pair_torques(torques, i, j, -c * res[7], -c * res[8], -c * res[9],
                             -c * res[10], -c * res[11], -c * res[12])
            if per_pair:
                pair_volume[k] = vol
                pair_force[k, 0] = fx
                pair_force[k, 1] = fy
                pair_force[k, 2] = fz
            ncont += 1
            fsum += np.sqrt(fx * fx + fy * fy + fz * fz)
            # Gauss-Newton normal stiffness ½ Y |∂V/∂t|² / V_p (for the preconditioner only)
            kc = 0.5 * modulus * (res[1] * res[1] + res[2] * res[2] + res[3] * res[3]) / vp
            stiffness[i] += kc
            stiffness[j] += kc
            bulk += kc * (dx * dx + dy * dy + dz * dz)
    return energy, ncont, fsum, bulk, nover


@jit
def overlap_pair_loop(voff, verts, foff, normals, offsets, goff, gvmap, gnbr, gflab,
                      sp_volume, sp_radius, species, positions, orientations, cell,
                      pair_i, pair_j, pair_shift, modulus, per_pair=True):
    """Overlap-volume energy ``U = Σ_k 0.25 Y V_k²/V_p`` and its derivatives over a pair list.

    For each pair: separation ``d = r_j − r_i + h n``; bounding-sphere check on
    the circumradii; centroid-line separating axis; face-normal separating-axis
    test; clip of grain ``i`` by the planes of grain ``j``; volume and gradients
    from the clipped faces.  The first two tests run over blocks of
    :data:`PAIR_CHUNK` pairs (branch-free passes) before the rest of the block;
    the pairs are still decided and accumulated in pair order.

    Parameters
    ----------
    voff, verts, foff, normals, offsets, goff, gvmap, gnbr, gflab
        Species tables (:func:`pack_species`).  Every array argument except ``verts``,
        ``normals`` and ``orientations`` must be C-contiguous (the loop borrows them; another
        layout is refused when the kernel is compiled); the potential passes them so.
    sp_volume, sp_radius : (S,) float64
        Volume and circumradius of each species.  For a pair of species
        ``a, b`` the energy uses ``V_p = (V_a + V_b)/2`` (the mean volume).
    species : (N,) int64
    positions : (N, 3) float64
        Cartesian centroids.
    orientations : (N, 4) float64
        Unit quaternions ``(w, x, y, z)``, body → lab.
    cell : (3, 3) float64
        Cell matrix ``h`` (columns are lattice vectors).
    pair_i, pair_j : (M,) int64
    pair_shift : (M, 3) float64
        Integer image vectors ``n``.
    modulus : float
        ``Y``.
    per_pair : bool
        Fill ``pair_volume`` and ``pair_force`` (``False``: they are empty; an evaluation
        that needs only the sums does not allocate and zero ``4 M`` numbers).

    Returns
    -------
    energy : float
    forces : (N, 3)
        ``−∂U/∂r``.
    torques : (N, 3)
        ``−∂U/∂θ``, lab-frame rotation vector about each centroid.
    virial : (3, 3)
        ``W = Σ_k F_k ⊗ d_k``, ``F_k`` the force on ``j`` from ``i``.
    n_contacts : int
        Pairs with ``V > 0``.
    force_sum : float
        ``Σ_k |F_k|``.
    pair_volume : (M,)
        ``V`` of each pair (0 where they do not overlap).
    pair_force : (M, 3)
        ``F_k`` of each pair.
    n_overflow : int
        Pairs whose clip overflowed its work buffers (never seen; such a pair
        contributes nothing, and the caller should raise).
    """
    n = positions.shape[0]
    m = pair_i.shape[0]
    vmax = _species_max(voff)
    fmax = _species_max(foff)
    gmax = _species_max(goff)
    rv = np.empty((n, vmax, 3))
    rn = np.empty((n, fmax, 3))
    rotate_species(voff, verts, foff, normals, species, orientations, rv, rn)
    rin = species_inradius(foff, offsets)
    cap = clip_buffer_rows(gmax, fmax)
    pos = np.empty((cap, 3))
    nbr = np.empty((cap, 3), dtype=np.int64)
    flab = np.empty((cap, 3), dtype=np.int64)
    sd = np.empty(cap)
    idx = np.empty((cap, 3), dtype=np.int64)
    pdb = np.empty(fmax)
    key = np.empty(fmax)
    order = np.empty(fmax, dtype=np.int64)
    res = np.zeros(RESULT_SIZE)

    forces = np.zeros((n, 3))
    torques = np.zeros((n, 3))
    virial = np.zeros((3, 3))
    mp = m if per_pair else 0
    pair_volume = np.zeros(mp)
    pair_force = np.zeros((mp, 3))
    stiffness = np.zeros(n)
    cand = np.empty(PAIR_CHUNK, dtype=np.int64)
    dvec = np.empty((PAIR_CHUNK, 4))
    energy, ncont, fsum, bulk, nover = _serial_narrow_phase(
        voff, foff, offsets, goff, gvmap, gnbr, gflab, sp_volume, sp_radius, species, positions, cell,
        pair_i, pair_j, pair_shift, modulus, per_pair, rv, rn, rin, pos, nbr, flab, sd, idx, pdb, key,
        order, res, cand, dvec, forces, torques, virial, pair_volume, pair_force, stiffness)
    return energy, forces, torques, virial, ncont, fsum, pair_volume, pair_force, nover, stiffness, bulk


@jit
def overlap_pair_loop_parallel(voff, verts, foff, normals, offsets, goff, gvmap, gnbr, gflab,
                               sp_volume, sp_radius, species, positions, orientations, cell,
                               pair_i, pair_j, pair_shift, modulus, res, status, per_pair=True):
    """:func:`overlap_pair_loop` with the narrow phase shared among numba's threads.

    The per-pair results are computed in parallel (:func:`pair_clip_results`) and
    then accumulated serially in pair order, so the returned numbers are those of
    :func:`overlap_pair_loop`, bit for bit, for any thread count.

    ``res`` (≥ M, :data:`PAIR_RESULT_SIZE`) float64 and ``status`` (≥ M,) int8 are work buffers (their
    contents are overwritten); a caller that evaluates many times keeps them, so
    that large lists do not map and zero fresh memory at every call (at 700 000
    pairs that cost 30 % more CPU on two threads).

    Called from Python outside a ``granular._numba.threads(n > 1)`` block, call
    :func:`granular._numba.link_parallel_kernels` first: this is a non-parallel kernel
    calling a parallel one, which numba may load from its cache unlinked until its thread
    pool has started (the potential calls it only inside such a block).
    """
    n = positions.shape[0]
    m = pair_i.shape[0]
    rv = np.empty((n, _species_max(voff), 3))
    rn = np.empty((n, _species_max(foff), 3))
    # the rotations stay on the calling thread: a prange over grains, one work item per grain,
    # cost 4-5x the serial loop on two threads (0.39 against 0.08 ms for 1600 tetrahedra)
    rotate_species(voff, verts, foff, normals, species, orientations, rv, rn)
    pair_clip_results(voff, foff, offsets, goff, gvmap, gnbr, gflab, sp_volume, sp_radius, species,
                      positions, cell, pair_i, pair_j, pair_shift, modulus, rv, rn,
                      species_inradius(foff, offsets), res, status)
    return _accumulate(n, pair_i, pair_j, res, status, per_pair)


@jit(inline=True)
def _accumulate(n, pair_i, pair_j, res, status, per_pair):
    """Energy, forces, torques, virial and stiffness from the per-pair terms of
    :func:`pair_clip_results`, added serially in pair order as the serial loop adds them, so
    the bits do not depend on the thread count."""
    m = pair_i.shape[0]
    forces = np.zeros((n, 3))
    torques = np.zeros((n, 3))
    virial = np.zeros((3, 3))
    mp = m if per_pair else 0
    pair_volume = np.zeros(mp)
    pair_force = np.zeros((mp, 3))
    stiffness = np.zeros(n)
    energy = 0.0
    ncont = 0
    fsum = 0.0
    bulk = 0.0
    nover = 0
    for k in range(m):
        st = status[k]
        if st == 0:
            continue
        if st == 2:
            nover += 1
            continue
        i = pair_i[k]
        j = pair_j[k]
        energy += res[k, 1]
        fx = res[k, 5]
        fy = res[k, 6]
        fz = res[k, 7]
        add_pair(forces, virial, i, j, fx, fy, fz, res[k, 14], res[k, 15], res[k, 16])
        add_pair_torques(torques, i, j, res[k, 8], res[k, 9], res[k, 10], res[k, 11], res[k, 12],
                         res[k, 13])
        if per_pair:
            pair_volume[k] = res[k, 0]
            pair_force[k, 0] = fx
            pair_force[k, 1] = fy
            pair_force[k, 2] = fz
        ncont += 1
        fsum += res[k, 2]
        kc = res[k, 3]
        stiffness[i] += kc
        stiffness[j] += kc
        bulk += res[k, 4]
    return energy, forces, torques, virial, ncont, fsum, pair_volume, pair_force, nover, stiffness, bulk
