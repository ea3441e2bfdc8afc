"""`make demo`: the main job on a small CPU default.

Runs what the pipeline has so far: contact splats of a scripted contact sequence (a tool presses
on a table, slides, and a second contact appears and fades), written as a PNG strip and a GIF
under ``runs/demo/``. Later stages (data, tokenizer, world model, planner) join this job as they
land.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import chronodreamer_jax  # noqa: F401  (sets the CPU XLA flag before jax starts)
import jax
import jax.numpy as jnp
import numpy as np

from chronodreamer_jax import viz
from chronodreamer_jax.splat import Camera, SplatConfig, camera_from_mujoco, render_contact_splat


def scripted_contacts(num_frames: int, max_contacts: int = 4):
    """A press-slide-release sequence on the table plane z = 0: ``(T, N, 3)`` points and forces."""
    t = np.linspace(0.0, 1.0, num_frames)
    points = np.zeros((num_frames, max_contacts, 3), np.float32)
    forces = np.zeros((num_frames, max_contacts, 3), np.float32)
    valid = np.zeros((num_frames, max_contacts), bool)
    press = np.clip(np.sin(np.pi * t), 0, None)  # normal force ramps up then down
    for i in range(num_frames):
        x = -0.08 + 0.16 * t[i]  # the tool slides along +x
        for j, dy in enumerate((-0.012, 0.012)):  # two contact points under the tool
            points[i, j] = (x, dy, 0.0)
            # Normal force up from the table plus friction against the sliding direction.
            forces[i, j] = (-4.0 * press[i] * (0.2 < t[i] < 0.8), 0.0, 14.0 * press[i])
            valid[i, j] = press[i] > 0.05
        # A second object is knocked sideways in the second half: a contact that grows and fades.
        if t[i] > 0.45:
            k = (t[i] - 0.45) / 0.55
            points[i, 2] = (0.06, 0.07, 0.03)
            forces[i, 2] = (0.0, 20.0 * np.sin(np.pi * k), 2.0)
            valid[i, 2] = True
    return points, forces, valid


def demo_camera(height: int, width: int) -> Camera:
    """An ego-like camera 0.35 m above the table looking down and forward at the contacts."""
    eye = np.array([-0.25, 0.0, 0.30])
    target = np.array([0.0, 0.0, 0.0])
    back = eye - target
    back /= np.linalg.norm(back)  # MuJoCo camera z (looks along -z)
    right = np.cross(np.array([0.0, 0.0, 1.0]), back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    xmat = np.stack([right, up, back], axis=1)
    return camera_from_mujoco(eye, xmat, 60.0, height, width)


def run_splat_demo(out_dir: str, num_frames: int = 12, size: int = 96) -> dict:
    cfg = SplatConfig(height=size, width=size, m_max=20.0, r_min=1.5, r_max=5.0)
    points, forces, valid = scripted_contacts(num_frames)
    cam = demo_camera(size, size)
    cams = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (num_frames,) + x.shape), cam)
    start = time.perf_counter()
    frames = np.asarray(render_contact_splat(points, forces, valid, cams, cfg))
    seconds = time.perf_counter() - start
    strip = viz.image_grid([list(frames)])
    png = viz.save_png(os.path.join(out_dir, "contact_splats.png"), strip)
    gif = viz.save_gif(os.path.join(out_dir, "contact_splats.gif"), frames, fps=6)
    lit = (frames.max(-1) > 0).mean(axis=(1, 2))
    return dict(png=png, gif=gif, frames=num_frames, image=[size, size], seconds_incl_compile=seconds,
                lit_fraction_per_frame=[round(float(x), 4) for x in lit])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/demo", help="run folder")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    summary = {"splats": run_splat_demo(args.out)}
    path = os.path.join(args.out, "summary.json")
    with open(path, "w") as fh:
        json.dump(summary, fh, indent=2)
    print(f"contact splats: {summary['splats']['png']} and {summary['splats']['gif']}")
    print(f"summary: {path}")
    return summary


if __name__ == "__main__":
    main()
