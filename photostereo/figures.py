"""Figures for comparing reconstructions: matplotlib (Agg, no display), PNG files.

Every function takes result arrays, draws one figure made to be read (titles,
units, colour bars; maps that are compared share one colour scale) and writes
it atomically as a PNG. They return the colour range used, so that callers and
tests can see that compared maps share it.

No pyplot: figures are built on :class:`matplotlib.figure.Figure` with the Agg
canvas, so nothing depends on a display or on pyplot's global state.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from photostereo.comparison import held_out_rms
from photostereo.conventions import check_array
from photostereo.errors import PhotostereoError
from photostereo.labels import least_overlapping

# Public: what other modules, the CLI, the tests and users import (README, "Python API").
__all__ = [
    "LABEL_OFFSETS", "shared_range", "normals_to_display", "plot_normal_maps", "plot_maps",
    "plot_error_maps", "plot_relighting", "plot_speed_accuracy"
]


PANEL_INCHES = 3.2
MAX_COLUMNS = 4
DPI = 110
MISSING_COLOR = "#d9d9d9"
"""Pixels outside the mask or without an estimate."""


def _figure(panels: int, extra_height: float = 0.0, rows_per_panel: int = 1):
    from matplotlib.figure import Figure

    cols = min(panels, MAX_COLUMNS)
    rows = math.ceil(panels / cols) * rows_per_panel
    fig = Figure(figsize=(PANEL_INCHES * cols + 1.2, PANEL_INCHES * rows + 0.6 + extra_height),
                 dpi=DPI, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    return fig, axes, cols


def _save(fig, path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from photostereo.io import atomic_path

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise PhotostereoError(f"{path}: figures are written as PNG (.png)")
    FigureCanvasAgg(fig)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=DPI)
    except OSError as exc:
        raise PhotostereoError(f"{path}: cannot write figure ({exc.strerror})") from None
    return path


def _check_maps(name: str, maps: dict, trailing: tuple = ()) -> dict:
    if not maps:
        raise PhotostereoError(f"{name}: nothing to draw")
    dims: dict = {}
    return {label: check_array(f"{name}[{label!r}]", value, ("H", "W", *trailing), dtype_kind="fiub", dims=dims)
            for label, value in maps.items()}


def _cmap(name: str):
    import matplotlib

    return matplotlib.colormaps[name].with_extremes(bad=MISSING_COLOR)


def shared_range(maps, low_percentile: float | None = None, high_percentile: float = 99.0,
                 floor: float | None = None) -> tuple[float, float]:
    """One colour range for several maps: percentiles of all their finite values pooled.

    Parameters
    ----------
    maps : iterable of ndarray
    low_percentile : float, optional
        Default: the minimum (or ``floor``).
    high_percentile : float
    floor : float, optional
        Fixed lower end (e.g. 0 for errors and residuals).

    Returns
    -------
    (low, high) : floats with high > low.

    References
    ----------
    .. [1] The figures of ``photostereo compare``, README section "Using it".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.figures import shared_range
    >>> shared_range([np.arange(100.0), np.array([np.nan, 50.0])], low_percentile=1.0)
    (1.0, 98.0)
    """
    values = np.concatenate([np.asarray(m, dtype=np.float64).ravel() for m in maps])
    values = values[np.isfinite(values)]
    if values.size == 0:
        return (0.0 if floor is None else floor), 1.0
    high = float(np.percentile(values, high_percentile))
    if floor is not None:
        low = float(floor)
    elif low_percentile is None:
        low = float(values.min())
    else:
        low = float(np.percentile(values, low_percentile))
    if not high > low:
        # A constant map (a roughness of 0, say): a scale around it that reads as such.
        high = low + max(abs(low) * 0.1, 0.1)
    return low, high


def normals_to_display(normals: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals to an (H, W, 4) float RGBA image, n * 0.5 + 0.5; NaN transparent.

    References
    ----------
    .. [1] The camera frame of the README, section "Notation and conventions".

    Examples
    --------
    >>> import numpy as np
    >>> from photostereo.figures import normals_to_display
    >>> normals_to_display(np.array([[[0.0, 0.0, 1.0], [np.nan] * 3]])).tolist()
    [[[0.5, 0.5, 1.0, 1.0], [0.5, 0.5, 0.5, 0.0]]]
    """
    normals = np.asarray(normals, dtype=np.float64)
    known = np.all(np.isfinite(normals), axis=2)
    rgb = np.clip(np.nan_to_num(normals) * 0.5 + 0.5, 0.0, 1.0)
    return np.concatenate([rgb, known[:, :, None].astype(np.float64)], axis=2)


