"""How closely the batched backend follows the CPU suite on the same episodes and actions.

``cpu_agreement`` replays every episode of some groups twice, with the same
seeded residual actions: once in the CPU suite (``suite.load`` with the
group's episodes, one episode at a time) and once in a ``BatchedGraspEnv``
(all of a group's episodes as its worlds, started together). It compares
each observation group by group, the step each episode ends on, and the
episode metrics. The two are not bit for bit alike: Warp computes in float32
(the CPU suite in float64), and contact dynamics amplify round-off, so the
errors are reported as distributions (docs/batched.md states the tolerances
the tests hold them to).

``cpu_baseline_ends`` measures how sensitive those ends are in C MuJoCo
itself: it replays the baseline (the initial joint forces held) with and
without a tiny Gaussian joint force at every physics step, the size of the
round-off a float32 solver makes, and gives the step each episode ends on; or
with the state rounded to float32 after every step, as a float32 engine stores it.

``state_errors`` looks at where the two part within one step: at states of a
C MuJoCo baseline replay it runs one forward pass in each and compares their
contacts and accelerations, beside the error that rounding the same state to
float32 makes in C MuJoCo alone. ``contact_depths`` compares both engines'
capsule contact distances at those states with the exact signed distance.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import mujoco
import numpy as np
from tqdm import tqdm

from grab_suite.batched.groups import GraspGroup, observation_slices
from grab_suite.observables import presets as obs_presets

__all__ = [
    "Agreement",
    "ContactDepths",
    "StateErrors",
    "contact_depths",
    "cpu_agreement",
    "cpu_baseline_ends",
    "state_errors",
]


@dataclasses.dataclass(frozen=True)
class Agreement:
    """The comparison of ``cpu_agreement``.

    Attributes:
      episode_ids: The episodes compared.
      cpu_steps, batched_steps: (E,) the control step each episode ended on.
      errors: Per observation group, the absolute errors of every compared
        value (steps up to the earlier of the two ends).
      early_errors: The same over the first ``early_steps`` control steps.
      early_steps: How many steps ``early_errors`` covers.
      cpu_metrics, batched_metrics: Each episode's ``episode_metrics``.
      slip_predictions: The compared slip predictions (CPU, batched), each
        (K,) normalised times; None without them.
      horizon_s: The slip horizon (s) the times are normalised by.
    """

    episode_ids: tuple[str, ...]
    cpu_steps: np.ndarray
    batched_steps: np.ndarray
    errors: Mapping[str, np.ndarray]
    early_errors: Mapping[str, np.ndarray]
    early_steps: int
    cpu_metrics: tuple[dict, ...]
    batched_metrics: tuple[dict, ...]
    slip_predictions: tuple[np.ndarray, np.ndarray] | None = None
    horizon_s: float = 0.1

    @property
    def slip_agreement(self) -> float:
        """Share of compared segment-steps where both predict slip within the horizon, or neither.

        NaN for a preset without the slip prediction.
        """
        pairs = self.slip_predictions
        if pairs is None or not len(pairs[0]):
            return math.nan
        return float(np.mean((pairs[0] < 1.0) == (pairs[1] < 1.0)))

    @property
    def termination_agreement(self) -> float:
        """Share of episodes that end on the same control step."""
        return float(np.mean(self.cpu_steps == self.batched_steps))

    def summary(self) -> dict[str, float]:
        """The figures a report gives (errors as 99th percentiles and maxima)."""
        out: dict[str, float] = {
            "episodes": float(len(self.episode_ids)),
            "termination_agreement": self.termination_agreement,
        }
        for name, values in self.errors.items():
            out[f"{name}_p99"] = float(np.percentile(values, 99)) if len(values) else 0.0
            out[f"{name}_max"] = float(values.max()) if len(values) else 0.0
        same = self.cpu_steps == self.batched_steps
        never = [not b for b in self.batched_metrics]
        if any(never):
            out["episodes_never_ended"] = float(sum(never))
        durations = [
            abs(a["stable_duration_s"] - b["stable_duration_s"])
            for a, b, s in zip(self.cpu_metrics, self.batched_metrics, same)
            if s
        ]
        out["duration_error_s_max"] = float(max(durations, default=0.0))
        relative = [
            abs(a["mean_grip_force_N"] - b["mean_grip_force_N"]) / a["mean_grip_force_N"]
            for a, b in zip(self.cpu_metrics, self.batched_metrics)
            if b and a["mean_grip_force_N"] > 1.0
        ]
        out["grip_force_relative_error_median"] = float(np.median(relative)) if relative else 0.0
        out["grip_force_relative_error_max"] = float(max(relative, default=0.0))
        if self.slip_predictions is not None:
            cpu, batched = self.slip_predictions
            out["slip_agreement"] = self.slip_agreement
            both = (cpu < 1.0) & (batched < 1.0)
            out["slip_time_error_s_mean"] = (
                float(np.mean(np.abs(cpu[both] - batched[both]))) * self.horizon_s
                if both.any()
                else 0.0
            )
        return out


def cpu_agreement(
    groups: Sequence[GraspGroup],
    *,
    action_std: float = 0.02,
    seed: int = 0,
    early_steps: int = 10,
    device: str = "cpu",
) -> Agreement:
    """Replays the groups' episodes in both backends and compares them (module docstring).

    Args:
      groups: Groups of one named task (``grasp_groups``).
      action_std: Standard deviation of the Gaussian residual actions (N*m).
      seed: Seeds the actions.
      early_steps: Steps ``Agreement.early_errors`` covers.
      device: The Warp device.
    """
    from grab_suite import suite
    from grab_suite.batched.env import BatchedGraspEnv

    rng = np.random.default_rng(seed)
    ids, cpu_steps, batched_steps, cpu_metrics, batched_metrics = [], [], [], [], []
    errors: dict[str, list[np.ndarray]] = {}
    early: dict[str, list[np.ndarray]] = {}
    slip_cpu: list[np.ndarray] = []
    slip_batched: list[np.ndarray] = []
    for group in groups:
        settings = group.observation_settings
        slices = observation_slices(settings)
        kwargs = dict(group.task_kwargs, episodes=list(group.episodes), random=0)
        cpu = suite.load(group.key[1], group.task, task_kwargs=kwargs)
        references = []
        for episode_id in group.episode_ids:
            cpu.task.select_episode(episode_id)
            step = cpu.reset()
            observations = [obs_presets.flatten(step.observation, settings)]
            actions = []
            while not step.last():
                actions.append(rng.normal(0.0, action_std, cpu.action_spec().shape))
                step = cpu.step(actions[-1])
                observations.append(obs_presets.flatten(step.observation, settings))
            references.append((np.array(observations), np.array(actions)))
            cpu_metrics.append(dict(cpu.task.episode_metrics))
        worlds = len(group)
        env = BatchedGraspEnv(group, worlds, device=device)
        first = env.reset(np.arange(worlds)).cpu().numpy()
        seen = [[first[w]] for w in range(worlds)]
        ended_at: list[int | None] = [None] * worlds
        metrics: list[dict | None] = [None] * worlds
        longest = max(len(actions) for _, actions in references)
        for k in range(2 * longest + 10):  # a world that outlasts its CPU episode, then ends
            action = np.zeros((worlds, env.action_size), dtype=np.float32)
            for w, (_, actions) in enumerate(references):
                if ended_at[w] is None and k < len(actions):
                    action[w] = actions[k]
            result = env.step(action)
            final = result.final_observation.cpu().numpy()
            ended = result.ended.cpu().numpy()
            for w in range(worlds):
                if ended_at[w] is None:
                    seen[w].append(final[w])
                    if ended[w]:
                        ended_at[w] = k + 1
            for entry in result.metrics:
                if metrics[entry["world"]] is None:
                    metrics[entry["world"]] = entry
            if all(e is not None for e in ended_at):
                break
        for w, (observations, actions) in enumerate(references):
            n = min(len(seen[w]), len(observations))
            difference = np.abs(np.array(seen[w][:n]) - observations[:n])
            if "slip_prediction" in slices:
                columns = slices["slip_prediction"]
                slip_cpu.append(observations[:n, columns].ravel())
                slip_batched.append(np.array(seen[w][:n])[:, columns].ravel())
            for name, columns in slices.items():
                errors.setdefault(name, []).append(difference[:, columns].ravel())
                early.setdefault(name, []).append(difference[: early_steps + 1, columns].ravel())
            ids.append(group.episode_ids[w])
            cpu_steps.append(len(actions))
            batched_steps.append(ended_at[w] if ended_at[w] is not None else -1)
            batched_metrics.append(metrics[w] or {})  # {}: did not end (never seen so far)
    return Agreement(
        episode_ids=tuple(ids),
        cpu_steps=np.array(cpu_steps),
        batched_steps=np.array(batched_steps),
        errors={k: np.concatenate(v) for k, v in errors.items()},
        early_errors={k: np.concatenate(v) for k, v in early.items()},
        early_steps=early_steps,
        cpu_metrics=tuple(cpu_metrics),
        batched_metrics=tuple(batched_metrics),
        slip_predictions=(
            (np.concatenate(slip_cpu), np.concatenate(slip_batched)) if slip_cpu else None
        ),
        horizon_s=groups[0].config.slip_horizon * groups[0].model.opt.timestep,
    )


# What a float32 engine stores of a world between physics steps.
_FLOAT32_STATE = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "mocap_pos", "mocap_quat")


def _round_to_float32(data: mujoco.MjData) -> None:
    for name in _FLOAT32_STATE:
        values = getattr(data, name)
        values[:] = values.astype(np.float32)


def _baseline_start(group: GraspGroup, e: int, *, float32_state: bool = False) -> mujoco.MjData:
    """Episode ``e``'s reset state as the CPU task leaves it, its initial joint forces applied."""
    model, layout = group.model, group.layout
    start = group.starts[e]
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:], data.ctrl[:] = start.qpos, start.qvel, start.ctrl
    if model.na:
        data.act[:] = start.act
    data.mocap_pos[:], data.mocap_quat[:] = start.mocap_pos, start.mocap_quat
    if float32_state:
        _round_to_float32(data)
    flags = model.opt.disableflags
    model.opt.disableflags = flags | int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
    try:  # dm_control's reset forward pass runs with actuation disabled
        mujoco.mj_forward(model, data)
    finally:
        model.opt.disableflags = flags
    limits = layout.force_limits
    data.ctrl[layout.actuator_ids] = np.clip(start.joint_forces, -limits, limits)
    if float32_state:
        _round_to_float32(data)
    return data


