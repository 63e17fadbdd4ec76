"""``photostereo compare STACK -o OUTDIR``: several models on one stack, in numbers and figures."""

from __future__ import annotations

import math
import time
from pathlib import Path

from photostereo.cli.main import SUBCOMMANDS

COMPARE_FILES = {
    "comparison.json": "a row per model: errors, residual, roughness, timings; speed-accuracy points",
    "comparison.md": "the same table in Markdown, with the figures",
    "normals.png": "the normal maps side by side (ground truth first where known)",
    "angular_error.png": "angular-error maps on one colour scale (with ground truth)",
    "residual.png": "per-pixel RMS residual of each model's own fit, one scale",
    "roughness.png": "fitted roughness maps of the rough models, one scale per unit",
    "held_out_light.png": "each model's prediction of a light it was not fitted on, against the real image",
    "speed_accuracy.png": "accuracy against wall time, a point per model and iteration budget",
}


def _model_list(text: str) -> list[str]:
    return [m.strip() for m in text.split(",") if m.strip()]


def _int_list(text: str, option: str) -> list[int]:
    from photostereo.cli.numbers import plain_number
    from photostereo.errors import PhotostereoError

    try:
        return [plain_number(v, option, int) for v in text.split(",") if v]
    except PhotostereoError as exc:
        raise PhotostereoError(f"{option}: expected comma-separated integers, got {text!r} "
                               f"({str(exc).removeprefix(option + ': ')})") from None


def register(subparsers) -> None:
    """Add the ``compare`` command to an argparse subparsers object."""
    from photostereo.cli.reconstruct import add_stack_arguments
    from photostereo.comparison import DEFAULT_BUDGETS, DEFAULT_MODELS
    from photostereo.estimate import MODELS

    p = subparsers.add_parser(
        "compare", help=SUBCOMMANDS["compare"],
        description="Run each model on the same stack and write comparison.json, comparison.md and figures: "
                    "normal maps, angular-error maps (with ground truth), residual and roughness maps, a "
                    "held-out light re-rendered by each model, and speed against accuracy.",
    )
    add_stack_arguments(p)
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output folder (created)")
    p.add_argument("--models", default=",".join(DEFAULT_MODELS), metavar="M1,M2,...",
                   help=f"comma-separated models from {', '.join(MODELS)} (default: %(default)s)")
    p.add_argument("--budgets", metavar="N1,N2,...",
                   help="iteration budgets of the rough models for the speed-accuracy chart; '' for none "
                        f"(default: {','.join(map(str, DEFAULT_BUDGETS))})")
    p.add_argument("--held-out", default="auto", metavar="N|auto|none",
                   help="1-based light to leave out and predict; auto: the most oblique (default)")
    p.add_argument("--roughness-mode", choices=("scene", "pixel"),
                   help="rough models: one roughness for the scene or one per pixel (default: scene)")
    p.add_argument("--force", action="store_true", help="replace a non-empty OUTDIR")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def _checked(option: str, check, value):
    """``check(value)``, its error message naming the command-line option."""
    from photostereo.errors import PhotostereoError

    try:
        return check(value)
    except PhotostereoError as exc:
        raise PhotostereoError(f"{option}: {str(exc).partition(': ')[2]}") from None


def check_options_apply(models: list[str], roughness_mode: str | None, budgets: list[int] | None) -> None:
    """Refuse ``--roughness-mode`` or ``--budgets`` (given, not empty) where no model of ``models`` uses it.

    :func:`photostereo.comparison.compare_models` passes each model only the options it
    takes, so an option that none of them takes was dropped without a word (``--models
    lambertian --roughness-mode pixel --budgets 1,2`` ran as ``--models lambertian``).

    Parameters
    ----------
    models : list of str
        The models of ``--models``.
    roughness_mode : str or None
        ``--roughness-mode``, None where it is not given.
    budgets : list of int or None
        ``--budgets`` read, None where it is not given.

    Raises
    ------
    PhotostereoError
        Naming the option and the models.
    """
    from photostereo.errors import PhotostereoError
    from photostereo.estimate import MODELS, options_used

    for option, given, used in (("--roughness-mode", roughness_mode, "roughness_mode"),
                                ("--budgets", ",".join(map(str, budgets or [])), "max_iter")):
        if given and not any(options_used(model)[used] for model in models):
            users = ", ".join(model for model in MODELS if options_used(model)[used])
            raise PhotostereoError(f"{option} {given}: no model of --models {','.join(models)} takes it (only "
                                   f"{users} do); leave it out")


def _held_out_choice(text: str):
    """'auto', None ('none') or a 1-based light number, checked before any work."""
    from photostereo.cli.numbers import plain_number
    from photostereo.errors import PhotostereoError

    if text in ("auto", "none"):
        return None if text == "none" else "auto"
    try:
        return plain_number(text, "--held-out", int)
    except PhotostereoError:
        raise PhotostereoError(f"--held-out: expected a light number, 'auto' or 'none', got {text!r}") from None


