"""Looking at a reconstruction: an interactive pyvista window and off-screen screenshots.

A :class:`Scene` is a mesh in the camera frame plus per-vertex maps to colour it
by (albedo, height, roughness, residual, uncertainty, angular error) and,
optionally, the photometric normals to shade it with. :func:`load_scene` builds
one from what ``photostereo reconstruct`` writes (an OUTDIR), from a mesh file, or
from a ``normals.npy`` alone (shown as a flat, normal-mapped plane).

:class:`MeshViewer` draws a scene under one directional light that the user can
move, with the camera looking down -z (orthographic, as the photometric-stereo
camera). Off screen it renders headless through EGL or OSMesa; :func:`check_opengl`
turns a missing OpenGL library into a :class:`PhotostereoError` that names the
system package to install, instead of the crash VTK would give.
"""

from __future__ import annotations

import ctypes
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from photostereo.conventions import check_array, normalize
from photostereo.errors import PhotostereoError
from photostereo.mesh import MESH_FORMATS, grid_triangles, height_to_mesh, load_mesh

if TYPE_CHECKING:
    import trimesh

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "COLORINGS", "SHADINGS", "VIEWS", "LIGHT_STEP_DEG", "BACKGROUND", "load_scene", "check_opengl",
    "light_from_angles", "angles_from_light", "MeshViewer", "render_screenshot"
]


COLORINGS = ("albedo", "height", "roughness", "residual", "uncertainty", "error")
"""The colourings, in the order of their keys 1..6."""

MAP_FILES = {name: f"{name}.npy" for name in COLORINGS}
"""The OUTDIR file of each colouring."""

TITLES = {
    "albedo": "albedo",
    "height": "height (px)",
    "roughness": "roughness",
    "residual": "RMS residual",
    "uncertainty": "normal uncertainty (deg)",
    "error": "angular error (deg)",
}
COLORMAPS = {"height": "viridis", "roughness": "magma", "residual": "inferno",
             "uncertainty": "cividis", "error": "turbo"}
SHADINGS = ("normals", "mesh")
"""Shade with the photometric normals, or with the normals of the mesh geometry."""

VIEWS = {"top": (0.0, 90.0), "oblique": (-60.0, 30.0), "side": (-90.0, 5.0)}
"""Named camera directions, (azimuth, elevation) in degrees as :func:`light_from_angles`
takes them: ``top`` looks down the view axis like the photometric-stereo camera;
``oblique`` and ``side`` look across the relief, where spikes that a view down the
axis hides stand out."""

LIGHT_STEP_DEG = 10.0
AMBIENT = 0.12
BACKGROUND = (0.16, 0.16, 0.18)

HELP_TEXT = """keys
1-6  colour: albedo height roughness
     residual uncertainty error
j/l  light azimuth   i/k  light elevation
o    light from the camera
drag the yellow ball to move the light
n    shade: photometric / mesh normals
r    reset camera    s  screenshot
h    hide this help  q  quit"""

GL_PACKAGES = "libegl1 libgl1-mesa-dri"
"""Debian/Ubuntu packages that give VTK a headless (EGL, Mesa llvmpipe) OpenGL."""


# ------------------------------------------------------------------------- scene


@dataclass
class Scene:
    """A mesh in the camera frame and what to colour and shade it with.

    Attributes
    ----------
    mesh : trimesh.Trimesh
        V vertices, F faces, camera frame (x right, y up, z toward the camera).
    maps : dict of str to ndarray
        ``"albedo"``: (V, 3) float64 display colours in [0, 1]; every other
        colouring of :data:`COLORINGS`: (V,) float64, NaN where unknown.
    normals : (V, 3) float64 or None
        Photometric normals for shading; rows of NaN fall back to the mesh's.
    source : str
        Where the scene came from, for the window title.
    titles : dict of str to str
        Colour-bar titles (with units) that differ from :data:`TITLES`.
    """

    mesh: trimesh.Trimesh
    maps: dict = field(default_factory=dict)
    normals: np.ndarray | None = None
    source: str = ""
    titles: dict = field(default_factory=dict)

    @property
    def colorings(self) -> list[str]:
        """The colourings this scene can show, in :data:`COLORINGS` order."""
        return [name for name in COLORINGS if name in self.maps]

    def title(self, coloring: str) -> str:
        return self.titles.get(coloring, TITLES[coloring])


def display_colors(albedo: np.ndarray, percentile: float = 99.0) -> np.ndarray:
    """Scale albedo for display: one factor for all channels, the percentile to 1.

    Parameters
    ----------
    albedo : (N, C) float
        C = 1 or 3; NaN allowed.
    percentile : float

    Returns
    -------
    colors : (N, 3) float64 in [0, 1], NaN replaced by 0.
    """
    albedo = np.asarray(albedo, dtype=np.float64)
    if albedo.shape[1] == 1:
        albedo = np.repeat(albedo, 3, axis=1)
    finite = albedo[np.all(np.isfinite(albedo), axis=1)]
    top = np.percentile(finite.max(axis=1), percentile) if len(finite) else 1.0
    scale = 1.0 / top if top > 0 else 1.0
    return np.clip(np.nan_to_num(albedo * scale, nan=0.0), 0.0, 1.0)