def _baseline_substep(
    group: GraspGroup, e: int, data: mujoco.MjData, sample: int, *, float32_state: bool = False
) -> int:
    """One physics step of the baseline replay (wrist at its next sample); the new sample."""
    start, layout = group.starts[e], group.layout
    sample = min(sample + 1, len(start.wrist_positions) - 1)
    data.mocap_pos[layout.mocap_id] = start.wrist_positions[sample]
    data.mocap_quat[layout.mocap_id] = start.wrist_quaternions[sample]
    mujoco.mj_step2(group.model, data)
    if float32_state:  # the next position stage starts from the stored state
        _round_to_float32(data)
    mujoco.mj_step1(group.model, data)
    return sample


def cpu_baseline_ends(
    group: GraspGroup, *, force_std: float = 0.0, seed: int = 0, float32_state: bool = False
) -> np.ndarray:
    """(E,) the control step each of the group's episodes ends on in C MuJoCo, under the baseline.

    The episodes are replayed on the group's compiled model from their reset
    states, as the CPU suite steps them (the wrist target at its trajectory's
    next sample before every physics step, ``mj_step2`` then ``mj_step1``),
    with the initial joint forces held: the baseline, which residual actions
    of zero give. With ``force_std`` > 0 every physics step adds a Gaussian
    generalised force of that standard deviation (N*m on the hinges, N
    and N*m on the free joints) to every degree of freedom
    (``qfrc_applied``), seeded by ``seed``. With ``float32_state`` the state
    (positions, velocities, controls, the solver's warm start and the wrist
    target) is rounded to float32 at the reset and after every physics step,
    as an engine that stores it in float32 keeps it, while every step still
    computes in float64. Without either the ends are the CPU suite's (tested).
    """
    if force_std < 0 or not math.isfinite(force_std):
        raise ValueError(f"force_std must be finite and >= 0, got {force_std!r}")
    model, layout = group.model, group.layout
    rng = np.random.default_rng(seed)
    loss = group.grasp_loss
    ends = []
    for e, start in enumerate(group.starts):
        data = _baseline_start(group, e, float32_state=float32_state)
        sample, steps = 0, 0
        while True:
            for _ in range(group.control_substeps):
                if force_std > 0:
                    data.qfrc_applied[:] = rng.normal(0.0, force_std, model.nv)
                sample = _baseline_substep(group, e, data, sample, float32_state=float32_state)
            steps += 1
            wrist_mat = data.xmat[layout.wrist_body_id].reshape(3, 3)
            offset = data.xpos[layout.object_body_id] - data.xpos[layout.wrist_body_id]
            rel_mat = wrist_mat.T @ data.xmat[layout.object_body_id].reshape(3, 3)
            displacement = float(np.linalg.norm(wrist_mat.T @ offset - start.initial_rel_pos))
            cosine = (np.trace(start.initial_rel_mat.T @ rel_mat) - 1.0) / 2.0
            if loss.is_lost(displacement, math.acos(float(np.clip(cosine, -1.0, 1.0)))):
                break
            if data.time >= start.duration - 1e-9:
                break
        ends.append(steps)
    return np.array(ends)


