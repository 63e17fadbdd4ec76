"""Height maps to triangle meshes, and mesh files.

A pixel ``(row, col)`` becomes the vertex ``(x, y, z) = (col, H - 1 - row,
height)`` of the camera frame (:mod:`photostereo.conventions`: x right, y up, z
toward the camera), or the given back-projected point. Each 2x2 block of pixels
whose four corners are all in the mask gives two triangles, wound
counter-clockwise seen from +z so that their normals face the camera.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from photostereo.conventions import check_array, check_path, check_type
from photostereo.errors import PhotostereoError

if TYPE_CHECKING:
    import trimesh  # imported where used: it takes about a second, and every CLI command loads this module

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = ["MESH_FORMATS", "grid_triangles", "height_to_mesh", "export_mesh", "load_mesh"]


MESH_FORMATS = {".ply": "ply", ".obj": "obj", ".stl": "stl", ".glb": "glb"}
"""File suffix to trimesh file type, for :func:`export_mesh` and :func:`load_mesh`."""


def grid_triangles(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The triangles of a pixel grid over a mask, and the pixel of each vertex.

    Only pixels that are a corner of at least one complete quad become vertices, so
    the mesh has no unreferenced vertices (an isolated pixel cannot be drawn).

    Parameters
    ----------
    mask : (H, W) bool

    Returns
    -------
    vertex_pixels : (V, 2) int64
        ``(row, col)`` of each vertex, in row-major order.
    faces : (F, 3) int64
        Vertex indices; counter-clockwise seen from +z with y = H - 1 - row.

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.mesh import grid_triangles
    >>> vertex_pixels, faces = grid_triangles(np.ones((2, 3), bool))
    >>> len(vertex_pixels), faces.tolist()
    (6, [[0, 3, 1], [1, 4, 2], [1, 3, 4], [2, 4, 5]])
    """
    mask = check_array("mask", mask, (None, None), dtype_kind="b")
    quad = mask[:-1, :-1] & mask[:-1, 1:] & mask[1:, :-1] & mask[1:, 1:]
    used = np.zeros_like(mask)
    used[:-1, :-1] |= quad
    used[:-1, 1:] |= quad
    used[1:, :-1] |= quad
    used[1:, 1:] |= quad
    index = np.full(mask.shape, -1, dtype=np.int64)
    vertex_pixels = np.argwhere(used)
    index[used] = np.arange(len(vertex_pixels))
    rows, cols = np.nonzero(quad)
    top_left = index[rows, cols]
    top_right = index[rows, cols + 1]
    bottom_left = index[rows + 1, cols]
    bottom_right = index[rows + 1, cols + 1]
    # Row r is above row r+1 (y up), so (top-left, bottom-left, top-right) turns
    # counter-clockwise in the x-y plane: its normal points along +z.
    faces = np.concatenate(
        [
            np.stack([top_left, bottom_left, top_right], axis=1),
            np.stack([top_right, bottom_left, bottom_right], axis=1),
        ]
    )
    return vertex_pixels, faces


def _colors_rgba8(colors: np.ndarray) -> np.ndarray:
    """(V, C) float in [0, 1] (C = 1 or 3; NaN allowed) to (V, 4) uint8 RGBA."""
    colors = np.nan_to_num(np.asarray(colors, dtype=np.float64), nan=0.0)
    if colors.shape[1] == 1:
        colors = np.repeat(colors, 3, axis=1)
    rgb = np.round(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)
    return np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)


def height_to_mesh(
    height: np.ndarray,
    mask: np.ndarray | None = None,
    vertex_colors: np.ndarray | None = None,
    points: np.ndarray | None = None,
) -> trimesh.Trimesh:
    """Triangulate a height map (or a map of 3-D points) over a mask.

    Parameters
    ----------
    height : (H, W) float
        Height along +z in pixel units; NaN outside the surface.
    mask : (H, W) bool, optional
        Pixels to mesh; default: where ``height`` (or ``points``) is finite. Pixels
        in the mask whose height or point is not finite are left out.
    vertex_colors : (H, W, C) or (H, W) float, optional
        Colours in [0, 1] (C = 1 grey or 3 RGB), e.g. the albedo; values outside
        [0, 1] are clipped and NaN becomes black. Stored as 8-bit RGBA.
    points : (H, W, 3) float, optional
        Camera-frame vertex positions (e.g. back-projected through a perspective
        camera) used instead of ``(col, H - 1 - row, height)``.

    Returns
    -------
    mesh : trimesh.Trimesh
        ``V`` vertices (float64) and ``F`` faces, unprocessed (vertex order is the
        row-major order of the meshed pixels). ``mesh.metadata["vertex_pixels"]``
        holds the ``(V, 2)`` int64 ``(row, col)`` of each vertex.

    Raises
    ------
    PhotostereoError
        On mismatched shapes, or when no 2x2 block of valid pixels exists.

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".
    .. [2] Turk, G. (1994). The PLY polygon file format (Stanford University); written by
           trimesh.

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.mesh import height_to_mesh
    >>> mesh = height_to_mesh(np.zeros((3, 3), np.float32))
    >>> len(mesh.vertices), len(mesh.faces), (mesh.face_normals[0].round(3) + 0.0).tolist()
    (9, 8, [0.0, 0.0, 1.0])
    """
    dims: dict = {}
    height = check_array("height", height, ("H", "W"), dtype_kind="fiu", dims=dims)
    if points is not None:
        points = check_array("points", points, ("H", "W", 3), dtype_kind="fiu", dims=dims)
        finite = np.all(np.isfinite(points), axis=2)
    else:
        finite = np.isfinite(height)
    if mask is None:
        mask = finite
    else:
        mask = check_array("mask", mask, ("H", "W"), dtype_kind="b", dims=dims) & finite
    if vertex_colors is not None:
        vertex_colors = np.asarray(vertex_colors)
        if vertex_colors.ndim == 2:
            vertex_colors = vertex_colors[:, :, None]
        vertex_colors = check_array("vertex_colors", vertex_colors, ("H", "W", "C"), dtype_kind="fiu", dims=dims)
        if dims["C"] not in (1, 3):
            raise PhotostereoError(f"vertex_colors: expected 1 or 3 channels, got {dims['C']}")

    import trimesh

    vertex_pixels, faces = grid_triangles(mask)
    if len(faces) == 0:
        h, w = mask.shape
        if min(h, w) < 2:
            raise PhotostereoError(f"height: the map is {w}x{h} pixels, one pixel {'tall' if h < 2 else 'wide'}; "
                                   "a mesh needs a stack of at least 2x2 pixels")
        valid = int(mask.sum())
        raise PhotostereoError(f"height: no 2x2 block of valid pixels to triangulate ({valid} valid "
                               f"pixel{'' if valid == 1 else 's'} under the mask and the finite heights, none with "
                               "its three neighbours right and below; a mesh needs at least one 2x2 block)")
    rows, cols = vertex_pixels[:, 0], vertex_pixels[:, 1]
    if points is not None:
        vertices = points[rows, cols].astype(np.float64)
    else:
        vertices = np.stack(
            [cols.astype(np.float64), (height.shape[0] - 1 - rows).astype(np.float64),
             height[rows, cols].astype(np.float64)],
            axis=1,
        )
    colors = _colors_rgba8(vertex_colors[rows, cols]) if vertex_colors is not None else None
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_colors=colors, process=False)
    mesh.metadata["vertex_pixels"] = vertex_pixels
    return mesh