def _held_out_index(number, num_lights: int):
    from photostereo.comparison import HELD_OUT_MIN_LIGHTS
    from photostereo.errors import PhotostereoError

    if number is None:
        return number
    if num_lights < HELD_OUT_MIN_LIGHTS:
        raise PhotostereoError(f"--held-out {number}: a light is held out of stacks of at least "
                               f"{HELD_OUT_MIN_LIGHTS} lights, this one has {num_lights}; give --held-out none")
    if number == "auto":
        return number
    if not 1 <= number <= num_lights:
        raise PhotostereoError(f"--held-out: light {number} is not in 1..{num_lights}")
    return number - 1


def run(args) -> int:
    """Run ``photostereo compare``; returns the exit status."""
    from photostereo.cli.progress import Progress, warn_mirrored_truth
    from photostereo.cli.reconstruct import load_described, stack_inputs
    from photostereo.comparison import DEFAULT_BUDGETS, check_budgets, check_models, compare_models
    from photostereo.io import find_stack_files
    from photostereo.outdir import atomic_directory

    out = Path(args.output)
    # Every option is checked before the stack is read or a model fitted.
    models = _checked("--models", check_models, _model_list(args.models))
    given_budgets = None if args.budgets is None else _int_list(args.budgets, "--budgets")
    check_options_apply(models, args.roughness_mode, given_budgets)
    budgets = _checked("--budgets", check_budgets, DEFAULT_BUDGETS if given_budgets is None else given_budgets)
    held_out_choice = _held_out_choice(args.held_out)
    progress = Progress(quiet=args.quiet)
    start = time.perf_counter()
    files = find_stack_files(args.stack, lights=args.lights, intensities=args.intensities, mask=args.mask,
                             srgb=args.srgb, white_level=args.white_level)
    with atomic_directory(out, force=args.force, reads=stack_inputs(args, files)) as tmp:
        stack = load_described(files, args, progress)
        held_out = _held_out_index(held_out_choice, stack.num_lights)
        with progress.stage("compare", f"comparing {', '.join(models)}"):
            comparison = compare_models(stack, models, held_out=held_out, budgets=budgets,
                                        estimate_options={"roughness_mode": args.roughness_mode or "scene"},
                                        progress=lambda text: progress.say(f"  {text}"))
        best = next(run for run in comparison.runs if run.model == comparison.ranking()[0])
        warn_mirrored_truth(stack, best.estimate.normals, f"{best.model}'s normals")
        with progress.stage("write", f"writing {out}"):
            write_comparison(tmp, stack, comparison, args, time.perf_counter() - start)
    for row in sorted(comparison.rows(), key=lambda r: r["rank"]):
        error = f", mean error {row['angular_error_mean']:.2f} deg" if "angular_error_mean" in row else ""
        tied = f" (tied with {', '.join(row['tied_with'])})" if row["tied_with"] else ""
        progress.say(f"{row['rank']}. {row['model']}{tied}: RMS residual {row['rms_residual']:.4f}{error}, "
                     f"{row['timings_s']['wall']:.2f} s")
    return 0


