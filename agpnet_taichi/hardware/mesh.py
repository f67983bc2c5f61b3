"""Height maps as meshes: export a height map as a watertight solid (PLY, STL, GLB), and import a terrain mesh
into a height map by casting vertical rays, for real terrains as initial states.

Grid convention (the simulator's): ``heights[i, j]`` is the height (m) of the cell in row ``i`` (along y) and
column ``j`` (along x); the cell spans x in ``[ox + j dx, ox + (j + 1) dx]`` and y in ``[oy + i dx, oy + (i + 1)
dx]`` with ``(ox, oy)`` the grid's ``origin`` (default ``(0, 0)``, the site's corner), so its centre is at
``(ox + (j + 0.5) dx, oy + (i + 0.5) dx)``. z is up.

The solid (``height_map_to_mesh``)
    The top surface is a continuous triangulated surface: every cell is split into four triangles that meet at
    a vertex over the cell's centre, at the cell's height ``h[i, j]``; a vertex over each cell corner sits at
    the mean height of the (one to four) cells that share the corner. Under this surface the volume of the
    cells is exactly ``sum(h - base) * dx^2``, the simulator's own definition: a cell's four triangles hold
    ``dx^2 (h / 3 + sum of its four corner heights / 6)``; a corner shared by n cells is their mean and is
    counted in those n cells, so the corner terms add up to ``4 sum(h) / 6`` (heights above ``base``). The
    surface has no cliffs, so it also views and prints well. Vertical walls close the grid's border and a flat
    bottom at ``base`` closes the solid. It is watertight for every height map: each edge of the surface
    is shared by exactly two triangles. A "voxel column" solid (a flat top per cell, cliffs between cells)
    has the same volume, but where four cells meet in a checkerboard pattern its edge is shared by four faces,
    so it is not a valid (manifold) solid; a bilinear surface over the centres has the trapezoid-rule volume
    instead. Sampling this surface at a cell centre gives the cell's height back exactly.

The formats
    PLY is written by this module with double-precision vertices, so a PLY round trip is exact. STL (binary)
    and GLB store 32-bit floats by their specifications: heights come back rounded to float32 (about 6e-8
    relative), exactly when the values are float32-representable. glTF is +Y up, so GLB files are written
    rotated (file (x, y, z) = world (x, z, -y)) and ``mesh_to_height_map`` rotates .glb/.gltf files back.

The import (``mesh_to_height_map``)
    Casts a ray straight down through every cell centre and takes the highest hit. Vertical rays make this a
    2-D point-in-triangle test in the mesh's xy projection, done here in numpy: exact, and with no need for
    trimesh's ``mesh.ray`` engine, which needs ``rtree`` (or ``embreex``), not dependencies of trimesh's core.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import trimesh

from ..io import atomic_write

FORMATS = (".ply", ".stl", ".glb")
"""File suffixes ``export_height_map`` writes."""

_Y_UP = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
"""World (z up) to glTF (+Y up): (x, y, z) -> (x, z, -y), a rotation (exact in floating point)."""

_INSIDE_EPS = 1e-10
"""Barycentric tolerance of the ray cast: a centre on a triangle's edge or vertex counts as inside."""


# ---- validation -------------------------------------------------------------------------------------------
def _cell_size(cell_size) -> float:
    ok = isinstance(cell_size, (int, float, np.integer, np.floating)) and not isinstance(cell_size, bool)
    if not ok or not math.isfinite(cell_size) or cell_size <= 0:
        raise ValueError(f"cell_size must be a finite number > 0 (m), got {cell_size!r}")
    return float(cell_size)


def _heights(heights) -> np.ndarray:
    try:
        h = np.asarray(heights, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"heights must be a 2-D array of numbers (m): {e}") from None
    if h.ndim != 2 or h.size == 0:
        raise ValueError(f"heights must be a non-empty 2-D array (rows along y, columns along x), "
                         f"got shape {h.shape}")
    bad = int(np.count_nonzero(~np.isfinite(h)))
    if bad:
        raise ValueError(f"heights must be finite: {bad} of {h.size} values are NaN or infinite")
    return h


