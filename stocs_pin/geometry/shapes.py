"""Procedural triangle meshes: objects and environments, all closed and outward-oriented.

Every generator returns a watertight :class:`TriangleMesh` (each edge shared by exactly two
faces with opposite orientation) with faces counter-clockwise seen from outside, so
:func:`stocs_pin.geometry.mass_properties` applies directly. Units are metres.

Frames
- ``box``, ``icosphere``: centred at the origin.
- ``cylinder``, ``bottle``, ``open_basket``, ``l_tool``, ``blob``: centred in x and y (on
  the bounding box), resting on z = 0 (like scanned objects standing on a table).
- Environments ``plane_slab``, ``step``, ``slope``, ``bowl``, ``curve``: footprint
  [0, size] x [0, size] (1 m x 1 m by default, as the paper's plane), ground level z = 0
  where the contact surface starts, solid down to z = -depth.
"""

from __future__ import annotations

import numpy as np

from .mesh import TriangleMesh

__all__ = [
    "blob",
    "bottle",
    "bowl",
    "box",
    "slanted_box",
    "cell_union",
    "corner",
    "shelf",
    "curve",
    "cylinder",
    "extrude_polygon",
    "heightfield_solid",
    "icosphere",
    "l_tool",
    "open_basket",
    "plane_slab",
    "revolution",
    "scanned_table",
    "slope",
    "step",
    "wall",
]


