"""PNG charts drawn from the benchmark JSON (matplotlib, headless).

Each function takes one section's results dict and a folder, writes its PNG
files there and returns their names.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from benchmarks.common import BREAK_FAILURE, BREAK_MEAN_DEG  # noqa: E402

MODEL_COLOURS = {
    "lambertian": "#7f7f7f", "lambertian-robust": "#000000", "oren-nayar": "#d62728",
    "oren-nayar-full": "#1f77b4", "fujii": "#2ca02c", "eon": "#9467bd", "auto": "#ff7f0e",
}
MIN_ERROR_DEG = 1e-3
"""Errors are drawn on a log scale; smaller ones are drawn at this floor."""


def _style(record: dict) -> dict:
    """Colour by model; marker and line by roughness mode and iteration budget."""
    colour = MODEL_COLOURS.get(record["model"], "#8c564b")
    if record.get("max_iter") is not None:
        return {"color": colour, "marker": "v", "linestyle": ":", "alpha": 0.75}
    if record.get("roughness_mode") == "pixel" and record["model"] not in ("lambertian", "lambertian-robust", "auto"):
        return {"color": colour, "marker": "s", "linestyle": "--"}
    return {"color": colour, "marker": "o", "linestyle": "-"}


def _grid(count: int) -> tuple[plt.Figure, list]:
    cols = min(count, 3 if count <= 6 else 4)
    rows = math.ceil(count / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.8 * rows), squeeze=False)
    flat = [a for row in axes for a in row]
    for ax in flat[count:]:
        ax.set_visible(False)
    return fig, flat[:count]


def _pareto_panel(ax, title: str, records: list[dict]) -> None:
    ok = [r for r in records if r["status"] == "ok" and r.get("mean_deg") is not None and r.get("time_s")]
    for r in ok:
        style = _style(r)
        ax.scatter(r["time_s"], max(r["mean_deg"], MIN_ERROR_DEG), color=style["color"], marker=style["marker"],
                   s=46 if r.get("pareto") else 22, edgecolors="k" if r.get("pareto") else "none", zorder=3,
                   alpha=style.get("alpha", 1.0))
    for r in ok:
        if r.get("pareto"):
            ax.annotate(r["method"], (r["time_s"], max(r["mean_deg"], MIN_ERROR_DEG)), fontsize=6,
                        xytext=(4, 3), textcoords="offset points", alpha=0.8)
    front = sorted((r["time_s"], max(r["mean_deg"], MIN_ERROR_DEG)) for r in ok if r.get("pareto"))
    if front:
        xs, ys = zip(*front)
        ax.step(xs, ys, where="post", color="k", linewidth=0.9, zorder=2, label="Pareto front")
    ax.set_xscale("log")
    errors = [max(r["mean_deg"], MIN_ERROR_DEG) for r in ok]
    if errors and max(errors) / min(errors) > 20:  # log only where the errors span decades
        ax.set_yscale("log")
    _plain_ticks(ax)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("wall time, s")
    ax.set_ylabel("mean angular error, deg")
    ax.grid(True, which="both", alpha=0.25)


def _plain_ticks(ax) -> None:
    """Plain numbers on the major ticks, none on the minor ones (log axes read badly otherwise)."""
    from matplotlib.ticker import FuncFormatter, NullFormatter

    plain = FuncFormatter(lambda v, _: f"{v:g}")
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_formatter(plain)
        axis.set_minor_formatter(NullFormatter())


def _legend_handles(records: list[dict]):
    from matplotlib.lines import Line2D

    seen, handles = set(), []
    for r in records:
        key = (r["model"], r.get("roughness_mode"), r.get("max_iter") is not None)
        label = r["model"] if not (r.get("max_iter") is not None) else f"{r['model']} scene, budgets"
        if r["model"] not in ("lambertian", "lambertian-robust", "auto") and r.get("max_iter") is None:
            label = f"{r['model']} {r['roughness_mode']}"
        if key in seen:
            continue
        seen.add(key)
        s = _style(r)
        handles.append(Line2D([], [], color=s["color"], marker=s["marker"], linestyle="none", label=label))
    handles.append(Line2D([], [], color="k", linewidth=0.9, label="Pareto front (ringed)"))
    return handles


def speed_accuracy_chart(panels: list[tuple[str, list[dict]]], path: Path, title: str) -> str:
    """Error against time, one panel per scene, the Pareto front marked."""
    fig, axes = _grid(len(panels))
    for ax, (name, records) in zip(axes, panels):
        _pareto_panel(ax, name, records)
    all_records = [r for _, recs in panels for r in recs]
    fig.legend(handles=_legend_handles(all_records), loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8,
               frameon=False)
    fig.suptitle(title, fontsize=12)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path.name


def stability_chart(sweep: dict, path: Path) -> str:
    """Mean error over valid pixels and failure rate against one factor, a line per method."""
    scale = sweep.get("display_scale", 1.0)
    xs = [p["value"] * scale for p in sweep["points"]]
    labels = [r["method"] for r in sweep["points"][0]["records"]]
    fig, (ax_e, ax_f) = plt.subplots(1, 2, figsize=(11, 4.2))
    for i, label in enumerate(labels):
        recs = [p["records"][i] for p in sweep["points"]]
        style = _style(recs[0])
        err = [max(r["mean_valid_deg"], MIN_ERROR_DEG) if r.get("mean_valid_deg") is not None else float("nan")
               for r in recs]
        fail = [r.get("failure", 1.0) if r["status"] == "ok" else 1.0 for r in recs]
        ax_e.plot(xs, err, label=label, **style)
        ax_f.plot(xs, fail, label=label, **style)
        for x, r in zip(xs, recs):
            if r["status"] != "ok":
                ax_f.scatter([x], [1.0], marker="x", color=style["color"], s=60, zorder=4)
    ax_e.axhline(BREAK_MEAN_DEG, color="k", linewidth=0.8, linestyle="--")
    ax_f.axhline(BREAK_FAILURE, color="k", linewidth=0.8, linestyle="--")
    ax_e.set_yscale("log")
    _plain_ticks(ax_e)
    ax_e.set_ylabel("mean angular error of valid pixels, deg")
    ax_f.set_ylabel("failed pixels (flagged, unconverged or > 10 deg)")
    ax_f.set_ylim(-0.03, 1.05)
    for ax in (ax_e, ax_f):
        ax.set_xlabel(sweep["axis"])
        if sweep.get("log_x"):
            ax.set_xscale("log")
            _plain_ticks(ax)
        ax.set_xticks(xs)
        if len(xs) > 1 and xs[-1] < xs[0]:
            ax.invert_xaxis()  # the benign end always on the left, the hard end on the right
        ax.grid(True, which="both", alpha=0.25)
    ax_f.legend(fontsize=7, loc="best")
    fig.suptitle(f"{sweep['title']}: benign end left, hard end right (dashed: break thresholds; "
                 "x: the run raised or timed out)", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def scaling_chart(results: dict, path: Path) -> str:
    """Time and peak memory against pixels and lights, log-log, exponents in the legend."""
    fig, axes = plt.subplots(2, 2, figsize=(12, 8.5))
    stage_style = {"loading": ":", "estimation": "-", "integration": "--"}
    for stage, curves in results["curves"].items():
        for curve in curves:
            pts = [(x, p) for x, p in zip(curve["x"], curve["points"]) if p.get("status") == "ok"]
            if not pts:
                continue
            col = 0 if curve["x_name"] == "pixels" else 1
            xs = [x for x, _ in pts]
            exp_t, exp_m = curve.get("time_exponent"), curve.get("memory_exponent")
            name = f"{stage}: {curve['label']}"
            axes[0][col].plot(xs, [p["time_s"] for _, p in pts], marker="o", linestyle=stage_style[stage],
                              label=f"{name} (b={exp_t:.2f})" if exp_t is not None else name)
            mem = [(x, p["peak_mib"]) for x, p in pts if p.get("peak_mib")]
            if mem:
                axes[1][col].plot(*zip(*mem), marker="o", linestyle=stage_style[stage],
                                  label=f"{name} (b={exp_m:.2f})" if exp_m is not None else name)
    for row, what in enumerate(("wall time, s", "peak traced memory, MiB")):
        for col, xname in enumerate(("masked pixels", "lights")):
            ax = axes[row][col]
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel(xname)
            ax.set_ylabel(what)
            ax.grid(True, which="both", alpha=0.25)
            if ax.lines:
                ax.legend(fontsize=6.5, loc="upper left")
    fig.suptitle("Scaling (fitted time = a n^b)", fontsize=12)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name
