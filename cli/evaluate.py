"""``photostereo evaluate NORMALS.npy STACK``: angular-error figures against ground truth."""

from __future__ import annotations

import json

import numpy as np


def register(subparsers) -> None:
    p = subparsers.add_parser("evaluate", help="angular error of a normal map against a stack's ground truth")
    p.add_argument("normals", metavar="NORMALS.npy", help="(H, W, 3) normals in the camera frame")
    p.add_argument("stack", metavar="STACK", help="stack folder with Normal_gt.mat and mask.png, or a Normal_gt.mat")
    p.add_argument("--key", default="Normal_gt", help="key of the .mat file (default: %(default)s)")
    p.add_argument("--mask", metavar="FILE", help="mask image (default: the stack's mask.png)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from photostereo.errors import PhotostereoError
    from photostereo.evaluate import evaluate_normals
    from photostereo.io import read_mask, read_normals_mat

    path = Path(args.normals)
    if not path.is_file():
        raise PhotostereoError(f"{path}: normals file not found")
    try:
        normals = np.load(path)
    except ValueError as exc:
        raise PhotostereoError(f"{path}: not a NumPy .npy file ({exc})") from None
    if normals.ndim != 3 or normals.shape[2] != 3:
        raise PhotostereoError(f"{path}: expected (H, W, 3) normals, got shape {normals.shape}")
    stack = Path(args.stack)
    gt_path = stack if stack.suffix == ".mat" else stack / "Normal_gt.mat"
    if not gt_path.is_file():
        raise PhotostereoError(f"{gt_path}: no ground-truth normals")
    gt = read_normals_mat(gt_path, args.key)
    if gt.shape != normals.shape:
        raise PhotostereoError(f"{path}: shape {normals.shape} differs from the ground truth {gt.shape}")
    mask_path = Path(args.mask) if args.mask else gt_path.parent / "mask.png"
    mask = read_mask(mask_path, gt.shape[:2]) if mask_path.is_file() else np.linalg.norm(gt, axis=2) > 0
    stats = evaluate_normals(normals.astype(np.float32), gt, mask)
    if args.json:
        print(json.dumps(stats, indent=2))
    else:
        print(f"pixels      {stats['pixels']}")
        print(f"mean        {stats['mean']:.3f} deg")
        print(f"median      {stats['median']:.3f} deg")
        for key in ("under_11.25", "under_30", "under_45"):
            print(f"{key:<11} {100 * stats[key]:.1f} %")
    return 0
