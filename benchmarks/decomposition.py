"""Cost of non-convex meshes: CoACD decomposition, a cache hit, and env.step against pieces.

Run: python benchmarks/decomposition.py [--mesh FILE --scale S ...] [--steps 300]

For each mesh (default: a mug made of trimesh primitives, so that the script
runs anywhere): the time to decompose it with the default CoACD settings into
a fresh cache, and the time to build the same prop again from the cache. Then
the cost of a slip-aware and a plain env.step of a task holding that mesh
decomposed into 1 (its convex hull), 8 and 32 pieces, measured side by side
in this one run (round-robin, best of the repeats) and given as a ratio to
the 1-piece step. The tasks hold
a stand-in grasp (a still wrist; ``grab_suite.tasks.stand_in_episode``) with
constant joint forces, so that only the object's geometry differs.
"""

from __future__ import annotations

import argparse
import functools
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


def _stepper(make_prop, steps: int):
    """A timer of slip-aware and plain env.steps of tasks holding props from ``make_prop()``."""
    from dm_control import composer
    from grab_suite.tasks import make_task, stand_in_episode

    episode = stand_in_episode(make_prop(), duration=(steps + 1) * 0.01 + 0.1)
    envs = {}
    for name, preset in (("slip", "full"), ("noslip", "no_slip")):
        task = make_task(make_prop(), episodes=[episode], observation_settings=preset)
        envs[name] = composer.Environment(task, random_state=0, strip_singleton_obs_buffer_dim=True)

    def run(name: str) -> float:
        env = envs[name]
        env.reset()
        action = env.task.initial_joint_forces
        t0 = time.perf_counter()
        for _ in range(steps):
            if env.step(action).last():
                env.reset()
        return (time.perf_counter() - t0) / steps

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", nargs="*", default=[], help="mesh files (default: a mug)")
    parser.add_argument("--scale", nargs="*", type=float, default=[], help="one per --mesh")
    parser.add_argument("--steps", type=int, default=300, help="env steps per timed run")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    user_cache = os.environ.get("GRAB_SUITE_CACHE")
    with tempfile.TemporaryDirectory() as tmp:
        meshes = []
        if not args.mesh:
            path = os.path.join(tmp, "mug.ply")
            _mug().export(path)
            meshes.append((path, 1.0))
        scales = args.scale or [1.0] * len(args.mesh)
        meshes += list(zip(args.mesh, scales))
        # Decomposition into a fresh cache, then the same prop from that cache.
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
            print(
                f"| {os.path.basename(path)} | {prop.convexity:.3f} | "
                f"{len(prop.collision_geoms)} | {fresh:.2f} | {hit:.3f} |"
            )
        # The step cost by pieces: the first mesh as its hull, and capped at 8 and 32
        # pieces (a low concavity threshold, so that CoACD reaches the cap). These
        # decompositions go to the usual cache, so that a second run only times steps.
        if user_cache is None:
            del os.environ["GRAB_SUITE_CACHE"]
        else:
            os.environ["GRAB_SUITE_CACHE"] = user_cache
        path, scale = meshes[0]
        hull = trimesh.load(path, force="mesh").convex_hull
        hull.apply_scale(scale)
        makers = {
            1: lambda: MeshProp(hull, name="hull"),
            **{
                cap: functools.partial(
                    MeshProp.from_file,
                    path,
                    scale=scale,
                    decomposition=Decomposition(threshold=0.02, max_pieces=cap),
                )
                for cap in (8, 32)
            },
        }
        pieces = {cap: len(make().collision_geoms) for cap, make in makers.items()}
        timers = {cap: _stepper(make, args.steps) for cap, make in makers.items()}
        # Round-robin repeats, so that any load on the machine falls on all alike.
        best = {(cap, kind): np.inf for cap in timers for kind in ("slip", "noslip")}
        for _ in range(args.repeats):
            for cap, run in timers.items():
                for kind in ("slip", "noslip"):
                    best[cap, kind] = min(best[cap, kind], run(kind))
        print(f"\nenv.step of a task holding {os.path.basename(path)}, by collision pieces")
        print("| pieces | slip-aware step (ms) | ratio | plain step (ms) | ratio |")
        print("|---|---|---|---|---|")
        for cap in timers:
            slip, plain = best[cap, "slip"], best[cap, "noslip"]
            print(
                f"| {pieces[cap]} | {1e3 * slip:.2f} | {slip / best[1, 'slip']:.2f} | "
                f"{1e3 * plain:.2f} | {plain / best[1, 'noslip']:.2f} |"
            )


if __name__ == "__main__":
    main()