def _origin(origin) -> tuple[float, float]:
    o = np.asarray(origin, dtype=np.float64)
    if o.shape != (2,) or not np.all(np.isfinite(o)):
        raise ValueError(f"origin must be two finite numbers (x, y) (m), got {origin!r}")
    return float(o[0]), float(o[1])


def _shape(shape) -> tuple[int, int]:
    try:
        rows, cols = (int(s) for s in shape)
        ok = all(int(s) == s and not isinstance(s, bool) for s in shape)
    except (TypeError, ValueError):
        ok = False
    if not ok or rows < 1 or cols < 1:
        raise ValueError(f"shape must be two integers >= 1 (rows, cols), got {shape!r}")
    return rows, cols


def default_base(heights, cell_size: float) -> float:
    """The bottom of the solid when ``base`` is None: 0 where every height is > 0, else one cell size below
    the lowest height (the bottom must lie strictly below the surface)."""
    h = _heights(heights)
    lowest = float(h.min())
    return 0.0 if lowest > 0 else lowest - _cell_size(cell_size)


# ---- export -----------------------------------------------------------------------------------------------
def height_map_to_mesh(heights, cell_size, base=None, origin=(0.0, 0.0)) -> trimesh.Trimesh:
    """The watertight solid of a height map (see the module's docstring for the surface).

    ``heights`` (rows, cols) in m, rows along y and columns along x; ``cell_size`` dx (m); ``base`` the z of
    the flat bottom, strictly below every height (default ``default_base``); ``origin`` the (x, y) of the
    grid's corner. The solid's volume is ``sum(heights - base) * cell_size**2``."""
    h = _heights(heights)
    dx = _cell_size(cell_size)
    ox, oy = _origin(origin)
    if base is None:
        base = default_base(h, dx)
    elif (not isinstance(base, (int, float, np.integer, np.floating)) or isinstance(base, bool)
          or not math.isfinite(base) or base >= h.min()):
        raise ValueError(f"base must be a finite number below the lowest height ({h.min():.9g} m), got {base!r}")
    base = float(base)
    rows, cols = h.shape

    # corner heights: the mean of the cells sharing each corner
    total = np.zeros((rows + 1, cols + 1))
    count = np.zeros((rows + 1, cols + 1))
    for di in (0, 1):
        for dj in (0, 1):
            total[di:di + rows, dj:dj + cols] += h
            count[di:di + rows, dj:dj + cols] += 1
    corner_z = total / count

    # vertices: cell centres (rows*cols), top corners and bottom corners ((rows+1)*(cols+1) each), bottom centre
    n_centre, n_corner = rows * cols, (rows + 1) * (cols + 1)
    ci, cj = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    ki, kj = np.meshgrid(np.arange(rows + 1), np.arange(cols + 1), indexing="ij")
    kx, ky = ox + kj.ravel() * dx, oy + ki.ravel() * dx
    vertices = np.concatenate([
        np.column_stack([ox + (cj.ravel() + 0.5) * dx, oy + (ci.ravel() + 0.5) * dx, h.ravel()]),
        np.column_stack([kx, ky, corner_z.ravel()]),
        np.column_stack([kx, ky, np.full(n_corner, base)]),
        [[ox + cols * dx / 2, oy + rows * dx / 2, base]],
    ])
    top0, bot0, bottom_centre = n_centre, n_centre + n_corner, n_centre + 2 * n_corner

    def corner(i, j):
        return top0 + np.asarray(i) * (cols + 1) + np.asarray(j)

    # top: four triangles per cell around its centre, counter-clockwise seen from above (normals up)
    m = np.arange(n_centre)
    i, j = ci.ravel(), cj.ravel()
    c00, c01, c11, c10 = corner(i, j), corner(i, j + 1), corner(i + 1, j + 1), corner(i + 1, j)
    top = np.concatenate([np.column_stack(t) for t in
                          ((m, c00, c01), (m, c01, c11), (m, c11, c10), (m, c10, c00))])

    # the border's corners, counter-clockwise seen from above
    loop = np.concatenate([
        corner(0, np.arange(cols)),                        # y = oy, x rising
        corner(np.arange(rows), cols),                     # x = right edge, y rising
        corner(rows, np.arange(cols, 0, -1)),              # y = top edge, x falling
        corner(np.arange(rows, 0, -1), 0),                 # x = ox, y falling
    ])
    p, q = loop, np.roll(loop, -1)
    pb, qb = p - top0 + bot0, q - top0 + bot0
    walls = np.concatenate([np.column_stack([pb, qb, q]), np.column_stack([pb, q, p])])   # normals outward
    bottom = np.column_stack([np.full(len(loop), bottom_centre), qb, pb])                  # normals down

    faces = np.concatenate([top, walls, bottom]).astype(np.int64)
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


