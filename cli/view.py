"""``photostereo view``: look at a reconstruction, or render it to a PNG without a window."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from photostereo.cli.main import SUBCOMMANDS
from photostereo.cli.numbers import number

DESCRIPTION = """\
Show a reconstruction in an interactive 3-D window: the mesh with its albedo or
coloured by height, roughness, residual, uncertainty or angular error, under a
light you can move. SOURCE is an output folder of `photostereo reconstruct`, a
mesh (.ply, .obj, .stl, .glb) or a normals.npy (shown on a flat plane).
With --screenshot it renders off screen (no display needed) and exits.

keys in the window: 1-6 colouring, j/l and i/k move the light (or drag the
yellow ball), o light from the camera, n photometric/mesh normals, r reset
camera, s screenshot, h hide the key list, q quit."""


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``view`` command to an argparse subparsers object."""
    from photostereo.viewer import COLORINGS, SHADINGS, VIEWS

    parser = subparsers.add_parser(
        "view", help=SUBCOMMANDS["view"],
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("source", metavar="SOURCE", help="OUTDIR, mesh file or normals.npy")
    parser.add_argument("--color", choices=COLORINGS, default=None,
                        help="initial colouring (default: albedo where present, else height)")
    parser.add_argument("--light", nargs=3, action=number(float), metavar=("X", "Y", "Z"), default=(0.0, 0.0, 1.0),
                        help="direction toward the light, camera frame (x right, y up, z to the camera); "
                             "default 0 0 1")
    parser.add_argument("--shading", choices=SHADINGS, default=None,
                        help="shade with the photometric normals or the mesh's own (default: normals where present)")
    parser.add_argument("--screenshot", metavar="FILE.png", default=None,
                        help="render off screen to this PNG and exit (works headless)")
    parser.add_argument("--force", action="store_true",
                        help="overwrite an existing --screenshot file (e.g. a reconstruction's own normals.png)")
    parser.add_argument("--view", choices=VIEWS, default=None,
                        help="camera direction by name: "
                             + ", ".join(f"{name} (azimuth {az:g}, elevation {el:g})" for name, (az, el) in VIEWS.items())
                             + "; default top")
    parser.add_argument("--azimuth", action=number(float), metavar="DEG", default=None,
                        help="camera azimuth around the view axis, from +x toward +y (default 0)")
    parser.add_argument("--elevation", action=number(float), metavar="DEG", default=None,
                        help="camera elevation, 90 = straight down the view axis, lower shows the relief "
                             "from the side, where spikes stand out (0..90, default 90)")
    parser.add_argument("--size", nargs=2, action=number(int), metavar=("W", "H"), default=None,
                        help="image or window size in pixels (default 1280 960 for screenshots, 1024 768 windows)")
    parser.set_defaults(func=run)
    return parser


def run(args) -> int:
    """Run ``photostereo view``; returns the exit status."""
    from photostereo.errors import PhotostereoError
    from photostereo.viewer import VIEWS, MeshViewer, load_scene, render_screenshot

    if args.view and (args.azimuth, args.elevation) != (None, None):
        raise PhotostereoError(f"--view {args.view}: give either a named view or --azimuth/--elevation, not both")
    view = VIEWS[args.view] if args.view else (args.azimuth or 0.0, 90.0 if args.elevation is None else args.elevation)
    if not math.isfinite(view[0]):
        raise PhotostereoError(f"--azimuth {view[0]}: must be a finite number of degrees")
    if not 0.0 <= view[1] <= 90.0:
        raise PhotostereoError(f"--elevation {view[1]:g}: must be in 0..90 degrees (90 looks down the view axis)")
    if args.force and not args.screenshot:
        raise PhotostereoError("--force: overwrites an existing --screenshot file; without --screenshot "
                               "there is none to overwrite (the window's s key writes a fresh name)")
    if args.screenshot and Path(args.screenshot).exists() and not args.force:
        raise PhotostereoError(f"--screenshot {args.screenshot}: the file exists; give --force to overwrite it")
    scene = load_scene(args.source)
    if args.screenshot:
        size = tuple(args.size) if args.size else (1280, 960)
        render_screenshot(scene, args.screenshot, size=size, color=args.color,
                          light_direction=args.light, shading=args.shading, view=view, overwrite=args.force)
        if not getattr(args, "quiet", False):
            print(f"wrote {args.screenshot} ({size[0]}x{size[1]})", file=sys.stderr)
        return 0
    size = tuple(args.size) if args.size else (1024, 768)
    viewer = MeshViewer(scene, color=args.color, light_direction=args.light, shading=args.shading,
                        off_screen=False, size=size)
    try:
        viewer.set_view(*view)
        viewer.show()
    finally:
        viewer.close()
    return 0