@dataclasses.dataclass(frozen=True)
class StateErrors:
    """The comparison of ``state_errors``: one forward pass in each engine at the same states.

    Attributes:
      steps: (S,) the physics steps of the baseline replay compared at.
      contacts_equal: (S,) whether both found the same number of contacts for
        every geom pair (Warp's constraint contacts; its collision-sensor ones aside).
      dist_error: (S,) the largest difference of a pair's contact distances (m),
        sorted, over the pairs with equal counts.
      normal_error: (S,) the largest difference of a pair's deepest contact's
        normal (the norm of the unit vectors' difference, about its angle in rad).
      qacc_error: (S,) max |qacc| difference of Warp's forward pass from C's.
      qacc_float32_error: (S,) the same for C MuJoCo itself at the state
        rounded to float32: the part of the error that rounding alone makes.
      qacc_scale: (S,) max |qacc| of C's forward pass.
    """

    steps: np.ndarray
    contacts_equal: np.ndarray
    dist_error: np.ndarray
    normal_error: np.ndarray
    qacc_error: np.ndarray
    qacc_float32_error: np.ndarray
    qacc_scale: np.ndarray


_STATE = ("qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "qacc_warmstart")


def _copy_state(model: mujoco.MjModel, data: mujoco.MjData, dtype: type) -> mujoco.MjData:
    copy = mujoco.MjData(model)
    copy.time = data.time
    for name in _STATE:
        getattr(copy, name)[:] = getattr(data, name).astype(dtype)
    return copy


def _by_pair(geoms: np.ndarray, dists: np.ndarray, normals: np.ndarray) -> dict:
    """Each geom pair's contacts as (distance, normal), nearest first."""
    pairs: dict[tuple[int, int], list[tuple[float, np.ndarray]]] = {}
    for geom, dist, normal in zip(geoms, dists, normals):
        key = (int(min(geom)), int(max(geom)))
        pairs.setdefault(key, []).append((float(dist), np.asarray(normal, dtype=float)))
    for contacts in pairs.values():
        contacts.sort(key=lambda contact: contact[0])
    return pairs


@dataclasses.dataclass(frozen=True)
class _ComparedState:
    """One state of a C baseline replay after a forward pass in each engine."""

    step: int
    data: mujoco.MjData  # the replay's own (not to be changed)
    reference: mujoco.MjData  # C MuJoCo's forward pass, on a copy
    warp: Any  # the one-world mujoco_warp Data after its forward pass
    warp_geoms: np.ndarray  # Warp's constraint contacts (collision-sensor ones left out)
    warp_dists: np.ndarray
    warp_normals: np.ndarray


def _compared_states(
    group: GraspGroup, episode: int, steps: int, every: int
) -> Iterator[_ComparedState]:
    """Every ``every``-th of ``steps`` states of a C baseline replay, after both forward passes."""
    import mujoco_warp as mjw
    import warp as wp

    if not 0 <= episode < len(group):
        raise ValueError(f"episode must be in [0, {len(group)}), got {episode!r}")
    for name, value in (("steps", steps), ("every", every)):
        if type(value) is not int or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    model = group.model
    data = _baseline_start(group, episode)
    wp.init()
    with wp.ScopedDevice("cpu"):
        warp_model = mjw.put_model(model)
    # Warp also makes contacts for collision sensors (the slip detector's distance
    # sensors); only its constraint ones are C MuJoCo's. Not exported by mujoco_warp 4.0.
    from mujoco_warp._src.types import ContactType

    constraint = int(ContactType.CONSTRAINT)
    sample = 0
    for step in range(1, steps + 1):
        sample = _baseline_substep(group, episode, data, sample)
        if step % every:
            continue
        reference = _copy_state(model, data, np.float64)
        mujoco.mj_forward(model, reference)
        with wp.ScopedDevice("cpu"):
            warp_data = mjw.put_data(model, data, nworld=1, nconmax=512, njmax=4096)
            mjw.forward(warp_model, warp_data)
        n = int(warp_data.nacon.numpy()[0])
        keep = (warp_data.contact.type.numpy()[:n] & constraint) != 0
        yield _ComparedState(
            step=step,
            data=data,
            reference=reference,
            warp=warp_data,
            warp_geoms=warp_data.contact.geom.numpy()[:n][keep],
            warp_dists=warp_data.contact.dist.numpy()[:n][keep],
            warp_normals=warp_data.contact.frame.numpy()[:n][keep][:, 0],
        )


def state_errors(
    group: GraspGroup, *, episode: int = 0, steps: int = 300, every: int = 3
) -> StateErrors:
    """Warp's and C MuJoCo's forward passes at the states of a C baseline replay.

    Episode ``episode`` of ``group`` is replayed in C MuJoCo under the
    baseline (as ``cpu_baseline_ends``) for ``steps`` physics steps; at every
    ``every``-th, the state is put into a one-world MuJoCo Warp Data on the
    CPU device and both engines run one forward pass from it (C on a copy).
    Their contacts are matched by geom pair; their accelerations are compared
    beside C MuJoCo's own at the state rounded to float32.
    """
    model = group.model
    columns: dict[str, list] = {f.name: [] for f in dataclasses.fields(StateErrors)}
    for state in _compared_states(group, episode, steps, every):
        reference = state.reference
        rounded = _copy_state(model, state.data, np.float32)
        mujoco.mj_forward(model, rounded)
        warp_pairs = _by_pair(state.warp_geoms, state.warp_dists, state.warp_normals)
        c_pairs = _by_pair(
            reference.contact.geom[: reference.ncon],
            reference.contact.dist[: reference.ncon],
            reference.contact.frame[: reference.ncon, :3],
        )
        equal = set(c_pairs) == set(warp_pairs) and all(
            len(c_pairs[k]) == len(warp_pairs[k]) for k in c_pairs
        )
        dist = normal = 0.0
        for key in set(c_pairs) & set(warp_pairs):
            a, b = c_pairs[key], warp_pairs[key]
            if len(a) != len(b):
                continue
            dist = max(dist, max(abs(x[0] - y[0]) for x, y in zip(a, b)))
            normal = max(normal, float(np.linalg.norm(a[0][1] - b[0][1])))
        qacc = state.warp.qacc.numpy()[0]
        for name, value in (
            ("steps", state.step),
            ("contacts_equal", equal),
            ("dist_error", dist),
            ("normal_error", normal),
            ("qacc_error", float(np.max(np.abs(qacc - reference.qacc)))),
            ("qacc_float32_error", float(np.max(np.abs(rounded.qacc - reference.qacc)))),
            ("qacc_scale", float(np.max(np.abs(reference.qacc)))),
        ):
            columns[name].append(value)
    return StateErrors(**{name: np.array(values) for name, values in columns.items()})


@dataclasses.dataclass(frozen=True)
class ContactDepths:
    """The comparison of ``contact_depths``: each engine's contact distances against the exact ones.

    One row per capsule-object geom pair in contact in both engines at a
    compared state.

    Attributes:
      steps: (K,) the physics step of the baseline replay.
      capsules, objects: (K,) the pair's geom ids.
      kinds: (K,) the object geom's type name (``sphere``, ``box``, ``cylinder``, ``mesh``).
      exact: (K,) the pair's exact signed distance (m; negative in penetration).
      c_error, warp_error: (K,) the pair's deepest contact distance in C MuJoCo
        and in MuJoCo Warp, less ``exact`` (positive: reported too shallow).
    """

    steps: np.ndarray
    capsules: np.ndarray
    objects: np.ndarray
    kinds: tuple[str, ...]
    exact: np.ndarray
    c_error: np.ndarray
    warp_error: np.ndarray


def _from_slab_gaps(q: np.ndarray) -> np.ndarray:
    """(N,) signed distance of points from a convex set given by their (N, k) slab gaps.

    Each column is how far a point lies outside one pair of parallel bounds
    (a box's axes; a cylinder's radius and height); negative inside.
    """
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


def _signed_distance(
    model: mujoco.MjModel, data: mujoco.MjData, geom: int, hulls: dict
) -> Callable[[np.ndarray], np.ndarray] | None:
    """The geom's exact signed distance function (m) over (N, 3) world points, or None."""
    kind = mujoco.mjtGeom(int(model.geom_type[geom]))
    position = data.geom_xpos[geom]
    rotation = data.geom_xmat[geom].reshape(3, 3)
    size = model.geom_size[geom]

    def local(points: np.ndarray) -> np.ndarray:
        return (points - position) @ rotation

    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return lambda points: np.linalg.norm(local(points), axis=1) - size[0]
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        return lambda points: _from_slab_gaps(np.abs(local(points)) - size)
    if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:

        def cylinder(points: np.ndarray) -> np.ndarray:
            p = local(points)
            radial = np.hypot(p[:, 0], p[:, 1]) - size[0]
            return _from_slab_gaps(np.stack([radial, np.abs(p[:, 2]) - size[1]], 1))

        return cylinder
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        import trimesh

        mesh = int(model.geom_dataid[geom])
        if mesh not in hulls:  # MuJoCo collides a mesh as its vertices' convex hull
            start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
            hull = trimesh.convex.convex_hull(model.mesh_vert[start : start + count])
            hulls[mesh] = (np.asarray(hull.face_normals), np.asarray(hull.triangles))
        normals, triangles = hulls[mesh]
        anchors = triangles[:, 0]

        def polytope(points: np.ndarray) -> np.ndarray:
            p = local(points)
            planes = np.einsum("fk,nfk->nf", normals, p[:, None, :] - anchors[None])
            inside = planes.max(axis=1)
            # outside: the distance to the nearest of the hull's triangles
            count = len(triangles)
            nearest = trimesh.triangles.closest_point(
                np.tile(triangles, (len(p), 1, 1)), np.repeat(p, count, axis=0)
            )
            gaps = np.linalg.norm(nearest - np.repeat(p, count, axis=0), axis=1)
            return np.where(inside > 0.0, gaps.reshape(len(p), count).min(axis=1), inside)

        return polytope
    return None  # no exact distance here for other types (ellipsoids, height fields)


def _capsule_distance(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    capsule: int,
    sdf: Callable[[np.ndarray], np.ndarray],
) -> float:
    """min over the capsule's axis of the object's signed distance, less its radius.

    The signed distance of a convex object is convex along a line, so a grid
    brackets the minimum and SciPy's bounded Brent method finishes it.
    """
    from scipy.optimize import minimize_scalar

    radius, half_length = model.geom_size[capsule][:2]
    centre = data.geom_xpos[capsule]
    axis = data.geom_xmat[capsule].reshape(3, 3)[:, 2]
    grid = np.linspace(-half_length, half_length, 65)
    values = sdf(centre + grid[:, None] * axis)
    k = int(np.argmin(values))
    low, high = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    result = minimize_scalar(
        lambda t: float(sdf((centre + t * axis)[None])[0]),
        bounds=(low, high),
        method="bounded",
        options={"xatol": 1e-12},
    )
    return float(min(result.fun, values[k])) - radius


def contact_depths(
    group: GraspGroup, *, episode: int = 0, steps: int = 300, every: int = 3
) -> ContactDepths:
    """Both engines' capsule-object contact distances against the exact ones.

    At the states ``state_errors`` compares (a C MuJoCo baseline replay of
    episode ``episode``, every ``every``-th of ``steps`` physics steps), each
    capsule-object pair in contact in both engines gets its exact signed
    distance: the minimum over the capsule's axis segment of the object's
    exact signed distance function (analytic for spheres, boxes and cylinders;
    the convex hull, by trimesh, for meshes), less the capsule's radius. The
    pair's deepest contact in each engine is compared with it.
    """
    model = group.model
    capsule_type = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
    columns: dict[str, list] = {f.name: [] for f in dataclasses.fields(ContactDepths)}
    hulls: dict = {}
    for state in _compared_states(group, episode, steps, every):
        reference = state.reference
        deepest: list[dict] = [{}, {}]
        for table, geoms, dists in (
            (deepest[0], reference.contact.geom[: reference.ncon], reference.contact.dist),
            (deepest[1], state.warp_geoms, state.warp_dists),
        ):
            for pair, dist in zip(geoms, dists):
                types = model.geom_type[pair]
                if (types == capsule_type).sum() != 1:  # one capsule and one object
                    continue
                capsule, obj = (
                    (pair[0], pair[1]) if types[0] == capsule_type else (pair[1], pair[0])
                )
                key = (int(capsule), int(obj))
                table[key] = min(table.get(key, math.inf), float(dist))
        for capsule, obj in sorted(set(deepest[0]) & set(deepest[1])):
            sdf = _signed_distance(model, reference, obj, hulls)
            if sdf is None:
                continue
            exact = _capsule_distance(model, reference, capsule, sdf)
            kind = mujoco.mjtGeom(int(model.geom_type[obj])).name.removeprefix("mjGEOM_").lower()
            for name, value in (
                ("steps", state.step),
                ("capsules", capsule),
                ("objects", obj),
                ("kinds", kind),
                ("exact", exact),
                ("c_error", deepest[0][capsule, obj] - exact),
                ("warp_error", deepest[1][capsule, obj] - exact),
            ):
                columns[name].append(value)
    arrays = {k: np.array(v) for k, v in columns.items() if k != "kinds"}
    return ContactDepths(kinds=tuple(columns["kinds"]), **arrays)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m grab_suite.batched.agreement``: the comparison on one group per object."""
    import argparse

    from grab_suite.batched.groups import grasp_groups

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="stabilize_constant", help="a named task")
    parser.add_argument("--split", default="validation")
    parser.add_argument(
        "--groups", type=int, default=0, help="groups, one per object first (0: all)"
    )
    parser.add_argument(
        "--std", type=float, default=0.0, help="residual action std (N*m; 0: the baseline)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--reference-noise",
        default="",
        help="comma-separated joint-force noise levels (N*m): how many baseline ends move in C "
        "MuJoCo itself under that noise, for reference",
    )
    parser.add_argument(
        "--reference-float32",
        action="store_true",
        help="also: how many baseline ends move in C MuJoCo when its state is rounded to "
        "float32 after every physics step, for reference",
    )
    parser.add_argument(
        "--depths",
        action="store_true",
        help="compare both engines' capsule contact distances with the exact ones at the "
        "states of each chosen group's first baseline replay instead (contact_depths)",
    )
    parser.add_argument(
        "--states",
        action="store_true",
        help="compare one forward pass at the states of each object's first baseline replay "
        "instead (state_errors)",
    )
    args = parser.parse_args(argv)
    if (args.reference_noise or args.reference_float32) and args.std != 0:
        parser.error(
            "--reference-noise and --reference-float32 compare baseline ends: they need --std 0"
        )
    groups = grasp_groups("all", args.task, split=args.split, action_mode="residual")
    firsts = {}
    for group in groups:
        firsts.setdefault(group.key[1], group)
    chosen = list(firsts.values()) + [g for g in groups if g not in firsts.values()]
    chosen = chosen[: args.groups] if args.groups > 0 else chosen
    if args.depths:
        rows: dict[str, list[ContactDepths]] = {}
        for group in tqdm(chosen, desc="groups"):
            rows.setdefault(group.key[1], []).append(contact_depths(group))
        print(
            "| object | groups | contacts | C MuJoCo error median / max (m) | more than 1e-7 m "
            "off | Warp error median / max (m) | more than 1e-7 m off |"
        )
        print("|---|---|---|---|---|---|---|")
        for name in sorted(rows):
            c = np.abs(np.concatenate([d.c_error for d in rows[name]]))
            w = np.abs(np.concatenate([d.warp_error for d in rows[name]]))
            if not len(c):
                continue
            print(
                f"| {name} | {len(rows[name])} | {len(c)} | {np.median(c):.2g} / {c.max():.2g} "
                f"| {(c > 1e-7).sum()} | {np.median(w):.2g} / {w.max():.2g} | {(w > 1e-7).sum()} |"
            )
        return 0
    if args.states:
        print(
            "| group | states | contacts equal | dist error max (m) | normal error max | "
            "qacc error median / max | float32 state's median / max | ratio of medians |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for group in firsts.values():
            e = state_errors(group)
            print(
                f"| {group.key[0]} {group.key[1]} | {len(e.steps)} | {e.contacts_equal.mean():.0%} "
                f"| {e.dist_error.max():.2g} | {e.normal_error.max():.2g} "
                f"| {np.median(e.qacc_error):.3g} / {e.qacc_error.max():.3g} "
                f"| {np.median(e.qacc_float32_error):.3g} / {e.qacc_float32_error.max():.3g} "
                f"| {np.median(e.qacc_error) / np.median(e.qacc_float32_error):.2f} |"
            )
        return 0
    result = cpu_agreement(chosen, action_std=args.std, seed=args.seed, device=args.device)
    steps = np.abs(result.cpu_steps - result.batched_steps)
    print(f"| figure | {args.task}, {args.split}, {len(chosen)} groups, std {args.std} |")
    print("|---|---|")
    print(f"| ends within one step | {np.mean(steps <= 1):.6g} |")
    for key, value in result.summary().items():
        print(f"| {key} | {value:.6g} |")
    for key, values in result.early_errors.items():
        if len(values):
            p99 = float(np.percentile(values, 99))
            print(f"| first {result.early_steps} steps: {key}_p99 | {p99:.3g} |")
    for level in filter(None, args.reference_noise.split(",")):
        ends = np.concatenate(
            [cpu_baseline_ends(g, force_std=float(level), seed=args.seed) for g in chosen]
        )
        equal = np.mean(ends == result.cpu_steps)
        print(f"| C MuJoCo under joint-force noise {level} N*m: ends equal | {equal:.6g} |")
    if args.reference_float32:
        ends = np.concatenate([cpu_baseline_ends(g, float32_state=True) for g in chosen])
        moved = np.abs(ends - result.cpu_steps)
        print(f"| C MuJoCo with a float32 state: ends equal | {np.mean(moved == 0):.6g} |")
        print(
            f"| C MuJoCo with a float32 state: ends within one step | {np.mean(moved <= 1):.6g} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