def scene_from_maps(
    height: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    maps: dict | None = None,
    source: str = "",
    titles: dict | None = None,
    points: np.ndarray | None = None,
) -> Scene:
    """Build a scene from per-pixel maps.

    The mesh is the height map's (:func:`photostereo.mesh.height_to_mesh`); with
    no height it is a flat plane over the finite normals, shaded by them, so that
    relighting shows the normal map itself.

    Parameters
    ----------
    height : (H, W) float, optional
        NaN outside the surface.
    normals : (H, W, 3) float, optional
        Unit normals, NaN outside. One of ``height`` and ``normals`` is required.
    maps : dict, optional
        ``"albedo"``: (H, W, C) or (H, W) float; other :data:`COLORINGS`: (H, W)
        or (H, W, 1) float.
    source : str
    titles : dict, optional
    points : (H, W, 3) float, optional
        With ``height``: the camera-frame vertex positions (a pinhole camera's
        back-projected points, whose z is the height) instead of ``(col, H - 1 - row, height)``.

    Returns
    -------
    scene : Scene
    """
    dims: dict = {}
    maps = dict(maps or {})
    if normals is not None:
        normals = check_array("normals", normals, ("H", "W", 3), dtype_kind="f", dims=dims)
    if height is not None:
        height = check_array("height", height, ("H", "W"), dtype_kind="fiu", dims=dims)
        mesh = height_to_mesh(height, points=points)
    elif normals is not None:
        flat = np.where(np.all(np.isfinite(normals), axis=2), 0.0, np.nan)
        mesh = height_to_mesh(flat)
    else:
        raise PhotostereoError("scene: needs a height map or a normal map")
    rows, cols = mesh.metadata["vertex_pixels"].T
    vertex_maps = {}
    for name, value in maps.items():
        if name not in COLORINGS:
            raise PhotostereoError(f"maps: unknown colouring {name!r}; choose from {', '.join(COLORINGS)}")
        value = np.asarray(value)
        if value.ndim == 2:
            value = value[:, :, None]
        value = check_array(name, value, ("H", "W", None), dtype_kind="fiu", dims=dims)
        if name == "albedo":
            if value.shape[2] not in (1, 3):
                raise PhotostereoError(f"albedo: expected 1 or 3 channels, got {value.shape[2]}")
            vertex_maps[name] = display_colors(value[rows, cols])
        else:
            if value.shape[2] != 1:
                raise PhotostereoError(f"{name}: expected an (H, W) map, got shape {value.shape}")
            vertex_maps[name] = value[rows, cols, 0].astype(np.float64)
    if height is not None:
        vertex_maps["height"] = mesh.vertices[:, 2].copy()
    else:
        vertex_maps.pop("height", None)
    vertex_normals = None if normals is None else normalize(normals[rows, cols].astype(np.float64))
    return Scene(mesh=mesh, maps=vertex_maps, normals=vertex_normals, source=source, titles=titles or {})


def scene_from_mesh(mesh: trimesh.Trimesh, source: str = "") -> Scene:
    """A scene of a mesh alone: coloured by its vertex colours (if any) or height z."""
    maps = {"height": np.asarray(mesh.vertices[:, 2], dtype=np.float64)}
    visual = mesh.visual
    if getattr(visual, "kind", None) == "vertex":
        rgba = np.asarray(visual.vertex_colors)
        if len(rgba) == len(mesh.vertices):
            maps["albedo"] = rgba[:, :3].astype(np.float64) / 255.0
    return Scene(mesh=mesh, maps=maps, source=source)


def _find_key(data, key):
    """The first value of ``key`` anywhere in nested dicts and lists, or None."""
    if isinstance(data, dict):
        if key in data:
            return data[key]
        data = list(data.values())
    if isinstance(data, list):
        for item in data:
            found = _find_key(item, key)
            if found is not None:
                return found
    return None


def _read_report(report_path: Path) -> dict:
    """An OUTDIR's report.json, or {} where there is none or it cannot be read."""
    if not report_path.is_file():
        return {}
    try:
        report = json.loads(report_path.read_text())
    except (OSError, ValueError):
        return {}
    return report if isinstance(report, dict) else {}


def _roughness_title(report: dict) -> str | None:
    unit = _find_key(report, "roughness_unit")
    return f"roughness ({unit})" if isinstance(unit, str) and unit else None