def plot_normal_maps(normal_maps: dict, path, ground_truth: np.ndarray | None = None,
                     title: str = "Normal maps") -> Path:
    """The normal maps side by side (ground truth first when given).

    Parameters
    ----------
    normal_maps : dict of str to (H, W, 3) float
        Model name to unit normals, NaN where unknown.
    path : str or Path
        The PNG to write.
    ground_truth : (H, W, 3) float, optional
    title : str

    Returns
    -------
    path : Path

    References
    ----------
    .. [1] Hunter, J. D. (2007). Matplotlib: A 2D graphics environment. Computing in
           Science & Engineering, 9(3), 90-95.
    .. [2] The figures of ``photostereo compare``, README section "Using it".

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo import synthetic
    >>> from photostereo.figures import plot_normal_maps
    >>> normals = synthetic.sphere((16, 16)).normals
    >>> plot_normal_maps({"truth": normals}, folder / "normals.png").name, (folder / "normals.png").stat().st_size > 0
    ('normals.png', True)
    >>> tmp.cleanup()
    """
    maps = dict(normal_maps)
    if ground_truth is not None:
        maps = {"ground truth": ground_truth, **maps}
    maps = _check_maps("normal_maps", maps, (3,))
    fig, axes, cols = _figure(len(maps))
    for i, (label, normals) in enumerate(maps.items()):
        ax = axes.ravel()[i]
        ax.set_facecolor(MISSING_COLOR)
        ax.imshow(normals_to_display(normals), interpolation="nearest")
        ax.set_axis_on()
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(label)
    fig.suptitle(f"{title}\nRGB = (n_x, n_y, n_z) * 0.5 + 0.5, camera frame (x right, y up, z to the camera)",
                 fontsize=10)
    return _save(fig, path)


def plot_maps(maps: dict, path, label: str, title: str, cmap: str = "viridis",
              floor: float | None = None, value_range: tuple[float, float] | None = None,
              subtitles: dict | None = None) -> tuple[float, float]:
    """Scalar maps side by side on one shared colour scale, with one colour bar.

    Parameters
    ----------
    maps : dict of str to (H, W) float
        NaN where unknown (drawn grey).
    path : str or Path
    label : str
        The colour bar's label, with units, e.g. ``"angular error (deg)"``.
    title : str
    cmap : str
    floor : float, optional
        Fixed lower end of the scale.
    value_range : (float, float), optional
        The scale; default :func:`shared_range` of the maps (99th percentile on top).
    subtitles : dict of str to str, optional
        A second title line per panel (e.g. the mean error).

    Returns
    -------
    (low, high) : the shared colour range.

    References
    ----------
    .. [1] Hunter, J. D. (2007). Matplotlib: A 2D graphics environment. Computing in
           Science & Engineering, 9(3), 90-95.
    .. [2] The figures of ``photostereo compare``, README section "Using it".

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.figures import plot_maps
    >>> maps = {"a": np.full((4, 4), 1.0), "b": np.linspace(0.0, 2.0, 16).reshape(4, 4)}
    >>> low, high = plot_maps(maps, folder / "maps.png", "value", "Two maps", value_range=(0.0, 2.0))
    >>> low, high, (folder / "maps.png").exists()
    (0.0, 2.0, True)
    >>> tmp.cleanup()
    """
    maps = _check_maps("maps", maps)
    low, high = value_range or shared_range(maps.values(), floor=floor)
    fig, axes, cols = _figure(len(maps))
    image = None
    for i, (name, values) in enumerate(maps.items()):
        ax = axes.ravel()[i]
        ax.set_axis_on()
        ax.set_xticks([])
        ax.set_yticks([])
        image = ax.imshow(np.asarray(values, dtype=np.float64), cmap=_cmap(cmap), vmin=low, vmax=high,
                          interpolation="nearest")
        extra = (subtitles or {}).get(name)
        ax.set_title(f"{name}\n{extra}" if extra else name, fontsize=10)
    bar = fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.85, extend="max")
    bar.set_label(label)
    fig.suptitle(title)
    _save(fig, path)
    return low, high


def plot_error_maps(error_maps: dict, path, max_deg: float | None = None, stats: dict | None = None) -> tuple[float, float]:
    """Angular-error maps on one shared scale, 0 to ``max_deg`` degrees.

    Parameters
    ----------
    error_maps : dict of str to (H, W) float
        Degrees, NaN outside the mask.
    path : str or Path
    max_deg : float, optional
        Top of the scale; default the 99th percentile of all maps pooled.
    stats : dict of str to dict, optional
        Per model ``{"mean": ..., "median": ...}`` for the panel titles.

    Returns
    -------
    (0, max_deg) : the shared range.

    References
    ----------
    .. [1] Hunter, J. D. (2007). Matplotlib: A 2D graphics environment. Computing in
           Science & Engineering, 9(3), 90-95.
    .. [2] The figures of ``photostereo compare``, README section "Using it".

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.figures import plot_error_maps
    >>> plot_error_maps({"lambertian": np.full((4, 4), 5.0)}, folder / "error.png", max_deg=30.0)
    (0.0, 30.0)
    >>> tmp.cleanup()
    """
    subtitles = None
    if stats:
        subtitles = {name: f"mean {s['mean']:.2f} deg, median {s['median']:.2f} deg"
                     for name, s in stats.items() if s and "mean" in s}
    value_range = None if max_deg is None else (0.0, float(max_deg))
    return plot_maps(error_maps, path, "angular error (deg)", "Angular error against ground truth",
                     cmap="inferno", floor=0.0, value_range=value_range, subtitles=subtitles)


