"""Stability sweeps: error and failure rate against one factor at a time, per method.

Every sweep starts from one base scene (:data:`BASE`: a qualitative Oren-Nayar
sphere, sigma 0.4 rad, 32 lights in a 45 degree cone, 0.2% noise, 16-bit) and
varies one factor from its benign end to its hard end. Each method sees the
same stack at each point. A method *breaks* at a point where its mean error over
its valid pixels passes :data:`~benchmarks.common.BREAK_MEAN_DEG`, more than
:data:`~benchmarks.common.BREAK_FAILURE` of the pixels fail, or it raises or
times out; the records say what the solver did there.
"""

from __future__ import annotations

from dataclasses import dataclass

from benchmarks.common import BREAK_FAILURE, BREAK_MEAN_DEG, ROUGH_MODELS, Deadline, Method, methods, run_method
from benchmarks.scenes import SceneSpec, build_scene
from benchmarks.speed_accuracy import warm_up

BASE = SceneSpec(size=48, sigma=0.4, lights=32, spread_deg=45.0, noise=0.002)

SIGMA_MODELS = ("oren-nayar", "oren-nayar-full")
"""Models whose roughness is the render's sigma in radians (Fujii/EON's r is another scale)."""


@dataclass(frozen=True)
class Sweep:
    """One factor: which :class:`SceneSpec` field, its values from benign to hard, how to show it."""

    name: str
    title: str
    axis: str
    field: str
    values: tuple
    quick_values: tuple
    display_scale: float = 1.0
    base_changes: tuple = ()
    log_x: bool = False


SWEEPS = (
    Sweep("lights", "Number of lights", "lights (45 deg cone)", "lights",
          (96, 48, 24, 12, 8, 6, 4, 3), (96, 8, 3), log_x=True),
    Sweep("noise", "Noise", "noise, % of full scale", "noise",
          (0.0, 0.005, 0.01, 0.02, 0.03, 0.05), (0.0, 0.02, 0.05), display_scale=100.0),
    Sweep("spread", "Light spread", "cone half-angle, deg", "spread_deg",
          (70.0, 60.0, 45.0, 30.0, 20.0, 10.0), (70.0, 30.0, 10.0)),
    Sweep("roughness", "Roughness", "sigma of the render, rad", "sigma",
          (0.0, 0.2, 0.4, 0.6, 0.8, 1.0), (0.0, 0.5, 1.0)),
    Sweep("shadowed", "Shadowed observations", "fraction of lit observations blacked out", "occluded",
          (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6), (0.0, 0.3, 0.6)),
    Sweep("specular", "Specular highlights", "Blinn-Phong weight (diffuse albedo 0.7)", "specular",
          (0.0, 0.05, 0.1, 0.2, 0.5, 1.0), (0.0, 0.2, 1.0)),
    Sweep("saturation", "Saturation", "fraction of lit observations saturated", "saturated",
          (0.0, 0.05, 0.1, 0.2, 0.3, 0.5), (0.0, 0.2, 0.5)),
    Sweep("coplanar", "Near-coplanar lights", "tilt of the lights out of one plane, deg", "coplanar_deg",
          (20.0, 10.0, 5.0, 2.0, 1.0, 0.0), (10.0, 2.0, 0.0), base_changes=(("light_layout", "coplanar"),)),
    Sweep("view", "Normals near the view direction", "largest angle of a normal from the view, deg", "cap_deg",
          (80.0, 40.0, 20.0, 10.0, 5.0, 2.0), (80.0, 10.0, 2.0)),
    Sweep("calibration", "Calibration error", "error of each light direction, deg", "light_error_deg",
          (0.0, 1.0, 2.0, 3.0, 4.0, 5.0), (0.0, 2.0, 5.0)),
    # noise-level black turns shadows into data unless the dark rule follows the noise (#15)
    Sweep("cast_shadows", "Cast shadows in noise", "fraction of lit observations in cast shadow, noise 1%",
          "occluded", (0.0, 0.1, 0.2, 0.3, 0.4, 0.5), (0.0, 0.4), base_changes=(("noise", 0.01),)),
)

FULL = {"size": BASE.size, "limit_s": 120.0, "pixel_mode": True, "models": ROUGH_MODELS, "auto": True,
        "budget_s": 600.0}
QUICK = {"size": 20, "limit_s": 30.0, "pixel_mode": False, "models": ("oren-nayar",), "auto": False,
         "budget_s": 120.0}


def is_broken(record: dict) -> bool:
    """Whether one method's record at one sweep point counts as broken."""
    if record["status"] != "ok":
        return True
    mean = record.get("mean_valid_deg")
    return mean is None or mean > BREAK_MEAN_DEG or record.get("failure", 1.0) > BREAK_FAILURE


def _roughness_error(record: dict, truth: float) -> float | None:
    if record["model"] not in SIGMA_MODELS or record.get("roughness_median") is None:
        return None
    return abs(record["roughness_median"] - truth)


def run_sweep(sweep: Sweep, base: SceneSpec, methods_: list[Method], limit_s: float, quick: bool,
              deadline: Deadline | None = None) -> dict:
    """Every method at every value of one sweep (values past the deadline are left out)."""
    deadline = deadline or Deadline(None)
    spec0 = base.with_(**dict(sweep.base_changes))
    points = []
    for value in sweep.quick_values if quick else sweep.values:
        if deadline.expired():
            break
        built = build_scene(spec0.with_(**{sweep.field: value}))
        records = [run_method(m, built.stack, built.stack.normals_gt, None, deadline.limit(limit_s))
                   for m in methods_]
        for r in records:
            r["time_s"] = r["seconds"][0]
            r["roughness_error"] = _roughness_error(r, built.truth_roughness)
            r["broken"] = is_broken(r)
        points.append({"value": value, "pixels": int(built.stack.mask.sum()), "lights": int(built.stack.num_lights),
                       "light_condition": built.light_condition, "shadowed": built.shadowed,
                       "saturated": built.saturated, "loader_refused": built.refused, "records": records})
    return {"name": sweep.name, "title": sweep.title, "axis": sweep.axis, "field": sweep.field,
            "display_scale": sweep.display_scale, "log_x": sweep.log_x,
            "base": {**spec0.__dict__}, "points": points}


def run(quick: bool = False, progress=print) -> dict:
    """All sweeps.

    Returns
    -------
    results : dict
        ``config`` (base scene, thresholds) and ``sweeps``.
    """
    cfg = QUICK if quick else FULL
    base = BASE.with_(size=cfg["size"])
    methods_ = methods(budgets=(), pixel_mode=cfg["pixel_mode"], models=cfg["models"], auto=cfg["auto"])
    warm_up(methods_)
    deadline = Deadline(cfg["budget_s"])
    sweeps = []
    for i, sweep in enumerate(SWEEPS):
        progress(f"stability: {sweep.title.lower()} ({len(sweep.quick_values if quick else sweep.values)} points, "
                 f"{len(methods_)} methods)")
        # each sweep gets an equal share of what is left, so a slow one cannot starve the rest
        share = Deadline(max(deadline.remaining(), 0.0) / (len(SWEEPS) - i))
        result = run_sweep(sweep, base, methods_, cfg["limit_s"], quick, share)
        if result["points"]:
            sweeps.append(result)
    return {"config": {**cfg, "base": {**base.__dict__}, "break_mean_deg": BREAK_MEAN_DEG,
                       "break_failure": BREAK_FAILURE},
            "sweeps": sweeps}
