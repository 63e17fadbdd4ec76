"""``photostereo view``: look at a reconstruction, or render it to a PNG without a window."""

from __future__ import annotations

import argparse
import sys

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
    from photostereo.viewer import COLORINGS, SHADINGS

    parser = subparsers.add_parser(
        "view", help="show a reconstruction in 3-D, or render a screenshot",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("source", metavar="SOURCE", help="OUTDIR, mesh file or normals.npy")
    parser.add_argument("--color", choices=COLORINGS, default=None,
                        help="initial colouring (default: albedo where present, else height)")
    parser.add_argument("--light", nargs=3, type=float, metavar=("X", "Y", "Z"), default=(0.0, 0.0, 1.0),
                        help="direction toward the light, camera frame (x right, y up, z to the camera); "
                             "default 0 0 1")
    parser.add_argument("--shading", choices=SHADINGS, default=None,
                        help="shade with the photometric normals or the mesh's own (default: normals where present)")
    parser.add_argument("--screenshot", metavar="FILE.png", default=None,
                        help="render off screen to this PNG and exit (works headless)")
    parser.add_argument("--size", nargs=2, type=int, metavar=("W", "H"), default=None,
                        help="image or window size in pixels (default 1280 960 for screenshots, 1024 768 windows)")
    parser.set_defaults(func=run)
    return parser


def run(args) -> int:
    """Run ``photostereo view``; returns the exit status."""
    from photostereo.viewer import MeshViewer, load_scene, render_screenshot

    scene = load_scene(args.source)
    if args.screenshot:
        size = tuple(args.size) if args.size else (1280, 960)
        render_screenshot(scene, args.screenshot, size=size, color=args.color,
                          light_direction=args.light, shading=args.shading)
        if not getattr(args, "quiet", False):
            print(f"wrote {args.screenshot} ({size[0]}x{size[1]})", file=sys.stderr)
        return 0
    size = tuple(args.size) if args.size else (1024, 768)
    viewer = MeshViewer(scene, color=args.color, light_direction=args.light, shading=args.shading,
                        off_screen=False, size=size)
    try:
        viewer.show()
    finally:
        viewer.close()
    return 0