def _ply_bytes(mesh: trimesh.Trimesh) -> bytes:
    """Binary PLY with double-precision vertices (trimesh's own PLY writer stores float32)."""
    v = np.ascontiguousarray(mesh.vertices, dtype="<f8")
    f = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"] = 3
    f["i"] = mesh.faces
    header = ("ply\nformat binary_little_endian 1.0\ncomment agpnet_taichi height map solid\n"
              f"element vertex {len(v)}\nproperty double x\nproperty double y\nproperty double z\n"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    return header.encode("ascii") + v.tobytes() + f.tobytes()


def _suffix(path) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise ValueError(f"path must end in one of {', '.join(FORMATS)} (PLY, STL or GLB), got {str(path)!r}")
    return suffix


def export_height_map(path: str | os.PathLike, heights, cell_size, base=None, origin=(0.0, 0.0)) -> Path:
    """Write the solid of ``height_map_to_mesh(heights, cell_size, base, origin)`` to ``path`` as PLY, STL or
    GLB by its suffix, atomically (a temporary file beside it, then renamed): on any error ``path`` is left as
    it was. Every argument is checked before anything is written. Returns the path."""
    suffix = _suffix(path)
    mesh = height_map_to_mesh(heights, cell_size, base=base, origin=origin)
    if suffix == ".ply":
        data = _ply_bytes(mesh)
    elif suffix == ".stl":
        data = mesh.export(file_type="stl")
    else:
        data = mesh.copy().apply_transform(_Y_UP).export(file_type="glb")

    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())

    return atomic_write(path, write)


# ---- import -----------------------------------------------------------------------------------------------
def _load(mesh_or_path, y_up) -> trimesh.Trimesh:
    if isinstance(mesh_or_path, (str, os.PathLike)):
        path = Path(mesh_or_path)
        if not path.is_file():
            raise FileNotFoundError(f"mesh file {str(path)!r} does not exist")
        try:
            mesh = trimesh.load_mesh(path)
        except Exception as e:  # trimesh raises many kinds for unreadable files
            raise ValueError(f"mesh file {str(path)!r} could not be read as a mesh: {e}") from e
        if y_up is None:
            y_up = path.suffix.lower() in (".glb", ".gltf")
    else:
        mesh = mesh_or_path
    if isinstance(mesh, trimesh.Scene):
        mesh = mesh.to_mesh()
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"mesh_or_path must be a trimesh.Trimesh, a trimesh.Scene or a mesh file, "
                         f"got {type(mesh).__name__}")
    if len(mesh.faces) == 0:
        raise ValueError("the mesh has no triangles")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError("the mesh's vertices must be finite (no NaN or infinity)")
    if y_up:
        mesh = mesh.copy().apply_transform(np.linalg.inv(_Y_UP))
    return mesh


