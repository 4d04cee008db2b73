"""Exact point-to-mesh distances for the points the inner problem constrains (Coal).

A baked grid (:class:`~stocs_pin.geometry.grid.GridSDF`) is the broad phase over the dense
object cloud: one trilinear lookup per point. Its values are exact on planar faces but
fall below the true distance near concave edges (by up to about a quarter cell), and its
gradient there interpolates the two faces' normals. The index points of the inner problem,
a few hundred at most, get exact values and normals instead: :class:`MeshDistance` asks
Coal for the nearest point on the mesh (a BVH model, ``coal.BVHModelOBBRSS``, against a
zero-radius sphere at the point). Coal has no batched point query, so this is one C++ call
per point: about 8-14 us each here (``python tools/bench_geometry.py --exact``), under
3 ms for 200 index points. A vectorised numpy alternative (KD-tree over bisected
triangles, exact closest points on candidates) gave the same distances but took 17-19
us per point plus 0.4-0.6 s to build, so Coal it is.

The sign of the exact distance near the surface comes from the angle-weighted pseudo-normal
of the nearest feature (face, edge or vertex; Baerentzen and Aanaes 2005), exact for
closed consistently oriented meshes; each pseudo-normal is oriented to agree with the
grid's gradient, so that the inside-out parts of open scans (which the grid code
flipped) give the right sign too. Away from the surface (``|phi_grid| > sure``) the grid's
sign is used. The gradient is ``sign (p - q) / |p - q|`` (``q`` the nearest point) beyond
``blend`` (1 mm) from the surface; nearer, it blends linearly into a contact normal (the
face normal on a face, interpolated across the smooth edges of tessellated curved
surfaces and rounded at convex creases), so that the contact normal of a point touching
an edge or a vertex does not swing with sub-micrometre moves. With ``face_normals`` (the
solver's face-normal pass and the check) the band outside the surface is
:data:`FACE_BLEND` (10 um) and the normal it blends into is the nearest face's own. The
value stays exact.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MeshDistance", "pseudo_normals", "smooth_corner_normals"]

#: Barycentric coordinate below which the nearest point counts as on an edge / vertex.
FEATURE_TOLERANCE = 1e-9

#: Distance (m) outside the surface below which the gradient with ``face_normals`` (the
#: solver's face-normal pass and the check) blends from the exact ``sign (p - q) / |p - q|``
#: into the nearest face's normal (inside, the band stays ``blend``): a fifth of the
#: loaded-gap tolerance (0.05 mm). Touching points keep their face's frame; a point
#: farther out gets the distance's own gradient, which is its contact normal (also for a
#: load 10-50 um off an edge). Why: beside a convex edge the nearest point lies on the
#: edge and Coal names either face; with the 1 mm band a point 0.2 mm off a ledge's side
#: face got a gradient 76 deg off the true one, its linearised distance row was wrong to
#: first order, and the pass's line search could not converge (box_ledge with friction
#: 0.6: the plan kept an unsaturated sliding force, 7e-3 W of dissipation). Held out: the
#: built-in and paper tasks and the seeded solves (docs/true_contact.md).
FACE_BLEND = 1e-5

#: Edges whose two faces meet at less than this angle (rad) are *smooth*: a tessellated
#: curved surface, across which the contact normal is interpolated (Phong) instead of
#: jumping; sharper edges are creases, where the face normal holds (rounded within
#: ``blend`` at convex ones). Why: on fractal_sphere (8 mm facets, dihedral angles
#: 0.016 rad median) each SQP step moved contacts across facets, the refreshed face
#: normals raised the merit up to 9x after accepted steps, and the 1e-4 stage never
#: converged; with interpolated normals the plan reaches true contact (21 QPs). 0.05, 0.1
#: and 0.2 give fractal_sphere the same plan. Held out (not used to choose it):
#: cylinder_curve takes 6 / 10 / 13 QPs at 0.05 / 0.1 / 0.2 (6 with creases only), box_bowl
#: 8 at all three (6 with creases only), sofa_pillow 83 at 0.05 and 100 at 0.1 (88 with
#: creases only), plate_plate 11 at 0.05. Every edge of the built-in box-like meshes and
#: the 15 deg slope (0.26 rad) stay creases. Away from convex creases the normal differs
#: from the face normal by less than this angle (within ``blend`` of a rounded crease, by
#: up to half the crease's angle). Known limits: a corner takes the faces within this angle
#: of its *own* face's normal, not a smoothing group flooded across smooth edges, so two
#: neighbours can take different sets at a shared vertex and the normal can jump there (by
#: less than this angle); and at a convex crease beside a smooth region the rounding adds
#: the flat normal of the face across, which differs from its Phong normal by as much.
SMOOTH_EDGE_ANGLE = 0.05


def pseudo_normals(vertices: np.ndarray, faces: np.ndarray, angles: np.ndarray | None = None):
    """Face normals (m, 3), edge pseudo-normals per face edge (m, 3, 3) and angle-weighted
    vertex pseudo-normals (n, 3), all unit (zero for degenerate features); and, per face
    edge, the normal of the face across it (m, 3, 3; the face's own on a boundary edge)
    and whether that edge is convex (m, 3). ``angles``: the corners' interior angles
    (:func:`corner_angles`), if the caller has them.

    Edge ``e`` of face ``f`` runs from corner ``e`` to corner ``e + 1``; its pseudo-normal
    is the sum of the normals of the faces sharing it.
    """
    v, f = np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64)
    tri = v[f]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal = _unit(normal)
    # Angle-weighted vertex normals.
    angles = corner_angles(tri) if angles is None else np.asarray(angles, dtype=np.float64)
    vertex = np.zeros_like(v)
    np.add.at(vertex, f.ravel(), (angles[:, :, None] * normal[:, None, :]).reshape(-1, 3))
    vertex = _unit(vertex)
    # Edge normals: the faces on each undirected edge.
    a, b = f, np.roll(f, -1, axis=1)
    key = (np.minimum(a, b) * len(v) + np.maximum(a, b)).ravel()
    uniq, inverse = np.unique(key, return_inverse=True)
    summed = np.zeros((len(uniq), 3))
    np.add.at(summed, inverse, np.repeat(normal, 3, axis=0))
    edge = _unit(summed)[inverse].reshape(len(f), 3, 3)
    # The face across each edge: the other half-edge with the same key (manifold edges).
    owner = np.repeat(np.arange(len(f)), 3)
    order = np.argsort(inverse, kind="stable")
    counts = np.bincount(inverse, minlength=len(uniq))
    across_face = owner.copy()
    pairs = order.reshape(-1, 2) if np.all(counts == 2) else None
    if pairs is None:  # boundary or non-manifold edges: pair only edges seen exactly twice
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        two = np.flatnonzero(counts == 2)
        pairs = np.stack([order[starts[two]], order[starts[two] + 1]], axis=1)
    across_face[pairs[:, 0]] = owner[pairs[:, 1]]
    across_face[pairs[:, 1]] = owner[pairs[:, 0]]
    across = normal[across_face].reshape(len(f), 3, 3)
    # Convex where the face's third corner lies under the neighbour's plane.
    third = tri[:, [2, 0, 1]]  # corner opposite edge e = corner (e + 2) % 3
    convex = np.einsum("fej,fej->fe", across, third - tri) < -1e-12 * (1.0 + np.abs(tri).max())
    return normal, edge, vertex, across, convex


def corner_angles(triangles: np.ndarray) -> np.ndarray:
    """Interior angle (rad) at each corner of each triangle (m, 3, 3) -> (m, 3)."""
    angles = np.empty(triangles.shape[:2])
    for k in range(3):  # the three corners, each vectorised over faces
        u = _unit(triangles[:, (k + 1) % 3] - triangles[:, k])
        w = _unit(triangles[:, (k + 2) % 3] - triangles[:, k])
        angles[:, k] = np.arccos(np.clip(np.einsum("ij,ij->i", u, w), -1.0, 1.0))
    return angles


def smooth_corner_normals(vertices: np.ndarray, faces: np.ndarray, face_normals: np.ndarray,
                          angles: np.ndarray, crease: float = SMOOTH_EDGE_ANGLE,
                          chunk: int = 1 << 21) -> np.ndarray:
    """Per face corner (m, 3, 3): the angle-weighted mean normal of the faces at that corner's
    vertex whose normal lies within ``crease`` rad of the face's own (the face included), so
    that interpolating them over a face (Phong) turns the normal continuously across smooth
    edges and leaves it the face normal beside creases (a box's faces keep their normals).

    Vectorised over the (face corner, face at the same vertex) pairs, ``chunk`` at a time.
    """
    f = np.asarray(faces, dtype=np.int64)
    m = len(f)
    vertex = f.ravel()  # incidence i = 3 * face + corner
    order = np.argsort(vertex, kind="stable")
    counts = np.bincount(vertex, minlength=len(vertices))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    per = counts[vertex[order]]  # the fan size of each sorted incidence
    cos_crease = np.cos(crease)
    acc = np.zeros((3 * m, 3))
    weight = np.asarray(angles, dtype=np.float64).ravel()  # the corners' interior angles
    normal_of = np.repeat(np.asarray(face_normals, dtype=np.float64), 3, axis=0)  # per incidence
    ends = np.cumsum(per)
    lo = 0
    while lo < 3 * m:  # chunks of whole corners' pairs (a fan may span two), not a loop over points
        hi = int(np.searchsorted(ends, ends[lo - 1] + chunk if lo else chunk, side="right"))
        hi = max(hi, lo + 1)
        sizes = per[lo:hi]
        a = np.repeat(np.arange(lo, hi), sizes)  # sorted position of the corner
        first = np.repeat(np.cumsum(sizes) - sizes, sizes)
        b = np.repeat(starts[vertex[order[lo:hi]]], sizes) + np.arange(len(a)) - first
        ia, ib = order[a], order[b]
        keep = np.einsum("ij,ij->i", normal_of[ia], normal_of[ib]) >= cos_crease
        ia, ib = ia[keep], ib[keep]
        contrib = weight[ib][:, None] * normal_of[ib]
        for k in range(3):  # three components, each one bincount
            acc[:, k] += np.bincount(ia, weights=contrib[:, k], minlength=3 * m)
        lo = hi
    out = _unit(acc).reshape(m, 3, 3)
    # A degenerate corner (zero angle everywhere) keeps the face normal.
    bad = np.linalg.norm(out, axis=2) < 0.5
    out[bad] = np.broadcast_to(np.asarray(face_normals)[:, None, :], out.shape)[bad]
    return out


def _unit(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.where(n > 0, x / np.where(n > 0, n, 1.0), 0.0)


class MeshDistance:
    """Exact nearest points from batches of points to a fixed triangle mesh (world frame).

    Args:
        vertices: (n, 3) world vertices, m.
        faces: (m, 3) vertex indices, counter-clockwise seen from outside where known.
        blend: distance (m) below which the gradient near edges and vertices blends into
            the nearest feature's pseudo-normal (see :meth:`signed`). Default 1 mm.
        crease: edges whose faces meet at more than this angle (rad) are creases; across
            the others the contact normal is interpolated (:data:`SMOOTH_EDGE_ANGLE`).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, blend: float = 1e-3,
                 crease: float = SMOOTH_EDGE_ANGLE):
        import coal

        v = np.ascontiguousarray(vertices, dtype=np.float64)
        f = np.ascontiguousarray(faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or not len(f):
            raise ValueError(f"MeshDistance needs (n, 3) vertices and (m, 3) faces, got {v.shape}, {f.shape}")
        if not (np.isfinite(blend) and blend > 0):
            raise ValueError(f"blend must be a positive distance in m, got {blend!r}")
        if not (np.isfinite(crease) and 0 <= crease <= np.pi):
            raise ValueError(f"crease must be an angle in [0, pi] rad, got {crease!r}")
        self.blend = float(blend)
        self.crease = float(crease)
        self.vertices, self.faces = v, f
        self.bvh = coal.BVHModelOBBRSS()
        self.bvh.beginModel(len(f), len(v))
        self.bvh.addVertices(v)
        self.bvh.addTriangles(f)
        self.bvh.endModel()
        tri = v[f]
        angles = corner_angles(tri)
        (self.face_normals, self.edge_normals, self.vertex_normals, self.across_normals,
         self.convex_edges) = pseudo_normals(v, f, angles)
        self.corner_normals = smooth_corner_normals(v, f, self.face_normals, angles, crease)
        # Creases: edges whose faces meet at more than ``crease``; only convex ones are rounded.
        self.rounded_edges = self.convex_edges & (
            np.einsum("fj,fej->fe", self.face_normals, self.across_normals) < np.cos(crease))
        edge_length = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)  # edge e: corner e -> e + 1
        area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        # Altitude onto edge e (from the corner opposite it), and the rounding radius of
        # convex edges: the blend distance, or less on small triangles.
        self.altitude = area2[:, None] / np.maximum(edge_length, 1e-300)
        self.rounding = np.minimum(self.blend, 0.3 * self.altitude.min(axis=1))
        self._coal = coal
        self._point = coal.Sphere(0.0)
        self._request = coal.DistanceRequest()
        self._identity = coal.Transform3s()

    def nearest(self, points: np.ndarray, face_normals: bool = False):
        """``(distance (n,), nearest point (n, 3), pseudo-normal of its feature (n, 3),
        contact normal (n, 3))`` (see :meth:`_feature_normals`); with ``face_normals`` the
        contact normal is the normal of the nearest point's face, unsmoothed."""
        coal = self._coal
        p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        n = len(p)
        q = np.empty((n, 3))
        tri = np.empty(n, dtype=np.int64)
        placement = coal.Transform3s()
        # One Coal BVH query per point (Coal has no batched point query; C++ does the work).
        for i in range(n):
            placement.setTranslation(p[i])
            res = coal.DistanceResult()
            coal.distance(self.bvh, self._identity, self._point, placement, self._request, res)
            q[i] = res.getNearestPoint1()
            tri[i] = res.b1
        d = np.linalg.norm(p - q, axis=1)
        pseudo, contact = self._feature_normals(q, tri)
        return d, q, pseudo, (self.face_normals[tri] if face_normals else contact)

    def _feature_normals(self, q: np.ndarray, tri: np.ndarray):
        """Per nearest point: the pseudo-normal of its feature (face, edge or vertex), for
        the sign; and a contact normal that turns continuously across smooth and convex edges.

        The contact normal is ``normalise(n_s + sum_e w_e n_e)``. ``n_s`` is the face's
        corner normals (:func:`smooth_corner_normals`) interpolated with the barycentric
        coordinates of q: the face normal on a face whose edges are all creases, turning
        continuously across smooth edges (a tessellated curved surface). The sum runs over
        the face's convex creases ``e`` with the normals ``n_e`` of the faces across them
        and weights ``w_e = max(0, 1 - s_e / r)`` (``s_e`` the in-plane distance of q to
        the edge, ``r`` the face's rounding radius): at such an edge between flat faces it
        is the edge's pseudo-normal seen from either face, at a box corner the corner's
        diagonal, and the face normal beyond ``r`` from it (beside a smooth region, see
        :data:`SMOOTH_EDGE_ANGLE`'s known limits). Concave creases are not rounded (a box
        beside a wall keeps the floor's normal).
        """
        corners = self.vertices[self.faces[tri]]  # (n, 3, 3)
        a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
        n = np.cross(b - a, c - a)
        area2 = np.einsum("ij,ij->i", n, n)
        with np.errstate(divide="ignore", invalid="ignore"):
            bary = np.stack([
                np.einsum("ij,ij->i", np.cross(c - b, q - b), n),
                np.einsum("ij,ij->i", np.cross(a - c, q - c), n),
                np.einsum("ij,ij->i", np.cross(b - a, q - a), n),
            ], axis=1) / area2[:, None]
        bary = np.nan_to_num(bary)
        small = bary <= FEATURE_TOLERANCE
        pseudo = self.face_normals[tri].copy()
        # On an edge: the coordinate of the opposite corner vanishes (edge k+1 -> k+2 is
        # opposite corner k, i.e. edge index (k + 1) % 3).
        on_edge = small.sum(axis=1) == 1
        if on_edge.any():
            k = np.argmax(small[on_edge], axis=1)
            pseudo[on_edge] = self.edge_normals[tri[on_edge], (k + 1) % 3]
        at_vertex = small.sum(axis=1) >= 2
        if at_vertex.any():
            k = np.argmax(bary[at_vertex], axis=1)
            pseudo[at_vertex] = self.vertex_normals[self.faces[tri[at_vertex], k]]
        # In-plane distance to edge e = (k + 1) % 3 is bary_k times the altitude onto it.
        edge_of_corner = np.array([1, 2, 0])
        s_edge = np.empty_like(bary)
        s_edge[:, edge_of_corner] = np.clip(bary, 0.0, None) * self.altitude[tri][:, edge_of_corner]
        w = np.clip(1.0 - s_edge / self.rounding[tri][:, None], 0.0, 1.0) * self.rounded_edges[tri]
        # Phong: the corner normals interpolated at q (the face normal beside creases).
        weights = np.clip(bary, 0.0, None)
        weights /= np.maximum(weights.sum(axis=1, keepdims=True), 1e-300)
        phong = _unit(np.einsum("nk,nkj->nj", weights, self.corner_normals[tri]))
        smooth = _unit(phong + np.einsum("ne,nej->nj", w, self.across_normals[tri]))
        return pseudo, smooth

    def signed(self, points: np.ndarray, grid_phi: np.ndarray, grid_grad: np.ndarray, sure: float,
               face_normals: bool = False):
        """Exact signed distance and gradient ``(phi (n,), grad (n, 3))``.

        The sign is the grid's where ``|grid_phi| > sure``; nearer the surface it is that of
        ``(p - q) . n`` with ``n`` the pseudo-normal of the nearest feature, oriented
        along the grid gradient. Near the surface the gradient blends into the contact
        normal, or with ``face_normals`` into the normal of the nearest face (the mesh's
        own, for the final pass of the solver and for the check: see
        :attr:`~stocs_pin.sqp.ScholtesOptions.face_normal_pass`).
        """
        p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        d, q, normal, contact = self.nearest(p, face_normals)
        flip = np.einsum("ij,ij->i", normal, grid_grad) < 0
        normal = np.where(flip[:, None], -normal, normal)
        contact = np.where(flip[:, None], -contact, contact)
        diff = p - q
        side = np.einsum("ij,ij->i", diff, normal)
        sign = np.where(np.abs(grid_phi) > sure, np.sign(grid_phi), np.where(side < 0, -1.0, 1.0))
        phi = sign * d
        # Within ``blend`` of the surface the direction p - q of a point off an edge or
        # vertex turns by O(1) when the point moves by O(d), and a point touching a convex
        # edge sees one face's normal or the other's: refreshed at every SQP iterate, such
        # normals never let the balance converge (sofa_pillow: stuck at 1e-7 for 20 QPs).
        # There the contact normal, which turns continuously across convex edges, takes
        # over, blended linearly in d; on a face away from edges both are the face normal.
        # With ``face_normals`` the band outside is FACE_BLEND: touching points keep a
        # face's normal, the others get the gradient of the distance. Inside it stays
        # ``blend``: at an open patch's boundary (MeshPatch, a wall's foot) the direction
        # to the edge would tilt a point 5 um inside the wall by 45 deg.
        with np.errstate(invalid="ignore", divide="ignore"):
            direction = np.where((d > 0)[:, None], sign[:, None] * diff / d[:, None], contact)
        band = np.where(phi > 0.0, FACE_BLEND, self.blend) if face_normals else self.blend
        w = np.clip(d / band, 0.0, 1.0)[:, None]
        grad = w * direction + (1.0 - w) * contact
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        grad = np.where(norm > 1e-12, grad / np.where(norm > 1e-12, norm, 1.0), contact)
        return phi, grad
