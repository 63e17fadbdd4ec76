"""The roughness evidence rule on real data: each rough model with and without it, side by side.

For the diffuse + specular models with a rough diffuse part (``oren-nayar+specular``,
``fujii+specular``) on the ten DiLiGenT crops: the mean angular error with the
rule (``estimate_normals``' default) and with ``roughness_evidence=False`` (the
fitted roughness kept), the roughness fitted and whether it was kept. The rough
models proper are in the realdata section, which runs them with the rule only
(its JSON records the roughness declined). Prints one JSON object per crop and
model, then the means. Not one of the ``bench_*.py`` scripts the report runs: no
benchmark section names these models.

Usage: ``python -m benchmarks.roughness_evidence [--models M,M] [--crops A,B]``
"""

from __future__ import annotations

import argparse
import json
import warnings

import numpy as np

MODELS = ("fujii+specular", "oren-nayar+specular")
CROPS = ("ball", "bear", "buddha", "cat", "cow", "goblet", "harvest", "pot1", "pot2", "reading")


def main(argv=None) -> int:
    from benchmarks.common import data_root
    from benchmarks.intensity_refinement import mean_error  # a missing normal scores 90 (DiLiGenT's protocol)
    from photostereo.estimate import estimate_normals
    from photostereo.io import load_stack

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", help="comma-separated (default: " + ",".join(MODELS) + ")")
    parser.add_argument("--crops", help="comma-separated (default: the ten)")
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore")
    models = args.models.split(",") if args.models else MODELS
    crops = args.crops.split(",") if args.crops else CROPS
    root = data_root() / "DiLiGenT" / "pmsData_crop"
    errors = {(model, judged): [] for model in models for judged in (True, False)}
    for crop in crops:
        stack = load_stack(root / f"{crop}PNG")
        for model in models:
            judged, kept = (estimate_normals(stack, model, roughness_evidence=flag) for flag in (True, False))
            evidence = judged.info.get("roughness_evidence") or {}
            errors[model, True].append(mean_error(judged, stack.normals_gt, stack.mask))
            errors[model, False].append(mean_error(kept, stack.normals_gt, stack.mask))
            print(json.dumps({"crop": crop, "model": model, "with_rule_deg": round(errors[model, True][-1], 3),
                              "without_rule_deg": round(errors[model, False][-1], 3),
                              "fitted_roughness": kept.info.get("roughness"), "kept": evidence.get("admitted"),
                              "explained": evidence.get("explained"),
                              "gain_share_top10": evidence.get("gain_share_top10")}), flush=True)
    print(json.dumps({"means": {f"{model} {'with' if judged else 'without'} the rule": round(float(np.mean(v)), 3)
                                for (model, judged), v in errors.items()}, "crops": list(crops)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
