"""Render rough concave height fields with global illumination (Blender Cycles) as DiLiGenT-layout stacks.

Needs the benchmark-only extra ``photostereo[gi]`` (``bpy``). The renders are
committed under ``tests/data/gi`` so that the tests and ``bench_gi`` do not:

    python -m benchmarks.render_gi --out tests/data/gi

Each scene is a height field filling a 128 x 128 orthographic view that looks
down -z of our camera frame (one world unit a pixel), meshed at twice the
pixel resolution and shaded smooth, with Cycles' Diffuse BSDF (its roughness
is the Oren-Nayar model in Fujii's form, ``photostereo``'s ``"fujii"``). Each of
the lights is a distant sun of strength pi with a point-sharp disc (hard
cast shadows); diffuse light bounces up to four times, so the images hold the
interreflections and cast shadows that a shape-aware reconstruction has to
explain. The images are linear 16-bit grey (``Raw`` view transform, no
exposure): a plane of albedo rho facing a light reads rho pi / (pi + 0.904 r),
Cycles' Oren-Nayar normalisation (measured: 0.7 reads 0.569 at r = 0.8).

Each scene folder gets the images, ``filenames.txt``, ``light_directions.txt``,
``light_intensities.txt`` and ``mask.png``; the truth, computed from the
analytic surface and kept apart from the images, goes to ``truth/``:
``normals.npy`` (H, W, 3) float32 at the pixel centres, ``height.npy`` and
``scene.json`` (the parameters).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

SIZE = 128
ALBEDO = 0.7
ROUGHNESS = 0.8
"""Cycles' Diffuse BSDF roughness (Fujii's r); 0.8 as the Suzanne render of issue #16."""
SAMPLES = 64
DIFFUSE_BOUNCES = 4


def bowl(x, y, depth=40.0, radius=50.0):
    """A smooth round hollow: z = -depth (1 - (r / radius)^2)^2 inside, 0 outside (C1 at the rim)."""
    r2 = (x**2 + y**2) / radius**2
    inside = r2 < 1
    u = np.where(inside, 1 - r2, 0.0)
    z = -depth * u**2
    dz_dr2 = np.where(inside, 2 * depth * u / radius**2, 0.0)  # dz / d(x^2 + y^2)
    return z, 2 * x * dz_dr2, 2 * y * dz_dr2


def egg_crate(x, y, amplitude=10.0, wavelength=48.0):
    """Dimples and bumps: z = a cos(kx) cos(ky)."""
    k = 2 * np.pi / wavelength
    z = amplitude * np.cos(k * x) * np.cos(k * y)
    return z, -amplitude * k * np.sin(k * x) * np.cos(k * y), -amplitude * k * np.cos(k * x) * np.sin(k * y)


def grooves(x, y, amplitude=12.0, wavelength=40.0):
    """Parallel valleys along y: z = a cos(kx)."""
    k = 2 * np.pi / wavelength
    return amplitude * np.cos(k * x), -amplitude * k * np.sin(k * x), np.zeros_like(y)


SCENES = {"bowl": bowl, "egg_crate": egg_crate, "grooves": grooves}


def gi_lights() -> np.ndarray:
    """20 unit directions: rings of 6, 8 and 6 at 20, 38 and 55 degrees from the view."""
    from photostereo.synthetic import ring_lights

    return np.concatenate([ring_lights(6, 20.0, 0.0), ring_lights(8, 38.0, 22.5), ring_lights(6, 55.0, 30.0)])


def pixel_grid(size: int = SIZE):
    """World (x, y) of the pixel centres, x to the right, y up, the image centre at 0."""
    rows, cols = np.mgrid[0:size, 0:size].astype(np.float64)
    return cols - (size - 1) / 2, (size - 1) / 2 - rows


def truth(surface, size: int = SIZE):
    """Height (H, W) and unit normals (H, W, 3) at the pixel centres."""
    x, y = pixel_grid(size)
    z, zx, zy = surface(x, y)
    n = np.stack([-zx, -zy, np.ones_like(z)], axis=-1)
    return z, n / np.linalg.norm(n, axis=-1, keepdims=True)