def _cast_down(triangles: np.ndarray, shape: tuple[int, int], dx: float, origin: tuple[float, float],
               chunk: int = 1 << 21) -> np.ndarray:
    """Highest z of ``triangles`` (F, 3, 3) over every cell centre; -inf where none covers it."""
    rows, cols = shape
    best = np.full(rows * cols, -np.inf)
    u = (triangles[:, :, 0] - origin[0]) / dx - 0.5          # grid units: centre (i, j) is at u = j, v = i
    v = (triangles[:, :, 1] - origin[1]) / dx - 0.5
    z = triangles[:, :, 2]
    det = (u[:, 1] - u[:, 0]) * (v[:, 2] - v[:, 0]) - (u[:, 2] - u[:, 0]) * (v[:, 1] - v[:, 0])
    j0 = np.maximum(np.ceil(u.min(axis=1) - 1e-9), 0)
    j1 = np.minimum(np.floor(u.max(axis=1) + 1e-9), cols - 1)
    i0 = np.maximum(np.ceil(v.min(axis=1) - 1e-9), 0)
    i1 = np.minimum(np.floor(v.max(axis=1) + 1e-9), rows - 1)
    keep = (np.abs(det) > 1e-12) & (j1 >= j0) & (i1 >= i0)  # vertical triangles: the others cover their lines
    t = np.flatnonzero(keep)
    nj = (j1[t] - j0[t] + 1).astype(np.int64)
    n = nj * (i1[t] - i0[t] + 1).astype(np.int64)
    ends = np.cumsum(n)
    start = 0
    while start < len(t):
        # a run of triangles with at most ``chunk`` candidate cells (at least one triangle)
        base_count = ends[start - 1] if start else 0
        stop = max(int(np.searchsorted(ends, base_count + chunk, side="right")), start + 1)
        tt, nn, jj_n = t[start:stop], n[start:stop], nj[start:stop]
        which = np.repeat(np.arange(len(tt)), nn)
        k = np.arange(int(nn.sum())) - np.repeat(np.cumsum(nn) - nn, nn)
        tri = tt[which]
        jj = j0[tri] + k % jj_n[which]
        ii = i0[tri] + k // jj_n[which]
        du, dv = jj - u[tri, 0], ii - v[tri, 0]
        l1 = (du * (v[tri, 2] - v[tri, 0]) - (u[tri, 2] - u[tri, 0]) * dv) / det[tri]
        l2 = ((u[tri, 1] - u[tri, 0]) * dv - du * (v[tri, 1] - v[tri, 0])) / det[tri]
        l0 = 1.0 - l1 - l2
        inside = (l0 >= -_INSIDE_EPS) & (l1 >= -_INSIDE_EPS) & (l2 >= -_INSIDE_EPS)
        zz = l0 * z[tri, 0] + l1 * z[tri, 1] + l2 * z[tri, 2]
        cell = (ii * cols + jj).astype(np.int64)
        np.maximum.at(best, cell[inside], zz[inside])
        start = stop
    return best.reshape(rows, cols)


def mesh_to_height_map(mesh_or_path, shape, cell_size, origin=(0.0, 0.0), fill=None, y_up=None) -> np.ndarray:
    """A height map (rows, cols) (m) of a terrain mesh: at every cell centre, the highest point of the mesh
    straight below a ray from above it (z up). ``mesh_or_path`` is a ``trimesh.Trimesh`` (or ``Scene``) or
    any file trimesh loads; ``shape`` (rows, cols) and ``cell_size`` are the grid's, e.g. a ``SimConfig``'s,
    and ``origin`` the world (x, y) of the grid's corner. Cells whose ray hits nothing get ``fill`` (a
    number, NaN allowed); with ``fill=None`` (the default) any such cell raises ``ValueError`` saying how many
    missed. ``y_up`` rotates a +Y-up mesh to z up first; None means: for .glb/.gltf files only.

    For an initial state: ``sim.set_heights(mesh_to_height_map(path, config.shape, config.cell_size))``."""
    rows, cols = _shape(shape)
    dx = _cell_size(cell_size)
    ox, oy = _origin(origin)
    if fill is not None:
        try:
            fill = float(fill)
        except (TypeError, ValueError):
            raise ValueError(f"fill must be a number or None, got {fill!r}") from None
    mesh = _load(mesh_or_path, y_up)
    h = _cast_down(np.asarray(mesh.triangles, dtype=np.float64), (rows, cols), dx, (ox, oy))
    missed = ~np.isfinite(h)
    if missed.any():
        if fill is None:
            lo, hi = mesh.bounds
            raise ValueError(f"{int(missed.sum())} of {rows * cols} cell centres have no mesh below them "
                             f"(grid x in [{ox:g}, {ox + cols * dx:g}], y in [{oy:g}, {oy + rows * dx:g}] m; mesh "
                             f"x in [{lo[0]:g}, {hi[0]:g}], y in [{lo[1]:g}, {hi[1]:g}] m); pass fill= to fill them")
        h[missed] = fill
    return h