def plot_relighting(real: np.ndarray, renders: dict, path, light_direction, mask: np.ndarray | None = None,
                    light_label: str = "") -> tuple[float, float]:
    """A held-out light: the real image beside each model's re-rendering, and their differences.

    Top row: the real image and the renderings on one grey scale. Bottom row:
    rendering minus real image on one diverging scale (shared across models).

    Parameters
    ----------
    real : (H, W) float
        The observed (grey, linear) image under the held-out light.
    renders : dict of str to (H, W) float
        Each model's prediction of it, from a fit that did not see this light;
        NaN off the scored pixels. Each panel's RMS is
        :func:`photostereo.comparison.held_out_rms`, the figure of ``comparison.md``.
    path : str or Path
    light_direction : (3,) float
    mask : (H, W) bool, optional
        Pixels to draw; others grey.
    light_label : str
        E.g. ``"light 17 of 96"``.

    Returns
    -------
    (-d, d) : the shared range of the differences.

    References
    ----------
    .. [1] Hunter, J. D. (2007). Matplotlib: A 2D graphics environment. Computing in
           Science & Engineering, 9(3), 90-95.
    .. [2] The figures of ``photostereo compare``, README section "Using it".

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.figures import plot_relighting
    >>> real = np.full((4, 4), 0.5)
    >>> low, high = plot_relighting(real, {"lambertian": real + 0.1}, folder / "held_out.png", [0.0, 0.0, 1.0])
    >>> round(low, 3), round(high, 3)
    (-0.1, 0.1)
    >>> tmp.cleanup()
    """
    dims: dict = {}
    real = check_array("real", real, ("H", "W"), dtype_kind="fiu", dims=dims).astype(np.float64)
    renders = {k: np.asarray(v, dtype=np.float64) for k, v in _check_maps("renders", renders).items()}
    for name, value in renders.items():
        check_array(f"renders[{name!r}]", value, ("H", "W"), dims=dims)
    if mask is not None:
        mask = check_array("mask", mask, ("H", "W"), dtype_kind="b", dims=dims)
        real = np.where(mask, real, np.nan)
        renders = {k: np.where(mask, v, np.nan) for k, v in renders.items()}
    light = np.asarray(light_direction, dtype=np.float64).ravel()
    top = shared_range([real, *renders.values()], floor=0.0, high_percentile=99.5)
    diffs = {k: v - real for k, v in renders.items()}
    d = shared_range([np.abs(x) for x in diffs.values()], floor=0.0, high_percentile=99.0)[1]

    from matplotlib.figure import Figure

    cols = 1 + len(renders)
    fig = Figure(figsize=(PANEL_INCHES * cols + 1.2, 2 * PANEL_INCHES + 1.0), dpi=DPI, layout="constrained")
    axes = fig.subplots(2, cols, squeeze=False)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    grey = _cmap("gray")
    image = axes[0, 0].imshow(real, cmap=grey, vmin=top[0], vmax=top[1], interpolation="nearest")
    axes[0, 0].set_title("real image")
    axes[1, 0].set_axis_off()
    diff_image = None
    for i, (name, value) in enumerate(renders.items(), start=1):
        axes[0, i].imshow(value, cmap=grey, vmin=top[0], vmax=top[1], interpolation="nearest")
        axes[0, i].set_title(f"{name}: re-rendered")
        rms = held_out_rms(real, value)
        diff_image = axes[1, i].imshow(diffs[name], cmap=_cmap("RdBu_r"), vmin=-d, vmax=d, interpolation="nearest")
        axes[1, i].set_title(f"{name} - real (RMS {rms:.4f})", fontsize=10)
    fig.colorbar(image, ax=axes[0, :].tolist(), shrink=0.85, label="radiance (fraction of full scale)")
    fig.colorbar(diff_image, ax=axes[1, :].tolist(), shrink=0.85, label="prediction - real")
    where = f"{light_label}, " if light_label else ""
    fig.suptitle(f"Held-out light ({where}direction {light[0]:+.3f} {light[1]:+.3f} {light[2]:+.3f}): "
                 "each model fitted without it")
    _save(fig, path)
    return -d, d


LABEL_OFFSETS = ((4, 4), (4, -11), (-6, 4), (-6, -11), (6, -3), (-8, -3), (0, 10), (0, -18))
"""Where a point's label may go, in points from it (negative x: right-aligned to the left)."""