# ---------------------------------------------------------------------------- helpers
def _boundary_edges(faces: np.ndarray) -> np.ndarray:
    """(k, 2) directed edges ``a -> b`` of ``faces`` whose reverse ``b -> a`` is missing."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    n = np.int64(faces.max() + 1)
    codes = edges[:, 0] * n + edges[:, 1]
    reverse = edges[:, 1] * n + edges[:, 0]
    return edges[~np.isin(reverse, codes)]


def _solid_below_surface(
    top_vertices: np.ndarray, top_faces: np.ndarray, bottom_z: float
) -> TriangleMesh:
    """Close an upward-facing surface patch into a solid down to the plane ``z = bottom_z``.

    The patch must project one-to-one onto the xy plane (a height field or a planar cap).
    The bottom is a copy of the patch at ``z = bottom_z`` with reversed winding, and each
    boundary edge ``a -> b`` of the patch gets a vertical wall quad, so the result is
    watertight by construction.
    """
    n = len(top_vertices)
    bottom_vertices = top_vertices.copy()
    bottom_vertices[:, 2] = bottom_z
    bottom_faces = top_faces[:, ::-1] + n
    rim = _boundary_edges(top_faces)
    a, b = rim[:, 0], rim[:, 1]
    # The wall uses the reversed rim edge b -> a on top and a' -> b' on the bottom.
    walls = np.concatenate([np.stack([b, a, a + n], axis=1), np.stack([b, a + n, b + n], axis=1)])
    vertices = np.concatenate([top_vertices, bottom_vertices])
    return TriangleMesh(vertices, np.concatenate([top_faces, bottom_faces, walls]))


def _triangulate_polygon(polygon: np.ndarray) -> np.ndarray:
    """Ear-clipping triangulation of a simple polygon given counter-clockwise, (k, 2).

    Loops over the polygon's corners: used only for the handful of corners of the
    procedural profiles here, never for mesh data.
    """
    polygon = np.asarray(polygon, dtype=np.float64)
    signed_area = 0.5 * np.sum(
        polygon[:, 0] * np.roll(polygon[:, 1], -1) - np.roll(polygon[:, 0], -1) * polygon[:, 1]
    )
    if signed_area <= 0:
        raise ValueError("polygon must be simple and counter-clockwise")
    remaining = list(range(len(polygon)))
    triangles = []

    def cross(o, p, q):
        return (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0])

    while len(remaining) > 3:
        for k in range(len(remaining)):
            prev, ear, nxt = remaining[k - 1], remaining[k], remaining[(k + 1) % len(remaining)]
            pi, pj, pl = polygon[prev], polygon[ear], polygon[nxt]
            if cross(pi, pj, pl) <= 1e-15:  # reflex or flat corner: not an ear
                continue
            others = [m for m in remaining if m not in (prev, ear, nxt)]
            inside = [
                cross(pi, pj, polygon[m]) >= 0
                and cross(pj, pl, polygon[m]) >= 0
                and cross(pl, pi, polygon[m]) >= 0
                for m in others
            ]
            if not any(inside):
                triangles.append((prev, ear, nxt))
                remaining.pop(k)
                break
        else:
            raise ValueError("polygon is not simple: no ear found")
    triangles.append(tuple(remaining))
    return np.array(triangles, dtype=np.int64)


def extrude_polygon(polygon, height: float) -> TriangleMesh:
    """Prism over a simple counter-clockwise polygon (k, 2) in the xy plane, z in [0, height]."""
    polygon = np.asarray(polygon, dtype=np.float64)
    if height <= 0:
        raise ValueError(f"height must be positive, got {height}")
    cap = _triangulate_polygon(polygon)
    top = np.column_stack([polygon, np.full(len(polygon), float(height))])
    return _solid_below_surface(top, cap, 0.0)


def _grid_faces(rows: int, cols: int) -> np.ndarray:
    """Faces of a rows x cols vertex grid (row-major), counter-clockwise seen from +z.

    Vertex (i, j) has index ``i * cols + j``, with x growing with j and y with i.
    """
    i, j = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    v00 = (i * cols + j).ravel()
    v01, v10, v11 = v00 + 1, v00 + cols, v00 + cols + 1
    return np.concatenate([np.stack([v00, v01, v11], 1), np.stack([v00, v11, v10], 1)])


# ---------------------------------------------------------------------------- objects
def box(extents=(0.05, 0.05, 0.05)) -> TriangleMesh:
    """Axis-aligned box centred at the origin with side lengths ``extents`` (m)."""
    half = 0.5 * np.asarray(extents, dtype=np.float64).reshape(3)
    if np.any(half <= 0):
        raise ValueError(f"extents must be positive, got {extents}")
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    # Corner index = 4 * (x > 0) + 2 * (y > 0) + (z > 0); two triangles per side, outward.
    faces = np.array(
        [
            [0, 1, 3], [0, 3, 2],  # x = -
            [4, 6, 7], [4, 7, 5],  # x = +
            [0, 4, 5], [0, 5, 1],  # y = -
            [2, 3, 7], [2, 7, 6],  # y = +
            [0, 2, 6], [0, 6, 4],  # z = -
            [1, 5, 7], [1, 7, 3],  # z = +
        ]
    )  # fmt: skip
    return TriangleMesh(corners * half, faces, source="box")


def slanted_box(extents=(0.05, 0.05, 0.05), lean: float = 15.0) -> TriangleMesh:
    """:func:`box` whose +y side leans in by ``lean`` degrees (its top edge moved by
    ``-extents[2] tan(lean)`` along y): set against a wall at +y, only its bottom +y edge
    touches the wall. Placed as :func:`box` is: its bottom face is the box's, centred
    below the origin at z = -extents[2] / 2."""
    if not 0.0 <= lean < 90.0:
        raise ValueError(f"lean must be in [0, 90) degrees, got {lean}")
    size = np.asarray(extents, dtype=np.float64).reshape(3)
    shift = size[2] * np.tan(np.radians(lean))
    if not shift < size[1]:
        raise ValueError(f"lean {lean} deg moves the top +y edge past the -y side (extents {extents})")
    mesh = box(size)
    v = mesh.vertices.copy()
    v[(v[:, 1] > 0) & (v[:, 2] > 0), 1] -= shift
    return TriangleMesh(v, mesh.faces, source="slanted_box")


def icosphere(radius: float = 0.05, subdivisions: int = 3) -> TriangleMesh:
    """Sphere of ``radius`` (m) centred at the origin: a subdivided icosahedron.

    ``20 * 4**subdivisions`` faces and ``10 * 4**subdivisions + 2`` vertices, all at exactly
    ``radius`` from the centre (the enclosed volume is slightly below ``4/3 pi r^3``).
    """
    if radius <= 0 or subdivisions < 0:
        raise ValueError("radius must be positive and subdivisions >= 0")
    vertices, faces = _unit_icosphere(int(subdivisions))
    return TriangleMesh(vertices * radius, faces, source=f"icosphere(r={radius}, n={subdivisions})")


def _unit_icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    t = (1.0 + 5.0**0.5) / 2.0
    vertices = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
        dtype=np.float64,
    )  # fmt: skip
    faces = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        dtype=np.int64,
    )  # fmt: skip
    vertices /= np.linalg.norm(vertices, axis=1, keepdims=True)
    for _ in range(subdivisions):
        # Split every edge once (shared edges get one midpoint) and every face into four.
        edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        unique_edges, edge_of = np.unique(np.sort(edges, axis=1), axis=0, return_inverse=True)
        midpoints = vertices[unique_edges].mean(axis=1)
        midpoints /= np.linalg.norm(midpoints, axis=1, keepdims=True)
        mid = edge_of.reshape(3, -1) + len(vertices)  # mid[k, f]: midpoint of edge k of f
        a, b, c = faces.T
        m_ab, m_bc, m_ca = mid
        faces = np.concatenate(
            [
                np.stack([a, m_ab, m_ca], 1),
                np.stack([b, m_bc, m_ab], 1),
                np.stack([c, m_ca, m_bc], 1),
                np.stack([m_ab, m_bc, m_ca], 1),
            ]
        )
        vertices = np.concatenate([vertices, midpoints])
    return vertices, faces


def revolution(
    profile_radius, profile_z, segments: int = 48, source: str | None = None
) -> TriangleMesh:
    """Solid of revolution about the z axis from a profile listed bottom to top.

    ``profile_radius[k] > 0`` is the radius at height ``profile_z[k]`` (increasing). The
    bottom and top are closed by flat caps with a centre vertex.
    """
    r = np.asarray(profile_radius, dtype=np.float64)
    z = np.asarray(profile_z, dtype=np.float64)
    if r.shape != z.shape or r.ndim != 1 or len(r) < 2 or np.any(r <= 0) or np.any(np.diff(z) <= 0):
        raise ValueError("profile needs >= 2 positive radii at strictly increasing heights")
    if segments < 3:
        raise ValueError("segments must be at least 3")
    rings, k = len(r), int(segments)
    theta = 2.0 * np.pi * np.arange(k) / k
    ring_vertices = np.stack(
        [r[:, None] * np.cos(theta), r[:, None] * np.sin(theta), np.repeat(z[:, None], k, 1)],
        axis=-1,
    ).reshape(-1, 3)
    bottom_centre, top_centre = rings * k, rings * k + 1
    vertices = np.concatenate([ring_vertices, [[0.0, 0.0, z[0]], [0.0, 0.0, z[-1]]]])
    ring, j = np.meshgrid(np.arange(rings - 1), np.arange(k), indexing="ij")
    p00 = (ring * k + j).ravel()
    p01 = (ring * k + (j + 1) % k).ravel()
    p10, p11 = p00 + k, p01 + k
    # theta increases counter-clockwise seen from +z, so (p00, p01, p11) faces outwards.
    side = np.concatenate([np.stack([p00, p01, p11], 1), np.stack([p00, p11, p10], 1)])
    jj = np.arange(k)
    bottom = np.stack([np.full(k, bottom_centre), (jj + 1) % k, jj], 1)
    top_ring = (rings - 1) * k
    top = np.stack([np.full(k, top_centre), top_ring + jj, top_ring + (jj + 1) % k], 1)
    return TriangleMesh(vertices, np.concatenate([side, bottom, top]), source=source)


def cylinder(radius: float = 0.03, height: float = 0.1, segments: int = 48) -> TriangleMesh:
    """Closed cylinder along z, base on z = 0, ``segments`` sides (polygonal section)."""
    return revolution(
        [radius, radius], [0.0, height], segments, source=f"cylinder(r={radius}, h={height})"
    )


def bottle(
    radius: float = 0.035,
    height: float = 0.2,
    segments: int = 48,
    neck_radius: float | None = None,
    neck_height: float | None = None,
) -> TriangleMesh:
    """Bottle along z standing on z = 0: a cylindrical body, a smooth shoulder and a neck.

    Defaults: neck radius ``0.4 radius``, neck length ``0.2 height``, shoulder (cosine
    blend) over the ``0.15 height`` below the neck.
    """
    neck_radius = 0.4 * radius if neck_radius is None else neck_radius
    neck_height = 0.2 * height if neck_height is None else neck_height
    if not (0 < neck_radius <= radius and 0 < neck_height < 0.8 * height):
        raise ValueError("need 0 < neck_radius <= radius and 0 < neck_height < 0.8 height")
    shoulder_top = height - neck_height
    shoulder_bottom = shoulder_top - 0.15 * height
    blend = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, 9))  # 0 -> 1 smoothly
    z = np.concatenate(
        [[0.0], shoulder_bottom + blend * (shoulder_top - shoulder_bottom), [height]]
    )
    r = np.concatenate([[radius], radius + blend * (neck_radius - radius), [neck_radius]])
    return revolution(r, z, segments, source=f"bottle(r={radius}, h={height})")


def l_tool(
    handle_length: float = 0.15,
    head_length: float = 0.06,
    width: float = 0.02,
    thickness: float = 0.015,
) -> TriangleMesh:
    """An L-shaped flat tool: a handle along x and a head along y, as one watertight prism.

    The union of a ``handle_length x width`` bar and a ``width x head_length`` bar, joined
    at the corner at the origin, extruded over z in [0, thickness]. It is built as one
    L-shaped polygon extruded (not two overlapping boxes), so no internal faces remain.
    The result is then centred in x and y on its bounding box.
    """
    if min(handle_length, head_length, width, thickness) <= 0 or width >= min(
        handle_length, head_length
    ):
        raise ValueError("lengths must be positive and width smaller than both arm lengths")
    polygon = np.array(
        [[0, 0], [handle_length, 0], [handle_length, width], [width, width],
         [width, head_length], [0, head_length]],
        dtype=np.float64,
    )  # fmt: skip
    mesh = extrude_polygon(polygon, thickness)
    centre = 0.5 * (mesh.bounds[0] + mesh.bounds[1])
    return TriangleMesh(mesh.vertices - [centre[0], centre[1], 0.0], mesh.faces, source="l_tool")


def _smooth_noise(
    directions: np.ndarray, rng: np.random.Generator, waves: int, freq: tuple[float, float]
) -> np.ndarray:
    """Sum of ``waves`` plane waves ``cos(w d.u + phase)`` on unit vectors, scaled to [-1, 1]."""
    axes = rng.normal(size=(waves, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    frequency = rng.uniform(*freq, size=waves)
    phase = rng.uniform(0.0, 2.0 * np.pi, size=waves)
    amplitude = 1.0 / frequency  # lower frequencies dominate: a smooth, natural look
    field = np.cos(directions @ axes.T * frequency + phase) @ amplitude
    return field / np.max(np.abs(field))


def blob(
    radius: float = 0.05,
    subdivisions: int = 5,
    roughness: float = 0.2,
    seed: int = 0,
    bump_amplitude: float = 0.015,
    axis_scale=(1.0, 0.9, 1.2),
) -> TriangleMesh:
    """A dense, irregular, scan-like closed surface, centred in x and y, resting on z = 0.

    A subdivided icosphere (``10 * 4**subdivisions + 2`` vertices; 10,242 for 5) whose
    radius along each direction ``u`` is
    ``radius * (1 + roughness * low(u) + bump_amplitude * high(u))``, with ``low`` a smooth
    low-frequency field and ``high`` small high-frequency bumps (both in [-1, 1]), then
    stretched per axis by ``axis_scale``. The surface stays star-shaped (the radius stays
    positive), so it cannot self-intersect and keeps the icosphere's watertight topology.
    Deterministic for a given ``seed``. The bounding box is then centred in x and y and its
    lowest point moved to z = 0.
    """
    if radius <= 0 or not (0 <= roughness + bump_amplitude < 0.9):
        raise ValueError("radius must be positive and roughness + bump_amplitude < 0.9")
    rng = np.random.default_rng(seed)
    directions, faces = _unit_icosphere(int(subdivisions))
    low = _smooth_noise(directions, rng, waves=6, freq=(1.0, 3.0))
    high = _smooth_noise(directions, rng, waves=24, freq=(10.0, 25.0))
    radial = radius * (1.0 + roughness * low + bump_amplitude * high)
    vertices = directions * radial[:, None] * np.asarray(axis_scale, dtype=np.float64)
    low_corner, high_corner = vertices.min(axis=0), vertices.max(axis=0)
    centre = 0.5 * (low_corner + high_corner)
    vertices = vertices - [centre[0], centre[1], low_corner[2]]
    return TriangleMesh(vertices, faces, source=f"blob(r={radius}, n={subdivisions}, seed={seed})")


def open_basket(extents=(0.36, 0.24, 0.2), wall_thickness: float = 0.005) -> TriangleMesh:
    """A thin-walled, open-top box (a basket) as a closed solid, resting on z = 0.

    Outer size ``extents`` (x, y, z), centred in x and y. The walls and floor are
    ``wall_thickness`` thick; the solid's surface is the outer box without its top, the
    inner cavity (walls and floor, normals pointing into the cavity) and the rim at the top
    joining them, so it is watertight with a positive volume.
    """
    lx, ly, lz = (float(v) for v in np.asarray(extents, dtype=np.float64).reshape(3))
    t = float(wall_thickness)
    if min(lx, ly, lz, t) <= 0 or 2 * t >= min(lx, ly) or t >= lz:
        raise ValueError("extents and wall_thickness must be positive, walls thinner than the box")
    ox, oy, ix, iy = lx / 2, ly / 2, lx / 2 - t, ly / 2 - t
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)  # CCW from +z
    outer_bottom = np.column_stack([square * [ox, oy], np.zeros(4)])  # 0..3
    outer_top = np.column_stack([square * [ox, oy], np.full(4, lz)])  # 4..7
    inner_top = np.column_stack([square * [ix, iy], np.full(4, lz)])  # 8..11
    inner_bottom = np.column_stack([square * [ix, iy], np.full(4, t)])  # 12..15
    vertices = np.concatenate([outer_bottom, outer_top, inner_top, inner_bottom])
    j = np.arange(4)
    jn = (j + 1) % 4

    def quads(a, b, c, d):  # quad a-b-c-d (counter-clockwise seen from outside the solid)
        return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])

    faces = np.concatenate(
        [
            np.array([[0, 2, 1], [0, 3, 2]]),  # outer bottom, normal -z
            quads(j, jn, jn + 4, j + 4),  # outer walls, normals away from the axis
            quads(j + 4, jn + 4, jn + 8, j + 8),  # rim at z = lz, normal +z
            quads(j + 8, jn + 8, jn + 12, j + 12),  # inner walls, normals into the cavity
            np.array([[12, 13, 14], [12, 14, 15]]),  # cavity floor at z = t, normal +z
        ]
    )
    return TriangleMesh(vertices, faces, source="open_basket")


# ---------------------------------------------------------------------------- environments
def heightfield_solid(
    height, size: float = 1.0, depth: float = 0.25, resolution: int = 41, source: str | None = None
) -> TriangleMesh:
    """A solid whose top is the height field ``z = height(x, y)`` over [0, size]^2.

    ``height`` is a vectorised function of (x, y) arrays (metres); the top is a
    ``resolution x resolution`` vertex grid, the bottom is flat at ``z = -depth`` (which
    must lie below the whole top surface), and vertical walls close the sides.
    """
    if resolution < 2 or size <= 0 or depth <= 0:
        raise ValueError("need resolution >= 2, size > 0 and depth > 0")
    u = np.linspace(0.0, size, int(resolution))
    x, y = np.meshgrid(u, u, indexing="xy")  # x grows along columns, y along rows
    z = np.asarray(height(x, y), dtype=np.float64) * np.ones_like(x)
    if np.min(z) <= -depth:
        raise ValueError(f"the height field dips below the bottom z = {-depth}")
    top = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    mesh = _solid_below_surface(top, _grid_faces(len(u), len(u)), -float(depth))
    return TriangleMesh(mesh.vertices, mesh.faces, source=source)


def plane_slab(size: float = 1.0, depth: float = 0.25) -> TriangleMesh:
    """A flat table: [0, size]^2 x [-depth, 0], top face at z = 0 (the paper's plane)."""
    mesh = box((size, size, depth))
    return TriangleMesh(
        mesh.vertices + [size / 2, size / 2, -depth / 2], mesh.faces, source="plane_slab"
    )


def _profile_solid(profile_xz: np.ndarray, size: float, source: str) -> TriangleMesh:
    """Extrude a counter-clockwise (x, z) profile along y over [0, size]."""
    prism = extrude_polygon(profile_xz, size)  # profile in (u, v), extruded along w
    # Map (u, v, w) -> (x, z, y): that permutation is a reflection, which transformed()
    # compensates by reversing the winding.
    axes = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    mesh = prism.transformed(axes)
    return TriangleMesh(mesh.vertices, mesh.faces, source=source)


def step(
    height: float = 0.03, position: float = 0.5, size: float = 1.0, depth: float = 0.25
) -> TriangleMesh:
    """A step: floor z = 0 for x < ``position``, raised floor z = ``height`` beyond it."""
    if not (0 < position < size) or height <= 0:
        raise ValueError("need 0 < position < size and height > 0")
    profile = np.array(
        [[0, -depth], [size, -depth], [size, height], [position, height], [position, 0], [0, 0]],
        dtype=np.float64,
    )
    return _profile_solid(profile, size, f"step(h={height})")


def slope(
    angle_deg: float = 15.0,
    start: float = 0.3,
    end: float = 0.7,
    size: float = 1.0,
    depth: float = 0.25,
) -> TriangleMesh:
    """A ramp: floor z = 0 for x < ``start``, incline at ``angle_deg`` up to x = ``end``,
    then a plateau at ``(end - start) tan(angle)``."""
    if not (0 < start < end < size) or not (0 < angle_deg < 80):
        raise ValueError("need 0 < start < end < size and 0 < angle_deg < 80")
    top = (end - start) * np.tan(np.radians(angle_deg))
    profile = np.array(
        [[0, -depth], [size, -depth], [size, top], [end, top], [start, 0], [0, 0]],
        dtype=np.float64,
    )
    return _profile_solid(profile, size, f"slope({angle_deg} deg)")


def bowl(
    sag: float = 0.1, size: float = 1.0, depth: float = 0.25, resolution: int = 41
) -> TriangleMesh:
    """A concave paraboloid dish: z = 0 at the centre of the footprint, rising to ``sag``
    at the middle of each side: ``z = sag * (r / (size / 2))**2``."""
    half = size / 2.0
    return heightfield_solid(
        lambda x, y: sag * ((x - half) ** 2 + (y - half) ** 2) / half**2,
        size, depth, resolution, source=f"bowl(sag={sag})",
    )  # fmt: skip


def curve(
    amplitude: float = 0.03,
    wavelength: float = 0.5,
    size: float = 1.0,
    depth: float = 0.25,
    resolution: int = 41,
) -> TriangleMesh:
    """A smoothly undulating floor ``z = amplitude * sin(2 pi x / wavelength)`` (mean 0)."""
    return heightfield_solid(
        lambda x, y: amplitude * np.sin(2.0 * np.pi * x / wavelength) + 0.0 * y,
        size, depth, resolution, source=f"curve(a={amplitude}, wavelength={wavelength})",
    )  # fmt: skip


# ------------------------------------------------------- scenes of walls, corners, shelves
def scanned_table(
    noise: float = 2e-4,
    waviness: float = 5e-4,
    size: float = 1.0,
    depth: float = 0.25,
    resolution: int = 61,
    seed: int = 0,
) -> TriangleMesh:
    """A table top as a depth scan gives it: a height-field mesh around ``z = 0`` with
    independent Gaussian height noise of standard deviation ``noise`` (m) at every vertex
    and a smooth ``waviness`` (m) of 0.3 x 0.4 m wavelength (a warped board). A flat face
    set on it rests on three or four vertices, generically at a small tilt, and the points
    that carry it change as it slides."""
    rng = np.random.default_rng(seed)

    def height(x, y):
        return (waviness * np.sin(2.0 * np.pi * x / 0.3 + 1.0) * np.cos(2.0 * np.pi * y / 0.4)
                + rng.normal(0.0, noise, size=np.shape(x)))

    return heightfield_solid(height, size, depth, resolution,
                             source=f"scanned_table(noise={noise}, waviness={waviness}, seed={seed})")


def cell_union(xs, ys, zs, occupied, source: str | None = None) -> TriangleMesh:
    """The boundary of a union of cells of a rectilinear grid, as one closed mesh.

    ``xs``, ``ys``, ``zs`` are increasing breakpoints; ``occupied[i, j, k]`` says whether the
    cell ``[xs[i], xs[i+1]] x [ys[j], ys[j+1]] x [zs[k], zs[k+1]]`` is solid. Every face
    between a solid and an empty cell becomes two triangles, outward; all vertices lie on
    the grid, so there are no T-junctions and the mesh is watertight as long as no two
    solid cells touch along an edge only (checked). Floors, walls, corners, shelves and
    bins with exactly planar faces and sharp concave edges are unions of a few cells.
    """
    axes = [np.asarray(a, dtype=np.float64) for a in (xs, ys, zs)]
    occ = np.asarray(occupied, dtype=bool)
    if occ.shape != tuple(len(a) - 1 for a in axes) or any(np.any(np.diff(a) <= 0) for a in axes):
        raise ValueError("occupied must have shape (len(xs)-1, len(ys)-1, len(zs)-1), breakpoints increasing")
    shape = tuple(len(a) for a in axes)

    def vid(i, j, k):
        return (i * shape[1] + j) * shape[2] + k

    faces = []
    for axis in range(3):
        pad = [(0, 0)] * 3
        pad[axis] = (1, 1)
        o = np.pad(occ, pad)
        lo = np.take(o, np.arange(o.shape[axis] - 1), axis=axis)
        hi = np.take(o, np.arange(1, o.shape[axis]), axis=axis)
        for outward, mask in ((1, lo & ~hi), (-1, hi & ~lo)):
            idx = np.argwhere(mask)  # (m, 3): face at breakpoint idx[axis] of cell idx
            if not len(idx):
                continue
            u, w = (axis + 1) % 3, (axis + 2) % 3  # (u, w, axis) right-handed
            corners = []
            for du, dw in ((0, 0), (1, 0), (1, 1), (0, 1)):
                c = idx.copy()
                c[:, u] += du
                c[:, w] += dw
                corners.append(vid(c[:, 0], c[:, 1], c[:, 2]))
            a, b, c, d = corners if outward > 0 else corners[::-1]
            faces += [np.stack([a, b, c], 1), np.stack([a, c, d], 1)]
    faces = np.concatenate(faces)
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    used, faces = np.unique(faces, return_inverse=True)
    mesh = TriangleMesh(grid[used], faces.reshape(-1, 3), source=source or "cell_union")
    if not mesh.is_watertight():
        raise ValueError(f"{mesh.source}: solid cells touch along an edge only; the union is not a closed manifold")
    return mesh


def wall(
    wall_y: float = 0.6, thickness: float = 0.05, height: float = 0.15, size: float = 1.0, depth: float = 0.25
) -> TriangleMesh:
    """Floor z = 0 over [0, size]^2 with a wall along x on ``y in [wall_y, wall_y + thickness]``
    up to z = ``height``: a concave edge at ``(y = wall_y, z = 0)``."""
    if not (0 < wall_y < wall_y + thickness <= size) or height <= 0:
        raise ValueError("need 0 < wall_y < wall_y + thickness <= size and height > 0")
    ys = [0.0, wall_y, wall_y + thickness] + ([size] if wall_y + thickness < size else [])
    occ = np.zeros((1, len(ys) - 1, 2), dtype=bool)
    occ[0, :, 0] = True
    occ[0, 1, 1] = True
    return cell_union([0.0, size], ys, [-depth, 0.0, height], occ, source=f"wall(y={wall_y}, h={height})")


def corner(
    wall_x: float = 0.7, wall_y: float = 0.6, thickness: float = 0.05, height: float = 0.15,
    size: float = 1.0, depth: float = 0.25,
) -> TriangleMesh:
    """Floor z = 0 with two walls up to ``height``: one along x beyond ``y = wall_y``, one along
    y beyond ``x = wall_x`` (each ``thickness`` thick); the inner corner is at
    ``(wall_x, wall_y, 0)``, where three planes meet."""
    if not (0 < wall_x and wall_x + thickness <= size and 0 < wall_y and wall_y + thickness <= size):
        raise ValueError("walls must lie inside the footprint")
    xs = [0.0, wall_x, wall_x + thickness, size]
    ys = [0.0, wall_y, wall_y + thickness, size]
    occ = np.zeros((3, 3, 2), dtype=bool)
    occ[:, :, 0] = True
    occ[:2, 1, 1] = True  # the wall along x, up to the x-wall
    occ[1, :2, 1] = True  # the wall along y
    return cell_union(xs, ys, [-depth, 0.0, height], occ, source=f"corner(x={wall_x}, y={wall_y})")


def shelf(
    board_z: float = 0.3, board_thickness: float = 0.015, x_range=(0.2, 0.8), y_range=(0.3, 0.7),
    back_thickness: float = 0.02, back_height: float = 0.2,
) -> TriangleMesh:
    """A free shelf: a thin board (top at ``board_z``) over ``x_range x y_range`` with a back
    wall rising ``back_height`` above it beyond ``y = y_range[1]``, as one closed mesh (an L
    section in the yz plane). The board is thin on purpose: its medial plane lies
    ``board_thickness / 2`` under the surface."""
    x0, x1 = x_range
    y0, y1 = y_range
    zs = [board_z - board_thickness, board_z, board_z + back_height]
    occ = np.zeros((1, 2, 2), dtype=bool)
    occ[0, :, 0] = True
    occ[0, 1, 1] = True
    return cell_union([x0, x1], [y0, y1, y1 + back_thickness], zs, occ,
                      source=f"shelf(z={board_z}, t={board_thickness})")
