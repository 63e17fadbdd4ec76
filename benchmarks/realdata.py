"""Real data: the ten DiLiGenT crops, the 16-bit ball, UW gray and UW rock.

Each stack is loaded once (timed) and every method runs on it; the records feed
both the real-data half of the speed-accuracy chart and the Lambertian against
Oren-Nayar table (error and fitted sigma). Reported, never tuned.

Ground truth: DiLiGenT's ``Normal_gt.mat``; for UW ``gray`` the analytic normals
of the sphere whose circle is fitted to the mask, over the inner 80% of the
radius (the rim of an 8-bit image is unreliable); UW ``rock`` has none, so only
its residual and sigma are reported.
"""

from __future__ import annotations

import gc
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.common import Deadline, Method, data_root, methods, timed
from benchmarks.speed_accuracy import run_scene, warm_up

GRAY_RADIUS_FRACTION = 0.8

FULL = {"crops": "all", "ball16": True, "uw": ["gray", "rock"], "budgets": [2],
        "budget_models": ["oren-nayar"], "models": ["oren-nayar", "oren-nayar-full", "fujii", "eon"],
        "pixel_mode": True, "samples": 3, "limit_s": 300.0, "budget_s": 1200.0}
QUICK = {"crops": ["ball"], "ball16": False, "uw": [], "budgets": [], "budget_models": [],
         "models": ["oren-nayar"], "pixel_mode": False, "samples": 1, "limit_s": 60.0, "budget_s": 120.0}


@dataclass
class RealStack:
    """Where a real stack lives and what kind of truth it has."""

    name: str
    path: Path
    kind: str  # "diligent-crop", "diligent-16bit", "uw"


def real_stacks(root: Path, cfg: dict) -> list[RealStack]:
    """The stacks of ``cfg`` that exist under ``root``."""
    out = []
    crops = root / "DiLiGenT" / "pmsData_crop"
    if crops.is_dir():
        listing = crops / "objects.txt"
        names = listing.read_text().split() if listing.exists() else sorted(p.name for p in crops.glob("*PNG"))
        for folder in names:
            obj = folder.removesuffix("PNG")
            if cfg["crops"] == "all" or obj in cfg["crops"]:
                out.append(RealStack(obj, crops / folder, "diligent-crop"))
    ball = root / "DiLiGenT" / "pmsData" / "ballPNG"
    if cfg["ball16"] and ball.is_dir():
        out.append(RealStack("ball 16-bit", ball, "diligent-16bit"))
    uw = root / "UW_psmImages" / "psmImages"
    for obj in cfg["uw"]:
        if (uw / f"{obj}.txt").exists():
            out.append(RealStack(f"UW {obj}", uw / f"{obj}.txt", "uw"))
    return out


def gray_truth(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Analytic normals of UW gray from its mask's circle, inner 80% of the radius.

    Returns
    -------
    normals : (H, W, 3) float64
        NaN outside the inner disk.
    eval_mask : (H, W) bool
    circle : dict
        The fitted circle (:meth:`Sphere.as_dict`: centre, radius, fit residual).
    """
    from photostereo.calibration.sphere import sphere_from_mask, sphere_normals

    sphere = sphere_from_mask(mask)
    normals = sphere_normals(sphere, mask.shape, GRAY_RADIUS_FRACTION)
    eval_mask = mask & np.all(np.isfinite(normals), axis=-1)
    return normals, eval_mask, sphere.as_dict()


def _methods(cfg: dict) -> list[Method]:
    base = methods(budgets=(), pixel_mode=cfg["pixel_mode"], models=cfg["models"], auto=not cfg.get("quick"))
    extra = [Method(m, "scene", b) for m in cfg["budget_models"] for b in cfg["budgets"]
             if any(x.model == m for x in base)]
    return base + extra


def run(quick: bool = False, progress=print) -> dict:
    """The real-data section.

    Returns
    -------
    results : dict
        ``config``, ``data_root`` and ``stacks``: per stack its size, load time,
        truth and the method records (see :func:`benchmarks.speed_accuracy.run_scene`).
        ``skipped`` says why when the data is absent.
    """
    from photostereo.io import load_stack

    cfg = QUICK if quick else FULL
    root = data_root()
    if root is None:
        return {"config": cfg, "skipped": "real data not found (set PHOTOSTEREO_DATA)", "stacks": []}
    methods_ = _methods({**cfg, "quick": quick})
    warm_up(methods_)
    deadline = Deadline(cfg["budget_s"])
    out, skipped = [], []
    for item in real_stacks(root, cfg):
        if deadline.expired():
            skipped.append(item.name)
            continue
        stack, load_s = timed(load_stack, item.path)
        entry = {"name": item.name, "kind": item.kind, "path": str(item.path.relative_to(root)),
                 "pixels": int(stack.mask.sum()), "lights": int(stack.num_lights),
                 "size": list(stack.shape), "bit_depth": stack.bit_depth, "load_s": load_s}
        normals_gt, eval_mask = stack.normals_gt, None
        if item.name == "UW gray":
            normals_gt, eval_mask, entry["circle"] = gray_truth(stack.mask)
            entry["truth"] = f"sphere normals from the mask's circle, inner {GRAY_RADIUS_FRACTION:.0%} of the radius"
        elif normals_gt is not None:
            entry["truth"] = "Normal_gt.mat"
        else:
            entry["truth"] = None
        progress(f"real data: {item.name}, {entry['pixels']} pixels x {entry['lights']} lights, {len(methods_)} methods")
        entry["records"] = run_scene(stack, methods_, cfg["samples"], cfg["limit_s"], normals_gt, eval_mask,
                                     deadline=deadline)
        out.append(entry)
        del stack
        gc.collect()
    return {"config": cfg, "data_root": str(root), "stacks": out, "skipped_for_time": skipped}