def _plain_log_ticks(axis) -> None:
    """Ticks at 1, 2, 5 per decade labelled as plain numbers (no crowded 3x10^-1 labels)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
    axis.set_minor_formatter(NullFormatter())


def _annotate_apart(ax, labels: list, fontsize: float) -> None:
    """Put each ``(text, x, y)`` label at the first of :data:`LABEL_OFFSETS` where its box
    overlaps neither an earlier label nor a marked point (else where it overlaps least)."""
    ax.autoscale_view()
    scale = ax.figure.dpi / 72.0  # display pixels per point
    anchors = ax.transData.transform([(x, y) for _, x, y in labels]) if labels else np.empty((0, 2))
    marker = 4.0 * scale
    taken = [(px - marker, py - marker, px + marker, py + marker) for px, py in anchors]
    for (text, x, y), (px, py) in zip(labels, anchors):
        width, height = 0.6 * fontsize * len(text) * scale, fontsize * scale
        boxes = []
        for dx, dy in LABEL_OFFSETS:
            left = px + dx * scale if dx >= 0 else px + dx * scale - width
            boxes.append((left, py + dy * scale, left + width, py + dy * scale + height))
        pick = least_overlapping(boxes, taken)
        dx, dy = LABEL_OFFSETS[pick]
        taken.append(boxes[pick])
        ax.annotate(text, (x, y), textcoords="offset points", xytext=(dx, dy), fontsize=fontsize,
                    ha="left" if dx >= 0 else "right", va="bottom")


def plot_speed_accuracy(points: list, path, metric_label: str, title: str = "Speed against accuracy") -> Path:
    """Accuracy against wall time: a point per model and iteration budget.

    Parameters
    ----------
    points : list of dict
        Each with ``model`` (str), ``seconds`` (float > 0), ``value`` (float,
        lower is better) and optionally ``label`` (text beside the point) or
        ``max_iter`` (int, labelled "N it"). Points of one model are joined in
        order of time.
    path : str or Path
    metric_label : str
        The y axis, with units, e.g. ``"mean angular error (deg)"``.
    title : str

    Returns
    -------
    path : Path

    References
    ----------
    .. [1] Hunter, J. D. (2007). Matplotlib: A 2D graphics environment. Computing in
           Science & Engineering, 9(3), 90-95.
    .. [2] The figures of ``photostereo compare``, README section "Using it".

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> import numpy as np
    >>> tmp = tempfile.TemporaryDirectory()
    >>> folder = Path(tmp.name)
    >>> from photostereo.figures import plot_speed_accuracy
    >>> points = [{"model": "lambertian", "max_iter": None, "seconds": 0.1, "value": 5.0},
    ...           {"model": "oren-nayar", "max_iter": None, "seconds": 1.0, "value": 2.0}]
    >>> plot_speed_accuracy(points, folder / "speed.png", "mean angular error (deg)").name
    'speed.png'
    >>> tmp.cleanup()
    """
    if not points:
        raise PhotostereoError("points: nothing to draw")
    for i, point in enumerate(points):
        for key in ("model", "seconds", "value"):
            if key not in point:
                raise PhotostereoError(f"points[{i}]: missing {key!r}")
        if not (np.isfinite(point["seconds"]) and point["seconds"] > 0):
            raise PhotostereoError(f"points[{i}]: seconds must be positive, got {point['seconds']}")

    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 4.8), dpi=DPI, layout="constrained")
    ax = fig.subplots()
    models = list(dict.fromkeys(p["model"] for p in points))
    labels = []
    for model in models:
        mine = sorted((p for p in points if p["model"] == model), key=lambda p: p["seconds"])
        x = [p["seconds"] for p in mine]
        y = [p["value"] for p in mine]
        ax.plot(x, y, marker="o", linestyle="-" if len(mine) > 1 else "none", label=model)
        for p in mine:
            label = p.get("label") or (f"{p['max_iter']} it" if p.get("max_iter") is not None else None)
            if label:
                labels.append((label, p["seconds"], p["value"]))
    ax.set_xscale("log")
    _plain_log_ticks(ax.xaxis)
    values = np.array([p["value"] for p in points], dtype=np.float64)
    positive = values[np.isfinite(values) & (values > 0)]
    if positive.size == values.size and positive.max() > 20 * positive.min():
        ax.set_yscale("log")  # errors spanning decades: Lambert's several degrees against a tenth
        _plain_log_ticks(ax.yaxis)
    _annotate_apart(ax, labels, fontsize=8)
    ax.set_xlabel("wall time of normal estimation (s, log scale)")
    ax.set_ylabel(metric_label)
    ax.set_title(f"{title}\nlower left is better; labels give the iteration budget")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return _save(fig, path)