def write_comparison(folder: Path, stack, comparison, args, seconds: float) -> list[str]:
    """Write the tables and figures of a comparison into ``folder``; return the file names."""
    from photostereo import figures
    from photostereo.comparison import RANK_RULE
    from photostereo.evaluate import missing_normals
    from photostereo.io import write_json

    runs = comparison.runs
    estimates = {run.model: run.estimate for run in runs}
    written = []

    figures.plot_normal_maps({m: e.normals for m, e in estimates.items()}, folder / "normals.png",
                             ground_truth=stack.normals_gt)
    written.append("normals.png")
    if comparison.metric == "mean_angular_error_deg":
        figures.plot_error_maps({run.model: run.error for run in runs}, folder / "angular_error.png",
                                stats={run.model: run.error_stats for run in runs})
        written.append("angular_error.png")
    figures.plot_maps({m: e.residual for m, e in estimates.items()}, folder / "residual.png",
                      "RMS residual of the model's own fit (fraction of full scale)",
                      "Per-pixel residual", cmap="magma", floor=0.0)
    written.append("residual.png")
    rough = [run for run in runs if run.estimate.roughness is not None and run.roughness_unit]
    for unit in dict.fromkeys(run.roughness_unit for run in rough):
        same = [run for run in rough if run.roughness_unit == unit]
        name = "roughness.png" if len({r.roughness_unit for r in rough}) == 1 else f"roughness_{unit}.png"
        label = {"sigma_rad": "Oren-Nayar sigma (rad)", "r": "roughness r (0 to 1)"}.get(unit, unit)
        figures.plot_maps({run.model: run.estimate.roughness for run in same}, folder / name, label,
                          "Fitted roughness", cmap="cividis",
                          subtitles={run.model: f"median {run.roughness:.3f}" for run in same
                                     if run.roughness is not None})
        written.append(name)
    held = comparison.held_out
    if held is not None:
        figures.plot_relighting(held.real, held.renders, folder / "held_out_light.png", held.light_direction,
                                mask=stack.mask, light_label=f"light {held.index + 1} of {stack.num_lights}")
        written.append("held_out_light.png")
    budgets_run = {p["model"] for p in comparison.speed_accuracy if p["max_iter"] is not None}
    metric_label = ("mean angular error (deg)" if comparison.metric == "mean_angular_error_deg"
                    else "RMS residual (fraction of full scale)")
    figures.plot_speed_accuracy(
        [{**p, "label": _budget_label(p, budgets_run)} for p in comparison.speed_accuracy],
        folder / "speed_accuracy.png", metric_label)
    written.append("speed_accuracy.png")

    report = {
        "stack": str(args.stack),
        "source": stack.source,
        "lights": stack.num_lights,
        "pixels": int(stack.mask.sum()),
        "common_pixels": comparison.common_pixels,
        # Scored at 90 degrees in every model's angular error, as the DiLiGenT protocol does.
        "pixels_without_truth": None if stack.normals_gt is None else missing_normals(stack.normals_gt, stack.mask),
        "ranking_metric": comparison.metric,
        "ranking": comparison.ranking(),
        "models": comparison.rows(),
        "held_out_light": None if held is None else {
            "number": held.index + 1, "direction": held.light_direction.tolist(), "rms": held.rms,
            "scored_pixels": held.scored_pixels},
        "speed_accuracy": comparison.speed_accuracy,
        "seconds": seconds,
        "files": {name: COMPARE_FILES.get(name, COMPARE_FILES["roughness.png"]) for name in written},
        "notes": {
            "rms_residual": "prediction minus grey observation over the observations that are neither dark nor "
                            "saturated, on the pixels valid in every model: the same set for each model",
            "held_out_rms": "each model fitted without the held-out light, then asked to predict it: RMS of "
                            "prediction minus grey observation over the pixels valid in every model's fit whose "
                            "observation under that light is neither dark nor saturated (held_out_light.scored_pixels "
                            "of them; held_out_light.png shows the same figures)",
            "roughness": "the median of the model's fitted roughness over its valid pixels (one value with "
                         "--roughness-mode scene), in roughness_unit: sigma_rad, the Oren-Nayar sigma in radians, "
                         "or r, the Fujii and EON roughness in [0, 1]",
            "rank": RANK_RULE,
        },
    }
    write_json(folder / "comparison.json", report)
    (folder / "comparison.md").write_text(comparison_markdown(report, written))
    return written + ["comparison.json", "comparison.md"]


def _budget_label(point: dict, budgets_run: set) -> str | None:
    """'N it' for a budget run, 'default' for the default run of a model that has budget runs."""
    if point["max_iter"] is not None:
        return f"{point['max_iter']} it"
    return "default" if point["model"] in budgets_run else None


def _percent(value) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{100 * value:.1f}%"


def _cell(value, digits: int = 4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def comparison_markdown(report: dict, figures_written: list[str]) -> str:
    """The comparison as a Markdown page: one table row per model, then the figures."""
    rows = report["models"]
    with_truth = report["ranking_metric"] == "mean_angular_error_deg"
    header = ["rank", "model"]
    if with_truth:
        header += ["mean err (deg)", "median err (deg)", "< 11.25 deg", "< 30 deg", "< 45 deg"]
    header += ["RMS residual", "held-out RMS", "median roughness", "unit", "fit time (s)", "stages (s)"]
    lines = [
        f"# Model comparison: {report['stack']}",
        "",
        f"{report['lights']} lights, {report['pixels']} pixels in the mask ({report['common_pixels']} valid in "
        f"every model). Ranked by {'mean angular error' if with_truth else 'RMS residual'} (lower is better)."
        + (f" {report['pixels_without_truth']} mask pixels have no ground truth (zero-length): each model's "
           "angular error scores them 90 deg." if report.get("pixels_without_truth") else ""),
        "",
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
    ]
    for row in sorted(rows, key=lambda r: r["rank"]):
        cells = [str(row["rank"]), row["model"]]
        if with_truth:
            cells += [_cell(row.get("angular_error_mean"), 4), _cell(row.get("angular_error_median"), 4)]
            cells += [_percent(row.get(f"angular_error_under_{t}")) for t in ("11.25", "30", "45")]
        stages = ", ".join(f"{k} {v:.3g}" for k, v in row["timings_s"].items() if k not in ("wall", "total"))
        cells += [_cell(row["rms_residual"]), _cell(row.get("held_out_rms")), _cell(row["roughness"], 3),
                  row["roughness_unit"] or "-", _cell(row["timings_s"].get("wall"), 3), stages or "-"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "RMS residual: " + report["notes"]["rms_residual"] + ".",
              "Held-out RMS: " + report["notes"]["held_out_rms"] + ".",
              "Roughness: " + report["notes"]["roughness"] + ".",
              "Rank: " + report["notes"]["rank"] + ".", ""]
    for name in figures_written:
        lines += [f"![{name}]({name})", ""]
    return "\n".join(lines)