def _build_scene(bpy, surface, size: int, threads: int):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = SAMPLES
    scene.cycles.use_denoising = False
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.max_bounces = DIFFUSE_BOUNCES
    scene.cycles.diffuse_bounces = DIFFUSE_BOUNCES
    scene.cycles.glossy_bounces = 0
    scene.cycles.transmission_bounces = 0
    scene.cycles.caustics_reflective = scene.cycles.caustics_refractive = False
    scene.cycles.pixel_filter_type = "BOX"
    scene.cycles.filter_width = 1.0
    scene.cycles.seed = 1
    scene.render.threads_mode = "FIXED"
    scene.render.threads = threads
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "BW"
    scene.render.image_settings.color_depth = "16"
    scene.display_settings.display_device = "sRGB"
    scene.view_settings.view_transform = "Raw"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    world = bpy.data.worlds.new("black")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
    scene.world = world

    # The surface, at twice the pixel resolution, one world unit a pixel.
    n = 2 * size + 1
    half = size / 2
    xs = np.linspace(-half, half, n)
    gx, gy = np.meshgrid(xs, xs)
    gz = surface(gx, gy)[0]
    verts = np.stack([gx, gy, gz], axis=-1).reshape(-1, 3)
    idx = np.arange(n * n).reshape(n, n)
    quads = np.stack([idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]], axis=-1).reshape(-1, 4)
    mesh = bpy.data.meshes.new("surface")
    mesh.from_pydata(verts.tolist(), [], quads.tolist())
    mesh.shade_smooth()
    obj = bpy.data.objects.new("surface", mesh)
    scene.collection.objects.link(obj)
    material = bpy.data.materials.new("rough")
    material.use_nodes = True
    nodes = material.node_tree.nodes
    nodes.clear()
    diffuse = nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = (ALBEDO, ALBEDO, ALBEDO, 1.0)
    diffuse.inputs["Roughness"].default_value = ROUGHNESS
    output = nodes.new("ShaderNodeOutputMaterial")
    material.node_tree.links.new(diffuse.outputs["BSDF"], output.inputs["Surface"])
    mesh.materials.append(material)

    camera_data = bpy.data.cameras.new("camera")
    camera_data.type = "ORTHO"
    camera_data.ortho_scale = float(size)
    camera_data.clip_end = 1000.0
    camera = bpy.data.objects.new("camera", camera_data)
    camera.location = (0.0, 0.0, 200.0)  # looking down -z, +y up in the image
    scene.collection.objects.link(camera)
    scene.camera = camera

    sun_data = bpy.data.lights.new("sun", type="SUN")
    sun_data.energy = np.pi  # a white Lambertian plane facing it would read 1
    sun_data.angle = 0.0
    sun = bpy.data.objects.new("sun", sun_data)
    scene.collection.objects.link(sun)
    return scene, sun


def render_scene(name: str, folder: Path, size: int = SIZE, threads: int = 1) -> dict:
    """Render one scene of :data:`SCENES` into ``folder``; returns its parameters and timing."""
    import bpy
    from mathutils import Vector

    from photostereo.io import read_image, write_diligent, write_json, write_npy

    surface = SCENES[name]
    lights = gi_lights()
    scene, sun = _build_scene(bpy, surface, size, threads)
    folder.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    images = []
    for k, direction in enumerate(lights):
        # A sun shines along its local -z: point its +z at the light.
        sun.rotation_mode = "QUATERNION"
        sun.rotation_quaternion = Vector(direction.tolist()).to_track_quat("Z", "Y")
        scene.render.filepath = str(folder / f"render_{k:03d}.png")
        bpy.ops.render.render(write_still=True)
        images.append(read_image(folder / f"render_{k:03d}.png"))
        (folder / f"render_{k:03d}.png").unlink()
    seconds = time.perf_counter() - start
    raw = np.stack([im if im.ndim == 3 else im[..., None] for im in images])
    height, normals = truth(surface, size)
    write_diligent(folder, raw, lights, np.ones((len(lights), 1)), np.ones((size, size), bool))
    params = {"scene": name, "size": size, "albedo": ALBEDO, "roughness_fujii_r": ROUGHNESS,
              "samples": SAMPLES, "diffuse_bounces": DIFFUSE_BOUNCES, "lights": len(lights),
              "renderer": f"Blender {bpy.app.version_string} Cycles (CPU, {threads} thread(s))",
              "render_seconds": round(seconds, 1)}
    write_npy(folder / "truth" / "normals.npy", normals.astype(np.float32))
    write_npy(folder / "truth" / "height.npy", height.astype(np.float32))
    write_json(folder / "truth" / "scene.json", params)
    return params


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="tests/data/gi", help="folder for the scene folders (default: %(default)s)")
    parser.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    parser.add_argument("--threads", type=int, default=1, help="Cycles CPU threads (default: %(default)s)")
    args = parser.parse_args(argv)
    for name in args.scenes:
        print(json.dumps(render_scene(name, Path(args.out) / name, threads=args.threads)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
