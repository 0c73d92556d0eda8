"""A user's mesh, end to end: prop, synthesised grasps, task, constant-force baseline, video.

``grab-suite compose MESH`` runs :func:`compose_mesh`: the mesh becomes a
:class:`~grab_suite.entities.MeshProp` (decomposed into convex pieces if it
is not convex), grasps are synthesised and transferred for it
(``synthesize_for_prop``, cached), the task is built with
:func:`~grab_suite.tasks.make_task`, and every usable episode is replayed
holding its initial joint forces (the thesis's constant-force baseline,
Sec. 4.2). The results go to ``compose.json`` and a short video of the
longest-held episode.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from dm_control import composer
from tqdm import tqdm

from grab_suite import fileio
from grab_suite.data.episode import INTENTS
from grab_suite.entities import Decomposition, MeshProp
from grab_suite.synthesis import DEFAULT_PROP_SUBJECTS

__all__ = ["compose_mesh"]


def compose_mesh(
    path: str | os.PathLike[str],
    *,
    scale: float = 1.0,
    mass: float | None = None,
    name: str | None = None,
    out: str | os.PathLike[str] = "reports/compose",
    subjects: int = DEFAULT_PROP_SUBJECTS,
    intents: Sequence[str] = INTENTS,
    workers: int = 1,
    decomposition: Decomposition = Decomposition(),
    video: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Builds a task around a mesh file and runs the constant-force baseline on it.

    Args:
      path: The mesh file (anything trimesh reads).
      scale: Multiplies the vertices to give metres.
      mass: The object's mass in kg (None: PLA's density times the volume).
      name: The task's object name (default: the file's stem).
      out: Folder for ``compose.json`` and the video.
      subjects: Synthetic subjects; each makes one attempt per intent.
      intents: GRAB intents to synthesise.
      workers: Processes for synthesis and transfer.
      decomposition: CoACD settings for a non-convex mesh.
      video: Write ``<name>.mp4`` of the longest-held episode.
      progress: Show progress bars.

    Returns:
      The report written to ``compose.json``.

    Raises:
      FileNotFoundError, ValueError: as ``MeshProp.from_file`` and
        ``make_task`` (a mesh no synthesised grasp holds names each
        attempt's failure).
    """
    from grab_suite.tasks import make_task

    t0 = time.perf_counter()
    kwargs: dict[str, Any] = {"scale": scale, "mass": mass, "decomposition": decomposition}
    if name is not None:
        kwargs["name"] = name
    prop = MeshProp.from_file(path, **kwargs)
    built = time.perf_counter()
    attempts = subjects * len(tuple(intents))
    task = make_task(
        prop,
        synthesis={
            "n_subjects": subjects,
            "intents": tuple(intents),
            "workers": workers,
            "progress": progress,
        },
    )
    synthesised = time.perf_counter()
    env = composer.Environment(task, random_state=0, strip_singleton_obs_buffer_dim=True)
    records = []
    for episode in tqdm(task.episodes, desc="baseline", unit="ep", disable=not progress):
        task.select_episode(episode.id)
        timestep = env.reset()
        while not timestep.last():
            timestep = env.step(task.initial_joint_forces)
        metrics = task.episode_metrics
        records.append(
            {
                "episode_id": episode.id,
                "subject": episode.subject,
                "intent": episode.intent,
                "grasp_type": episode.metadata.get("grasp_type"),
                "stable_duration_s": float(metrics["stable_duration_s"]),
                "relative_duration": float(metrics["relative_duration"]),
                "held_to_end": bool(metrics["held_to_end"]),
                "mean_grip_force_N": float(metrics["mean_grip_force_N"]),
            }
        )
    os.makedirs(out, exist_ok=True)
    video_path = None
    if video and records:
        from grab_suite import rendering

        longest = max(records, key=lambda r: r["stable_duration_s"])["episode_id"]
        frames = rendering.render_episode(env, episode_id=longest)
        video_path = os.path.join(os.fspath(out), f"{prop.mjcf_model.model}.mp4")
        rendering.write_video(frames, video_path)
    env.close()
    durations = [r["stable_duration_s"] for r in records]
    extents = prop.trimesh.extents
    report = {
        "mesh": os.path.abspath(os.fspath(path)),
        "name": prop.mjcf_model.model,
        "scale": scale,
        "mass_kg": prop.mass,
        "extents_m": [float(x) for x in extents],
        "convexity": prop.convexity,
        "pieces": len(prop.collision_geoms),
        "repair": prop.repair,
        "attempts": attempts,
        "usable": len(records),
        "mean_stable_duration_s": float(np.mean(durations)) if durations else None,
        "held_to_end": int(sum(r["held_to_end"] for r in records)),
        "episodes": records,
        "video": video_path,
        "seconds": {
            "prop": built - t0,
            "synthesis_and_transfer": synthesised - built,
            "baseline_and_video": time.perf_counter() - synthesised,
        },
    }
    fileio.write_json(os.path.join(os.fspath(out), "compose.json"), report)
    return report