def _is_pinhole(report: dict) -> bool:
    """Whether the report's height was integrated under a pinhole camera (reconstruct or integrate with --K)."""
    method = report.get("method") or (report.get("integration") or {}).get("method")
    return isinstance(method, str) and method.startswith("perspective")


PINHOLE_MESHES = ("mesh.ply", "mesh.obj", "mesh.glb")
"""The mesh files whose vertex order is kept as written (an STL's is not, its corners merged on reading)."""


def _pinhole_points(folder: Path, height: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame points of a pinhole reconstruction: its mesh file's vertices.

    Its height.npy is their z alone; on the pixel grid it would draw the surface flattened
    or stretched by the ratio of the mean depth to the focal length.
    """
    mesh_path = next((folder / name for name in PINHOLE_MESHES if (folder / name).is_file()), None)
    if mesh_path is None:
        raise PhotostereoError(f"{folder}: the height was integrated under a pinhole camera (report.json), and "
                               f"its points are in the mesh, but there is no {', '.join(PINHOLE_MESHES)}; view "
                               "the mesh file itself")
    vertices = load_mesh(mesh_path).vertices
    pixels, _ = grid_triangles(np.isfinite(height))
    if len(vertices) != len(pixels):
        raise PhotostereoError(f"{mesh_path}: {len(vertices)} vertices, where height.npy meshes {len(pixels)} "
                               "pixels: not the mesh of this height map")
    points = np.full((*height.shape, 3), np.nan)
    points[pixels[:, 0], pixels[:, 1]] = vertices
    return points


def load_outdir(folder, flat: bool = False) -> Scene:
    """Load what ``photostereo reconstruct`` wrote into a folder.

    Uses ``height.npy`` for the mesh (``mesh.ply`` when there is no height map; under a
    pinhole camera, ``--K``, the back-projected points of its mesh file, whose z the height is),
    ``normals.npy`` for shading, and ``albedo.npy``, ``roughness.npy``,
    ``residual.npy``, ``uncertainty.npy``, ``error.npy`` for colourings where
    present. ``flat`` ignores the height and shows the normal map on a plane.
    """
    from photostereo.io import read_npy

    folder = Path(folder)
    normals_path, height_path = folder / "normals.npy", folder / "height.npy"
    normals = read_npy(normals_path) if normals_path.is_file() else None
    height = read_npy(height_path) if height_path.is_file() and not flat else None
    if height is None and normals is None:
        mesh_path = folder / "mesh.ply"
        if mesh_path.is_file():
            return scene_from_mesh(load_mesh(mesh_path), source=str(mesh_path))
        raise PhotostereoError(f"{folder}: holds none of height.npy, normals.npy, mesh.ply")
    maps = {name: read_npy(folder / file) for name, file in MAP_FILES.items()
            if name != "height" and (folder / file).is_file()}
    titles = {}
    report = _read_report(folder / "report.json")
    roughness_title = _roughness_title(report)
    if roughness_title:
        titles["roughness"] = roughness_title
    points = None
    if height is not None and _is_pinhole(report):
        points = _pinhole_points(folder, height)
        mean_depth = _find_key(report, "mean_depth")
        titles["height"] = (f"camera z (mean depth {mean_depth:g})" if isinstance(mean_depth, (int, float))
                            else "camera z")
    try:
        return scene_from_maps(height, normals, maps, source=str(folder), titles=titles, points=points)
    except PhotostereoError as exc:
        raise PhotostereoError(f"{folder}: {exc}") from None


def load_scene(path) -> Scene:
    """A scene from an OUTDIR, a mesh file (PLY, OBJ, STL, GLB) or a ``normals.npy``.

    A ``normals.npy`` is shown on a flat plane, with the albedo and other maps
    beside it in its folder as colourings.

    References
    ----------
    .. [1] The viewer of the README, section "Using it" (``photostereo view``).
    .. [2] Sullivan, C. B., & Kaszynski, A. (2019). PyVista: 3D plotting and mesh
           analysis through a streamlined interface for the Visualization Toolkit (VTK).
           Journal of Open Source Software, 4(37), 1450.

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo import synthetic
    >>> from photostereo.io import write_npy
    >>> from photostereo.viewer import load_scene
    >>> write_npy(folder / "normals.npy", synthetic.sphere((16, 16)).normals.astype(np.float32))
    >>> scene = load_scene(folder / "normals.npy")  # integrated here, for the shape
    >>> len(scene.mesh.vertices) > 0
    True
    >>> tmp.cleanup()
    """
    from photostereo.io import read_npy

    path = Path(path)
    if not path.exists():
        raise PhotostereoError(f"{path}: no such file or folder")
    if path.is_dir():
        return load_outdir(path)
    suffix = path.suffix.lower()
    if suffix in MESH_FORMATS:
        return scene_from_mesh(load_mesh(path), source=str(path))
    if suffix == ".npy":
        normals = read_npy(path)
        if normals.ndim != 3 or normals.shape[2] != 3:
            raise PhotostereoError(f"{path}: expected an (H, W, 3) normal map, got shape {normals.shape}")
        maps = {}
        for name, file in MAP_FILES.items():
            other = path.parent / file
            if name != "height" and other.is_file() and other != path:
                value = read_npy(other)
                if value.shape[:2] == normals.shape[:2]:
                    maps[name] = value
        return scene_from_maps(None, normals, maps, source=str(path))
    raise PhotostereoError(f"{path}: expected an output folder, a mesh ({', '.join(MESH_FORMATS)}) or normals.npy")


# ----------------------------------------------------------------------- OpenGL


def _loadable(*names: str) -> bool:
    for name in names:
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


_GL_CHECKED: dict = {}


def check_opengl(interactive: bool = False) -> str:
    """Make sure VTK can get an OpenGL context; return the render-window class.

    Without a display (or off screen) VTK is pointed at EGL. VTK itself falls
    back from a failing EGL to OSMesa and then crashes when OSMesa is absent, so
    that case is caught here and reported with the packages that fix it.

    Parameters
    ----------
    interactive : bool
        An on-screen window is wanted: needs a display (``$DISPLAY``).

    Returns
    -------
    window_class : str
        E.g. ``"vtkEGLRenderWindow"``, ``"vtkXOpenGLRenderWindow"``.

    Raises
    ------
    PhotostereoError
        Naming the missing system package, or the missing display.

    References
    ----------
    .. [1] The viewer of the README, section "Using it" (``photostereo view``, ``--screenshot``).
    .. [2] Sullivan, C. B., & Kaszynski, A. (2019). PyVista: 3D plotting and mesh analysis
           through a streamlined interface for the Visualization Toolkit (VTK). Journal of Open
           Source Software, 4(37), 1450.

    Examples
    --------
    Not run with the tests (``+SKIP``): it opens an OpenGL context, which a machine without
    EGL or a display does not have.

    >>> from photostereo.viewer import check_opengl
    >>> check_opengl()  # doctest: +SKIP
    'vtkEGLRenderWindow'
    """
    key = bool(interactive)
    if key in _GL_CHECKED:
        return _GL_CHECKED[key]
    has_display = bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if interactive and not has_display:
        raise PhotostereoError("view: no display ($DISPLAY is unset) for an interactive window; use --screenshot FILE.png")
    if not interactive and "VTK_DEFAULT_OPENGL_WINDOW" not in os.environ:
        # Off screen needs no X server; asking for EGL avoids VTK's X warning.
        os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = "vtkEGLRenderWindow"
    egl = _loadable("libEGL.so.1", "libEGL.so")
    osmesa = _loadable("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so")
    glx = _loadable("libGL.so.1", "libGL.so")
    if not (egl or osmesa or (has_display and glx)):
        raise PhotostereoError(
            f"view: no OpenGL library found (libEGL, libOSMesa); install the system packages "
            f"{GL_PACKAGES} (apt-get install -y {GL_PACKAGES})"
        )
    from vtkmodules.vtkCommonCore import vtkLogger
    from vtkmodules.vtkRenderingCore import vtkRenderWindow
    import vtkmodules.vtkRenderingOpenGL2  # noqa: F401  (registers the OpenGL window classes)

    verbosity = vtkLogger.GetCurrentVerbosityCutoff()
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    try:
        window = vtkRenderWindow()
        window_class = window.GetClassName()
    finally:
        vtkLogger.SetStderrVerbosity(verbosity)
    if window_class == "vtkOSOpenGLRenderWindow" and not osmesa:
        missing = "libgl1-mesa-dri (Mesa's EGL driver)" if egl else "libegl1"
        raise PhotostereoError(
            f"view: cannot create an OpenGL context: EGL failed (install {missing}, e.g. "
            f"apt-get install -y {GL_PACKAGES}) and OSMesa is absent (libosmesa6)"
        )
    if interactive and window_class in ("vtkEGLRenderWindow", "vtkOSOpenGLRenderWindow"):
        raise PhotostereoError(f"view: cannot open a window on display {os.environ.get('DISPLAY')!r}; use --screenshot FILE.png")
    _GL_CHECKED[key] = window_class
    return window_class


# ------------------------------------------------------------------------ viewer


def light_from_angles(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """(3,) float64 unit direction toward the light; elevation 90 is the view axis.

    References
    ----------
    .. [1] The viewer of the README, section "Using it" (``photostereo view``).
    .. [2] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.viewer import light_from_angles
    >>> (light_from_angles(0.0, 90.0).round(6) + 0.0).tolist(), (light_from_angles(90.0, 0.0).round(6) + 0.0).tolist()
    ([0.0, 0.0, 1.0], [0.0, 1.0, 0.0])
    """
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def angles_from_light(direction) -> tuple[float, float]:
    """(azimuth, elevation) in degrees of a direction (normalised here).

    References
    ----------
    .. [1] The viewer of the README, section "Using it" (``photostereo view``).
    .. [2] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> from photostereo.viewer import angles_from_light, light_from_angles
    >>> [round(a, 6) for a in angles_from_light(light_from_angles(30.0, 45.0))]
    [30.0, 45.0]
    """
    x, y, z = normalize(np.asarray(direction, dtype=np.float64))
    return float(np.degrees(np.arctan2(y, x))), float(np.degrees(np.arcsin(np.clip(z, -1.0, 1.0))))


def _check_light(direction) -> np.ndarray:
    direction = check_array("light_direction", direction, (3,), dtype_kind="fiu", finite=True).astype(np.float64)
    if np.linalg.norm(direction) < 1e-12:
        raise PhotostereoError("light_direction: has zero length")
    return normalize(direction)


class MeshViewer:
    """A pyvista plotter on a :class:`Scene`: colourings, a movable light, keys.

    Parameters
    ----------
    scene : Scene
    color : str, optional
        Initial colouring; default albedo where present, else height.
    light_direction : (3,) float
        Toward the light, camera frame; default (0, 0, 1), from the camera.
    shading : {"normals", "mesh"}, optional
        Default: the photometric normals where the scene has them.
    off_screen : bool
        Render without a window (headless).
    size : (int, int)
        Window or image size, width and height in pixels.
    show_help : bool
        Draw the key list in the window.
    screenshot_dir : str or Path
        Where the ``s`` key saves numbered screenshots.

    References
    ----------
    .. [1] The viewer of the README, section "Using it" (``photostereo view``, ``--screenshot``).
    .. [2] Sullivan, C. B., & Kaszynski, A. (2019). PyVista: 3D plotting and mesh analysis
           through a streamlined interface for the Visualization Toolkit (VTK). Journal of Open
           Source Software, 4(37), 1450.

    Examples
    --------
    Not run with the tests (``+SKIP``): it opens a window.

    >>> from photostereo.viewer import MeshViewer, load_scene
    >>> MeshViewer(load_scene("demo-out")).show()  # doctest: +SKIP
    """

    def __init__(self, scene: Scene, color: str | None = None, light_direction=(0.0, 0.0, 1.0),
                 shading: str | None = None, off_screen: bool = False, size=(1024, 768),
                 show_help: bool = True, screenshot_dir=".") -> None:
        if not scene.colorings:
            raise PhotostereoError(f"{scene.source or 'scene'}: nothing to colour the mesh by")
        width, height = (int(v) for v in size)
        if width < 16 or height < 16 or width > 8192 or height > 8192:
            raise PhotostereoError(f"size: {width}x{height} is outside 16..8192 pixels")
        check_opengl(interactive=not off_screen)
        import pyvista as pv

        self.scene = scene
        self.off_screen = off_screen
        self.screenshot_dir = Path(screenshot_dir)
        self.plotter = pv.Plotter(off_screen=off_screen, window_size=(width, height), lighting="none")
        self.plotter.set_background(BACKGROUND)
        self.polydata = self._polydata()
        self.coloring = None
        self.shading = None
        self.light = pv.Light(light_type="scene light", intensity=1.0)
        self.light.positional = False
        self.plotter.add_light(self.light)
        self.light_direction = np.array([0.0, 0.0, 1.0])
        self._light_widget = None
        self._help_actor = None
        self._status_actor = None
        self.set_shading(shading or ("normals" if scene.normals is not None else "mesh"))
        self.set_coloring(color or ("albedo" if "albedo" in scene.maps else scene.colorings[0]))
        self.set_light(light_direction)
        if show_help:
            self._help_actor = self.plotter.add_text(HELP_TEXT, position="upper_left", font_size=9,
                                                     color="white", name="help")
        self.reset_camera()
        self.keys = {
            **{str(i + 1): (lambda name=name: self.set_coloring(name)) for i, name in enumerate(COLORINGS)},
            "j": lambda: self.nudge_light(-LIGHT_STEP_DEG, 0.0),
            "l": lambda: self.nudge_light(LIGHT_STEP_DEG, 0.0),
            "i": lambda: self.nudge_light(0.0, LIGHT_STEP_DEG),
            "k": lambda: self.nudge_light(0.0, -LIGHT_STEP_DEG),
            "o": lambda: self.set_light((0.0, 0.0, 1.0)),
            "n": self.toggle_shading,
            "r": self.reset_camera,
            "s": self.save_numbered_screenshot,
            "h": self.toggle_help,
        }

    # -- geometry

    def _polydata(self):
        import pyvista as pv

        mesh = self.scene.mesh
        faces = np.hstack([np.full((len(mesh.faces), 1), 3, np.int64), mesh.faces]).ravel()
        poly = pv.PolyData(np.asarray(mesh.vertices, dtype=np.float64), faces)
        for name, values in self.scene.maps.items():
            poly.point_data[name] = values
        return poly

    def _geometry_normals(self) -> np.ndarray:
        return np.asarray(self.scene.mesh.vertex_normals, dtype=np.float64)

    def set_shading(self, mode: str) -> None:
        """Shade with the photometric ``"normals"`` or the ``"mesh"`` geometry."""
        if mode not in SHADINGS:
            raise PhotostereoError(f"shading: {mode!r} is not one of {', '.join(SHADINGS)}")
        if mode == "normals" and self.scene.normals is None:
            raise PhotostereoError(f"shading: {self.scene.source or 'this scene'} has no normal map")
        normals = self._geometry_normals()
        if mode == "normals":
            photometric = self.scene.normals
            known = np.all(np.isfinite(photometric), axis=1)
            normals = np.where(known[:, None], photometric, normals)
        self.polydata.point_data.active_normals = normals.astype(np.float32)
        self.shading = mode
        self._update_status()

    def toggle_shading(self) -> None:
        if self.scene.normals is not None:
            self.set_shading("mesh" if self.shading == "normals" else "normals")

    # -- colour

    def set_coloring(self, name: str) -> None:
        """Colour the mesh by one of :attr:`Scene.colorings`."""
        if name not in COLORINGS:
            raise PhotostereoError(f"color: {name!r} is not one of {', '.join(COLORINGS)}")
        if name not in self.scene.maps:
            hint = " (angular error needs ground truth)" if name == "error" else ""
            raise PhotostereoError(
                f"color: {self.scene.source or 'this scene'} has no {name} map{hint}; "
                f"available: {', '.join(self.scene.colorings)}"
            )
        for title in list(self.plotter.scalar_bars.keys()):
            self.plotter.remove_scalar_bar(title)
        kwargs = dict(name="surface", ambient=AMBIENT, diffuse=1.0 - AMBIENT, specular=0.0,
                      interpolation="phong", smooth_shading=False, show_scalar_bar=False,
                      nan_color=(0.35, 0.35, 0.35), reset_camera=False)
        if name == "albedo":
            self.plotter.add_mesh(self.polydata, scalars=name, rgb=True, **kwargs)
        else:
            values = self.scene.maps[name]
            finite = values[np.isfinite(values)]
            low, high = (np.percentile(finite, [1.0, 99.0]) if len(finite) else (0.0, 1.0))
            if name in ("error", "uncertainty", "residual"):
                low = 0.0
            if high <= low:
                high = low + 1e-6
            self.plotter.add_mesh(self.polydata, scalars=name, cmap=COLORMAPS[name], clim=(low, high), **kwargs)
            self.plotter.add_scalar_bar(title=self.scene.title(name), n_labels=5, fmt="%.3g",
                                        vertical=False, position_x=0.55, position_y=0.06,
                                        height=0.07, width=0.42, color="white",
                                        title_font_size=14, label_font_size=12)
        self.coloring = name
        self._update_status()

    # -- light

    def set_light(self, direction) -> None:
        """Point the light along ``direction`` (toward the light, camera frame)."""
        self.light_direction = _check_light(direction)
        center = np.asarray(self.polydata.center)
        reach = max(self.polydata.length, 1.0)
        self.light.focal_point = tuple(center)
        self.light.position = tuple(center + self.light_direction * reach)
        if self._light_widget is not None:
            self._light_widget.SetCenter(*(center + self.light_direction * 0.6 * reach))
        self._update_status()

    def nudge_light(self, d_azimuth_deg: float, d_elevation_deg: float) -> None:
        """Turn the light by the given degrees; the elevation stays in [0, 90]."""
        azimuth, elevation = angles_from_light(self.light_direction)
        elevation = float(np.clip(elevation + d_elevation_deg, 0.0, 90.0))
        if elevation >= 90.0 - 1e-9 and d_azimuth_deg:
            elevation = 90.0 - LIGHT_STEP_DEG  # from the zenith an azimuth turn would do nothing
        self.set_light(light_from_angles(azimuth + d_azimuth_deg, elevation))

    def _on_light_widget(self, position) -> None:
        offset = np.asarray(position, dtype=np.float64) - np.asarray(self.polydata.center)
        if np.linalg.norm(offset) > 1e-9:
            self.light_direction = normalize(offset)
            self.light.position = tuple(np.asarray(self.polydata.center) + self.light_direction * self.polydata.length)
            self._update_status()

    # -- camera, text, files

    def reset_camera(self) -> None:
        """Look down -z at the whole mesh, y up, orthographic."""
        center = np.asarray(self.polydata.center)
        distance = 3.0 * max(self.polydata.length, 1.0)
        camera = self.plotter.camera
        camera.focal_point = tuple(center)
        camera.position = tuple(center + np.array([0.0, 0.0, distance]))
        camera.up = (0.0, 1.0, 0.0)
        self.plotter.enable_parallel_projection()
        self.plotter.reset_camera()
        # Fit the x-y extent (reset_camera fits the bounding sphere, which leaves margins).
        xmin, xmax, ymin, ymax = self.polydata.bounds[:4]
        width, height = self.plotter.window_size
        camera.parallel_scale = 0.6 * max(ymax - ymin, (xmax - xmin) * height / width, 1.0)

    def set_view(self, azimuth_deg: float = 0.0, elevation_deg: float = 90.0) -> None:
        """Look at the whole mesh from a direction, orthographic.

        Parameters
        ----------
        azimuth_deg : float
            Around the view axis, from +x toward +y (the convention of
            :func:`light_from_angles`); the camera sits on that side of the mesh.
        elevation_deg : float
            In [0, 90]: 90 looks straight down -z (:meth:`reset_camera`), 0 along
            the image plane.
        """
        azimuth, elevation = float(azimuth_deg), float(elevation_deg)
        if not np.isfinite(azimuth):
            raise PhotostereoError(f"azimuth: must be a finite number of degrees, got {azimuth_deg}")
        if not (np.isfinite(elevation) and 0.0 <= elevation <= 90.0):
            raise PhotostereoError(f"elevation: must be in 0..90 degrees, got {elevation_deg}")
        self.reset_camera()
        if elevation == 90.0:
            return
        center = np.asarray(self.polydata.center)
        camera = self.plotter.camera
        camera.position = tuple(center + light_from_angles(azimuth, elevation) * 3.0 * max(self.polydata.length, 1.0))
        camera.up = (0.0, 0.0, 1.0)  # the camera frame's z, toward the photographing camera, stays up
        self.plotter.reset_camera()

    def toggle_help(self) -> None:
        if self._help_actor is not None:
            self._help_actor.SetVisibility(not self._help_actor.GetVisibility())

    def _update_status(self) -> None:
        if self.coloring is None or self.shading is None:
            return
        azimuth, elevation = angles_from_light(self.light_direction)
        shading = "photometric normals" if self.shading == "normals" else "mesh normals"
        text = (f"{self.scene.title(self.coloring)} | shading: {shading} | "
                f"light az {azimuth:.0f} el {elevation:.0f} deg")
        self._status_actor = self.plotter.add_text(text, position="lower_left", font_size=9,
                                                   color="white", name="status")

    def press(self, key: str) -> bool:
        """Run the action bound to ``key``; False when the key is not bound.

        A colouring the scene does not have is ignored (the window stays open).
        """
        action = self.keys.get(key)
        if action is None:
            return False
        try:
            action()
        except PhotostereoError as exc:
            self.plotter.add_text(str(exc).split(";")[0], position="upper_right", font_size=9,
                                  color="white", name="saved")
            self.plotter.render()
            return False
        self.plotter.render()
        return True

    def image(self) -> np.ndarray:
        """Render and return the frame, (H, W, 3) uint8 RGB."""
        self.plotter.render()  # pyvista's screenshot re-renders only the first frame
        return np.asarray(self.plotter.screenshot(None, return_img=True))[:, :, :3].copy()

    def screenshot(self, path, overwrite: bool = True) -> np.ndarray:
        """Render, write a PNG atomically, and return the frame (H, W, 3) uint8.

        With ``overwrite`` False, nothing of that name is replaced, whatever appeared there
        while the frame rendered (a file, a link, even a broken one): the finished PNG is
        linked to its name, which fails where the name is taken, and the error says so.
        """
        import tempfile

        from photostereo.io import write_image

        path = Path(path)
        if path.suffix.lower() != ".png":
            raise PhotostereoError(f"{path}: screenshots are written as PNG (.png)")
        frame = self.image()
        try:
            if overwrite:
                write_image(path, frame)
                return frame
            with tempfile.TemporaryDirectory(dir=path.parent, prefix=f".{path.name}.") as folder:
                finished = Path(folder) / path.name
                write_image(finished, frame)
                try:
                    os.link(finished, path)
                except FileExistsError:
                    raise PhotostereoError(f"{path}: the file exists; give --force (overwrite=True) to overwrite "
                                           "it") from None
        except OSError as exc:
            raise PhotostereoError(f"{path}: cannot write screenshot ({exc.strerror})") from None
        return frame

    def save_numbered_screenshot(self) -> Path:
        """Write ``photostereo_view_NNN.png`` (the next free number) in :attr:`screenshot_dir`.

        The name is claimed by creating it exclusively before the frame is written, so nothing
        already there is replaced: not a file, a link (even a broken one), or the screenshot
        another viewer took a moment before.

        Returns
        -------
        Path
            The file written.

        Raises
        ------
        PhotostereoError
            When the folder or the file cannot be written; no file is then left behind.
        """
        number = 1
        try:
            self.screenshot_dir.mkdir(parents=True, exist_ok=True)
            while True:
                path = self.screenshot_dir / f"photostereo_view_{number:03d}.png"
                try:
                    path.open("xb").close()
                    break
                except FileExistsError:
                    number += 1
        except OSError as exc:
            raise PhotostereoError(f"{self.screenshot_dir}: cannot write a screenshot ({exc.strerror})") from None
        try:
            self.screenshot(path)
        except BaseException:
            path.unlink()  # the empty claim: no screenshot left under its name
            raise
        self.plotter.add_text(f"saved {path}", position="upper_right", font_size=9, color="white", name="saved")
        return path

    def show(self) -> None:
        """Open the interactive window (blocks until it is closed)."""
        if self.off_screen:
            raise PhotostereoError("view: this viewer renders off screen; use screenshot()")
        for key in self.keys:
            self.plotter.add_key_event(key, lambda key=key: self.press(key))
        self._silence_vtk_keys()
        reach = max(self.polydata.length, 1.0)
        center = np.asarray(self.polydata.center)
        self._light_widget = self.plotter.add_sphere_widget(
            self._on_light_widget, center=center + self.light_direction * 0.6 * reach,
            radius=0.03 * reach, color="yellow", test_callback=False,
        )
        title = f"photostereo view: {self.scene.source}" if self.scene.source else "photostereo view"
        self.plotter.show(title=title)

    def _silence_vtk_keys(self) -> None:
        """Stop VTK's built-in character actions ('3' stereo, 's' surface, 'r' reset...) on our keys."""
        from vtkmodules.vtkCommonCore import vtkCommand

        interactor = self.plotter.iren.interactor
        ours = set(self.keys)

        def swallow(caller, _event):
            if caller.GetKeySym() in ours:
                command.SetAbortFlag(1)

        tag = interactor.AddObserver(vtkCommand.CharEvent, swallow, 10.0)
        command = interactor.GetCommand(tag)

    def close(self) -> None:
        self.plotter.close()


def render_screenshot(source, path=None, size=(800, 600), color: str | None = None,
                      light_direction=(0.0, 0.0, 1.0), shading: str | None = None,
                      show_help: bool = False, view=(0.0, 90.0), overwrite: bool = True) -> np.ndarray:
    """Render a scene off screen (headless) and optionally write it as a PNG.

    Parameters
    ----------
    source : Scene, trimesh.Trimesh, str or Path
        A scene, a mesh, or a path for :func:`load_scene`.
    path : str or Path, optional
        The PNG to write (atomically).
    size : (int, int)
        Width and height in pixels.
    color : str, optional
        One of :data:`COLORINGS`; default albedo where present.
    light_direction : (3,) float
        Toward the light, camera frame.
    shading : {"normals", "mesh"}, optional
    show_help : bool
        Draw the key list (off by default in screenshots).
    view : (float, float) or str
        Camera direction, (azimuth, elevation) in degrees (:meth:`MeshViewer.set_view`),
        or a name of :data:`VIEWS`; default straight down the view axis.
    overwrite : bool
        Replace a file already at ``path``; False refuses, whatever appears there while the
        frame renders (:meth:`MeshViewer.screenshot`).

    Returns
    -------
    image : (H, W, 3) uint8
        RGB, H = size[1], W = size[0].

    References
    ----------
    .. [1] The viewer of the README, section "Using it" (``photostereo view``, ``--screenshot``).
    .. [2] Sullivan, C. B., & Kaszynski, A. (2019). PyVista: 3D plotting and mesh analysis
           through a streamlined interface for the Visualization Toolkit (VTK). Journal of Open
           Source Software, 4(37), 1450.

    Examples
    --------
    Not run with the tests (``+SKIP``): it needs an OpenGL context (EGL) and writes a PNG.

    >>> from photostereo.viewer import render_screenshot
    >>> image = render_screenshot("demo-out", "view.png", size=(400, 300), view="oblique")  # doctest: +SKIP
    >>> image.shape  # doctest: +SKIP
    (300, 400, 3)
    """
    import trimesh

    if isinstance(source, Scene):
        scene = source
    elif isinstance(source, trimesh.Trimesh):
        scene = scene_from_mesh(source)
    else:
        scene = load_scene(source)
    if isinstance(view, str):
        if view not in VIEWS:
            raise PhotostereoError(f"view: {view!r} is not one of {', '.join(VIEWS)}")
        view = VIEWS[view]
    viewer = MeshViewer(scene, color=color, light_direction=light_direction, shading=shading,
                        off_screen=True, size=size, show_help=show_help)
    try:
        viewer.set_view(*view)
        return viewer.screenshot(path, overwrite) if path is not None else viewer.image()
    finally:
        viewer.close()
