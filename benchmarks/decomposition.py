"""Cost of non-convex meshes: CoACD decomposition, a cache hit, and env.step against pieces.

Run: python benchmarks/decomposition.py [--mesh FILE --scale S ...] [--steps 300]

For each mesh (default: a mug made of trimesh primitives, so that the script
runs anywhere): the time to decompose it with the default CoACD settings into
a fresh cache, and the time to build the same prop again from the cache. Then
the cost of a slip-aware and a plain env.step of a task holding that mesh
decomposed into 1 (its convex hull), 8 and 32 pieces, each measured side by
side in this one run and given as a ratio to the 1-piece step. The tasks hold
a stand-in grasp (a still wrist; ``grab_suite.tasks.stand_in_episode``) with
constant joint forces, so that only the object's geometry differs.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings

import numpy as np
import trimesh

from grab_suite.entities import Decomposition, MeshProp


def _mug() -> trimesh.Trimesh:
    wall = trimesh.creation.annulus(r_min=0.035, r_max=0.04, height=0.09, sections=48)
    base = trimesh.creation.cylinder(radius=0.0349, height=0.008, sections=47)
    base.apply_translation([0, 0, -0.041])
    handle = trimesh.creation.torus(
        major_radius=0.022, minor_radius=0.006, major_sections=32, minor_sections=12
    )
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation([0.0605, 0, 0])
    return trimesh.util.concatenate([wall, base, handle])


def _step_seconds(prop: MeshProp, steps: int, repeats: int) -> dict[str, float]:
    """Best-of-``repeats`` seconds per env.step, slip-aware and plain, under constant forces."""
    from dm_control import composer
    from grab_suite.tasks import make_task, stand_in_episode

    episode = stand_in_episode(prop, duration=(steps + 1) * 0.01 + 0.1)
    out = {}
    for name, preset in (("slip", "full"), ("noslip", "no_slip")):
        task = make_task(prop, episodes=[episode], observation_settings=preset)
        env = composer.Environment(task, random_state=0, strip_singleton_obs_buffer_dim=True)
        best = np.inf
        for _ in range(repeats):
            env.reset()
            action = task.initial_joint_forces
            t0 = time.perf_counter()
            for _ in range(steps):
                if env.step(action).last():
                    env.reset()
            best = min(best, (time.perf_counter() - t0) / steps)
        env.close()
        prop.detach()
        out[name] = best
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", nargs="*", default=[], help="mesh files (default: a mug)")
    parser.add_argument("--scale", nargs="*", type=float, default=[], help="one per --mesh")
    parser.add_argument("--steps", type=int, default=300, help="env steps per timed run")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    meshes = []
    with tempfile.TemporaryDirectory() as tmp:
        if not args.mesh:
            path = os.path.join(tmp, "mug.ply")
            _mug().export(path)
            meshes.append((path, 1.0))
        scales = args.scale or [1.0] * len(args.mesh)
        meshes += list(zip(args.mesh, scales))
        os.environ["GRAB_SUITE_CACHE"] = os.path.join(tmp, "cache")
        print("| mesh | convexity | pieces | decomposition (s) | cache hit (s) |")
        print("|---|---|---|---|---|")
        for path, scale in meshes:
            t0 = time.perf_counter()
            prop = MeshProp.from_file(path, scale=scale)
            fresh = time.perf_counter() - t0
            t0 = time.perf_counter()
            MeshProp.from_file(path, scale=scale)
            hit = time.perf_counter() - t0
            name = os.path.basename(path)
            print(
                f"| {name} | {prop.convexity:.3f} | {len(prop.collision_geoms)} | "
                f"{fresh:.2f} | {hit:.3f} |"
            )
        path, scale = meshes[0]
        print(f"\nenv.step of a task holding {os.path.basename(path)}, by collision pieces")
        print("| pieces | slip-aware step (ms) | ratio | plain step (ms) | ratio |")
        print("|---|---|---|---|---|")
        base = None
        for cap in (1, 8, 32):
            if cap == 1:
                hull = trimesh.load(path, force="mesh").convex_hull
                prop = MeshProp(hull.apply_scale(scale), name="hull")
            else:
                prop = MeshProp.from_file(
                    path,
                    scale=scale,
                    decomposition=Decomposition(threshold=0.01, max_pieces=cap),
                )
            seconds = _step_seconds(prop, args.steps, args.repeats)
            base = base or seconds
            print(
                f"| {len(prop.collision_geoms)} | {1e3 * seconds['slip']:.2f} | "
                f"{seconds['slip'] / base['slip']:.2f} | {1e3 * seconds['noslip']:.2f} | "
                f"{seconds['noslip'] / base['noslip']:.2f} |"
            )


if __name__ == "__main__":
    main()
