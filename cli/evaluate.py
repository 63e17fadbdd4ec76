"""``photostereo evaluate NORMALS.npy STACK``: angular-error figures against ground truth."""

from __future__ import annotations

import json
import warnings

import numpy as np

from photostereo.cli.main import SUBCOMMANDS


def register(subparsers) -> None:
    p = subparsers.add_parser("evaluate", help=SUBCOMMANDS["evaluate"])
    p.add_argument("normals", metavar="NORMALS.npy", help="(H, W, 3) normals in the camera frame")
    p.add_argument("stack", metavar="STACK", help="stack folder with Normal_gt.mat and mask.png, or a Normal_gt.mat")
    p.add_argument("--key", default="Normal_gt", help="key of the .mat file (default: %(default)s)")
    p.add_argument("--mask", metavar="FILE",
                   help="mask image or (H, W) .npy, e.g. valid.npy (default: the stack's mask.png)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from photostereo.cli.integrate import read_mask_file, read_normals_file
    from photostereo.errors import PhotostereoError, PhotostereoWarning
    from photostereo.evaluate import check_ground_truth_facing, evaluate_normals, mirrored_frame_hint, missing_normals
    from photostereo.io import check_regular_file, read_normals_mat

    path = Path(args.normals)
    normals = read_normals_file(path, args.key)
    stack = Path(args.stack)
    gt_path = stack if stack.suffix == ".mat" else stack / "Normal_gt.mat"
    gt = read_normals_mat(check_regular_file(gt_path, "ground-truth normals"), args.key)
    if gt.shape != normals.shape:
        raise PhotostereoError(f"{path}: shape {normals.shape} differs from the ground truth {gt.shape}")
    mask_path = Path(args.mask) if args.mask else gt_path.parent / "mask.png"
    if args.mask or mask_path.exists():
        mask = read_mask_file(mask_path, gt.shape[:2])  # an image, or a .npy such as reconstruct's valid.npy
    else:
        mask = np.linalg.norm(gt, axis=2) > 0
    check_ground_truth_facing(gt, mask, str(gt_path))
    stats = evaluate_normals(normals, gt, mask)
    stats["missing"] = missing_normals(normals, mask)  # in the figures at 90 degrees
    stats["no_truth"] = missing_normals(gt, mask)  # zero-length ground truth: 90 degrees too
    hint = mirrored_frame_hint(normals, gt, mask)
    if hint is not None:
        warnings.warn(f"{path}: {hint}", PhotostereoWarning)
    if args.json:
        print(json.dumps(stats, indent=2))
    else:
        print(f"pixels      {stats['pixels']}")
        if stats["missing"]:
            print(f"missing     {stats['missing']} (no normal: scored 90 deg)")
        if stats["no_truth"]:
            print(f"no truth    {stats['no_truth']} (zero-length ground truth: scored 90 deg)")
        print(f"mean        {stats['mean']:.3f} deg")
        print(f"median      {stats['median']:.3f} deg")
        for key in ("under_11.25", "under_30", "under_45"):
            print(f"{key:<11} {100 * stats[key]:.1f} %")
    return 0
