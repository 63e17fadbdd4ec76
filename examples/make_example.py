"""Regenerate the bundled example stack ``examples/rough_bumpy_sphere``.

A bumpy sphere of rough plaster-like material (qualitative Oren-Nayar,
sigma = 0.5 rad) with a textured RGB albedo, 40 lights in a DiLiGenT-like grid
with unequal RGB intensities, attached and cast shadows, 0.1% noise, 16-bit PNG.

    python examples/make_example.py
"""

from pathlib import Path

import numpy as np

from photostereo import synthetic as sy
from photostereo.conventions import gradients_to_normals, normals_to_gradients

HERE = Path(__file__).resolve().parent
SIGMA = 0.5


def bumpy_sphere(shape=(112, 112)) -> sy.Surface:
    base = sy.sphere(shape)
    bumps = sy.bumps(shape, count=14, amplitude=2.5, width=5.0, seed=7, mask=base.mask)
    p0, q0 = normals_to_gradients(base.normals)
    p1, q1 = normals_to_gradients(bumps.normals)
    normals = gradients_to_normals(p0 + p1, q0 + q1)
    normals[~base.mask] = np.nan
    return sy.Surface(height=base.height + bumps.height, normals=normals, mask=base.mask)


def main(folder: Path = HERE / "rough_bumpy_sphere") -> None:
    surface = bumpy_sphere()
    lights = sy.grid_lights(cols=8, rows=5, max_polar_deg=45.0)
    rng = np.random.default_rng(11)
    intensities = rng.uniform(0.6, 1.0, (len(lights), 1)) * np.array([[1.0, 0.9, 0.75]])
    scene = sy.render(surface, lights, model="oren-nayar", roughness=SIGMA,
                      albedo=sy.textured_albedo(surface.mask.shape, 3, seed=5, low=0.45, high=0.85),
                      intensities=intensities, shadows="cast", noise=0.001, bit_depth=16, seed=3)
    sy.write_scene(scene, folder)
    print(f"wrote {folder}")


if __name__ == "__main__":
    main()
