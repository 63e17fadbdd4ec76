"""``photostereo calibrate --chrome CHROME [--matte MATTE] -o OUTDIR``: light files from spheres."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from photostereo.cli.main import SUBCOMMANDS
from photostereo.cli.numbers import number


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate", help=SUBCOMMANDS["calibrate"],
        description="Calibrate the lights from images of a mirror (chrome) sphere and, optionally, a "
                    "matte sphere taken under the same lights. CHROME and MATTE are a folder of images "
                    "(filenames.txt order when present, else sorted by name; mask.png or one *_mask image "
                    "optional) or a UW-style listing <object>.txt. OUTDIR gets light_directions.txt, "
                    "light_intensities.txt (with --matte), calibration.json and calibration.png; use it "
                    "as `photostereo reconstruct STACK --lights OUTDIR`.")
    p.add_argument("--chrome", required=True, metavar="CHROME", help="the chrome sphere's images")
    p.add_argument("--matte", metavar="MATTE", help="a matte sphere's images (for relative intensities)")
    p.add_argument("--object", metavar="STACK",
                   help="the object's stack, to check that it has as many images as the spheres")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output folder (created)")
    camera = p.add_mutually_exclusive_group()
    camera.add_argument("--camera", metavar="FILE",
                        help="perspective calibration: a 3x3 camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
                             "in pixels (text, one row a line; OpenCV layout)")
    camera.add_argument("--focal-length", metavar="PX|auto|orthographic",
                        help="perspective calibration with this focal length in pixels and the principal "
                             "point at the image centre; 'auto' fits it on the matte sphere (needs --matte of "
                             "the chrome images' size) and keeps the orthographic model unless perspective fits "
                             "it clearly better; 'orthographic' (the default) assumes a distant camera")
    p.add_argument("--srgb", action="store_true",
                   help="the spheres' 8- or 16-bit images are sRGB-encoded: linearise them, as reconstruct --srgb "
                        "does an object's")
    p.add_argument("--refine-directions", action="store_true",
                   help="refine the directions on the matte sphere too (Lambertian fit)")
    p.add_argument("--min-contrast", action=number(float), default=0.1, metavar="F",
                   help="least highlight peak above the sphere's median, fraction of the sensor's full scale "
                        "(its white level in 16-bit files of fewer bits; default: %(default)s)")
    p.add_argument("--max-saturated", action=number(float), default=0.01, metavar="F",
                   help="most saturated highlight pixels, fraction of the sphere's area (default: %(default)s)")
    p.add_argument("--force", action="store_true", help="replace a non-empty OUTDIR")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    from photostereo.calibration import HighlightOptions, calibrate, centred_camera, fit_focal_length
    from photostereo.calibration.files import list_images, read_camera, read_sphere_images, write_calibration
    from photostereo.cli.progress import Progress
    from photostereo.conventions import check_field_of_view
    from photostereo.errors import PhotostereoError
    from photostereo.io import full_scale
    from photostereo.outdir import atomic_directory, check_output_folder

    if not 0 < args.min_contrast < 1:
        raise PhotostereoError(f"--min-contrast: must be between 0 and 1, got {args.min_contrast}")
    if not 0 < args.max_saturated <= 1:
        raise PhotostereoError(f"--max-saturated: must be in (0, 1], got {args.max_saturated}")
    if args.refine_directions and not args.matte:
        raise PhotostereoError("--refine-directions: needs --matte")
    focal = _focal_length(args.focal_length)
    if focal == "auto" and not args.matte:
        raise PhotostereoError("--focal-length auto: needs --matte (the focal length is fitted on the matte "
                               "sphere's shading)")
    out = Path(args.output)
    reads = _inputs(args)
    check_output_folder(out, force=args.force, reads=reads)  # before the work; checked again when written
    progress = Progress(quiet=args.quiet)
    with progress.stage("read", f"reading {args.chrome}"):
        chrome = read_sphere_images(args.chrome, srgb=args.srgb)
        matte = read_sphere_images(args.matte, srgb=args.srgb) if args.matte else None
    count = len(chrome.names)
    if matte is not None and len(matte.names) != count:
        raise PhotostereoError(f"{args.matte}: {len(matte.names)} images, {args.chrome} has {count}")
    if args.object:
        object_count = len(list_images(args.object)[0])
        if object_count != count:
            raise PhotostereoError(f"{args.object}: {object_count} images, {args.chrome} has {count}")
    camera = None
    h, w = chrome.images.shape[1:3]
    if args.camera:
        camera = read_camera(args.camera)
        check_field_of_view(camera, (h, w), args.camera)
    elif focal is not None and focal != "auto":
        camera = centred_camera(focal, (h, w))
        check_field_of_view(camera, (h, w), "--focal-length")
    if focal == "auto" and matte.images.shape[1:3] != (h, w):
        raise PhotostereoError("--focal-length auto: the matte images are {} x {} pixels, the chrome images {} x "
                               "{}; one camera cannot serve both".format(*matte.images.shape[1:3], h, w))
    # --min-contrast is of the sensor's full scale: a 12-bit camera's highlight in 16-bit files peaks at
    # 4095 / 65535 = 0.06 of the files', which the default 0.1 refused as no highlight at all.
    sensor = 1.0 if chrome.white_level is None else chrome.white_level / full_scale(np.dtype(chrome.dtype))
    options = HighlightOptions(min_contrast=args.min_contrast * sensor, max_saturated_fraction=args.max_saturated)
    focal_fit = None
    if focal == "auto":
        with progress.stage("focal", "fitting the focal length on the matte sphere"):
            focal_fit = fit_focal_length(chrome.images, chrome.saturated, chrome.mask, matte.images,
                                         matte.saturated, matte.mask, options=options)
        if focal_fit.focal_px is not None:
            camera = centred_camera(focal_fit.focal_px, (h, w))
            progress.say(f"focal length fitted on the matte sphere: {focal_fit.focal_px:.0f} px (matte misfit "
                         f"{focal_fit.residual:.4f}, orthographic {focal_fit.orthographic_residual:.4f})")
        else:
            progress.say(f"focal length: orthographic kept; the best focal length, {focal_fit.best_px:.0f} px, "
                         f"fits the matte sphere not clearly better (misfit {focal_fit.residual:.4f} against "
                         f"{focal_fit.orthographic_residual:.4f})")
    with progress.stage("calibrate", f"calibrating {count} lights"):
        cal = calibrate(chrome.images, chrome.saturated, chrome.mask,
                        matte.images if matte else None, matte.saturated if matte else None,
                        matte.mask if matte else None, options=options,
                        refine_directions=args.refine_directions, chrome_names=chrome.names,
                        matte_names=matte.names if matte else None, camera=camera)
    s = cal.chrome.sphere
    if camera is not None:
        progress.say(f"perspective camera: fx {camera[0, 0]:g}, fy {camera[1, 1]:g}, "
                     f"principal point col {camera[0, 2]:g}, row {camera[1, 2]:g}")
    progress.say(f"chrome sphere ({s.method}): centre row {s.centre[0]:.2f}, col {s.centre[1]:.2f}, "
                 f"radius {s.radius:.2f} px, fit residual {s.residual:.3f} px")
    for k, d in enumerate(cal.directions):
        extra = f", intensity {cal.intensities[k].mean():.3f}" if cal.intensities is not None else ""
        progress.say(f"  light {k + 1:2d}: ({d[0]: .4f}, {d[1]: .4f}, {d[2]: .4f}){extra}")
    with progress.stage("write", f"writing {out}"):
        with atomic_directory(out, force=args.force, reads=reads) as tmp:
            files = write_calibration(tmp, cal, chrome, matte, focal_fit)
    progress.say(f"wrote {', '.join(files)}")
    return 0


def _focal_length(value: str | None):
    """``--focal-length``: None (orthographic), ``"auto"`` or a positive number of pixels."""
    from photostereo.cli.numbers import plain_number
    from photostereo.errors import PhotostereoError

    if value is None or value == "orthographic":
        return None
    if value == "auto":
        return value
    try:
        focal = plain_number(value, "--focal-length")
    except PhotostereoError:
        raise PhotostereoError(f"--focal-length: expected a number of pixels, 'auto' or 'orthographic', "
                               f"got {value!r}") from None
    if not 0 < focal < np.inf:
        raise PhotostereoError(f"--focal-length: must be a positive, finite number of pixels, got {value}")
    return focal


def _inputs(args) -> list:
    """Every file and folder the calibration reads (OUTDIR may neither be nor contain one)."""
    from photostereo.calibration.files import list_images

    reads = [args.chrome, args.matte, args.object, args.camera]
    for source in (args.chrome, args.matte, args.object):
        if source is not None:
            paths, mask = list_images(source)
            reads += [*paths, mask]
    return reads