def mesh_format(path) -> str:
    """The trimesh file type for a mesh path, from its suffix (PLY, OBJ, STL, GLB)."""
    suffix = Path(path).suffix.lower()
    if suffix not in MESH_FORMATS:
        raise PhotostereoError(
            f"{path}: unknown mesh format {suffix or '(no suffix)'!r}; use one of {', '.join(MESH_FORMATS)}"
        )
    return MESH_FORMATS[suffix]


def export_mesh(mesh: trimesh.Trimesh, path) -> Path:
    """Write a mesh in the format its suffix names, atomically.

    PLY is binary little-endian with per-vertex RGBA; OBJ carries vertex colours as
    ``v x y z r g b``; GLB carries them as the COLOR_0 attribute; STL has geometry
    only.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    path : str or Path
        Ends in ``.ply``, ``.obj``, ``.stl`` or ``.glb``.

    Returns
    -------
    path : Path

    Raises
    ------
    PhotostereoError
        ``mesh`` is not a mesh, ``path`` not a path or of an unknown format, or
        the file cannot be written.

    References
    ----------
    .. [1] Turk, G. (1994). The PLY polygon file format (Stanford University); written by
           trimesh.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo.mesh import export_mesh, height_to_mesh, load_mesh
    >>> mesh = height_to_mesh(np.zeros((3, 3), np.float32))
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     path = export_mesh(mesh, Path(folder) / "plane.ply")
    ...     print(path.name, len(load_mesh(path).faces))
    plane.ply 8
    """
    import trimesh

    from photostereo.io import atomic_path

    check_type("mesh", mesh, trimesh.Trimesh, "a trimesh.Trimesh (from height_to_mesh)")
    path = Path(check_path("path", path))
    file_type = mesh_format(path)
    # The pixel map is ndarray metadata that some exporters try to serialise.
    export = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, process=False,
                             visual=mesh.visual.copy())
    if file_type == "ply":
        data = export.export(file_type="ply", encoding="binary")
    elif file_type == "obj":
        data = export.export(file_type="obj", include_color=True, include_normals=False,
                             include_texture=False, write_texture=False)
    else:
        data = export.export(file_type=file_type)
    try:
        with atomic_path(path) as tmp:
            tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    except OSError as exc:
        raise PhotostereoError(f"{path}: cannot write mesh ({exc.strerror})") from None
    return path


def load_mesh(path) -> trimesh.Trimesh:
    """Read a PLY, OBJ, STL or GLB file as one triangle mesh.

    Vertex order is kept as written. A GLB (or any file holding a scene) is
    flattened into a single mesh; an STL, which stores three corners per
    triangle, has its coincident corners merged back into shared vertices.

    References
    ----------
    .. [1] Turk, G. (1994). The PLY polygon file format (Stanford University); written by
           trimesh.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> from photostereo.mesh import export_mesh, height_to_mesh, load_mesh
    >>> with tempfile.TemporaryDirectory() as folder:
    ...     path = export_mesh(height_to_mesh(np.zeros((4, 4), np.float32)), Path(folder) / "plane.obj")
    ...     print(len(load_mesh(path).vertices))
    16
    """
    import trimesh

    path = Path(path)
    file_type = mesh_format(path)
    if not path.is_file():
        raise PhotostereoError(f"{path}: mesh file not found")
    try:
        loaded = trimesh.load(path, file_type=file_type, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise PhotostereoError(f"{path}: cannot read mesh ({exc})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise PhotostereoError(f"{path}: holds no triangles")
    if file_type == "stl":
        loaded.merge_vertices()
    return loaded
