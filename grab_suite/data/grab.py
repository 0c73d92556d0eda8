"""Import of GRAB sequences (the user's own download) into episodes.

GRAB (Taheri et al. 2020) stores each sequence as an ``.npz`` whose every key
is a 0-d object array: ``framerate`` (120), ``n_frames``, ``obj_name``,
``motion_intent``, ``sbj_id``, ``gender``, ``rhand`` (``params``:
``global_orient`` (T,3), ``transl`` (T,3), ``fullpose`` (T,45), ``hand_pose``
(T,24 PCA); ``vtemp``: the subject's hand template, a path relative to the
GRAB folder), ``object`` (``params``: ``global_orient``, ``transl``) and
``contact`` (``body`` (T,10475) and ``object``: per-vertex part ids).
Those object arrays are pickles; :func:`read_sequence` unpickles them with
an unpickler that resolves only built-in containers and NumPy array types,
so a sequence file cannot run code.

For each sequence of a convex object (thesis Sec. 3.5), or of any object
when asked (``objects='all'``: the object's mesh is copied into the episode
folder and decomposed into convex pieces when its prop is built), and a
known intent:

1. The right hand is posed with MANO (``grab_suite.data.mano``) on the
   subject's template: 16 joints + 5 fingertips per frame.
2. The fingers in contact per frame come from ``contact.body``: SMPL-X part
   ids 41-55 are the right hand's finger joints (SMPL-X joints 40-54 plus
   one: index, middle, pinky, ring, thumb, three each) and 22 its wrist.
3. The initial frame follows thesis Sec. 3.6.1: the first frame with at least
   ``MIN_CONTACT_FINGERS`` fingers in contact after which that number stays
   the same for ``STABLE_FRAMES`` frames. The segment ends at release (fewer
   than ``MIN_CONTACT_FINGERS`` fingers for ``RELEASE_FRAMES`` frames) or at
   the end of the sequence.
4. Retargeting (Sec. 3.6): the skeleton from the flat-hand keypoints of the
   subject's template, the segment radii from the template mesh, the initial
   joint angles from a least-squares fit to the initial frame's keypoints.
5. The object's world rotation is the **transpose** of
   Rodrigues(global_orient), because GRAB applies it as ``v @ R``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import warnings
import zipfile
from collections.abc import Mapping, Sequence
from typing import Any, BinaryIO

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from grab_suite.data._pickle import RefusedGlobalError, RestrictedUnpickler
from grab_suite.data.episode import (
    INTENTS,
    OBJECT_NAMES,
    Episode,
    is_file_name,
    is_object_name,
    write_episode_dir,
)
from grab_suite.data.mano import ManoModel, load_mano, mano_forward
from grab_suite.data.retarget import fit_joint_angles, wrist_frame
from grab_suite.data.trajectory import WristTrajectory
from grab_suite.entities import FINGERS, SEGMENTS, Decomposition, HandSkeleton
from grab_suite.entities.meshes import repaired
from grab_suite.fileio import write_bytes
from grab_suite.geometry import wxyz

__all__ = [
    "CONVEX_GRAB_OBJECTS",
    "MIN_CONTACT_FINGERS",
    "RELEASE_FRAMES",
    "STABLE_FRAMES",
    "GrabSequenceError",
    "convert_grab",
    "convert_sequence",
    "find_sequences",
    "fingers_in_contact",
    "grab_object_vertices",
    "object_world_pose",
    "read_sequence",
]

# GRAB object names of the convex objects (thesis Sec. 3.5) -> ours.
CONVEX_GRAB_OBJECTS: Mapping[str, str] = {
    f"{shape}{size}": f"{shape}_{size}"
    for shape in ("cube", "cylinder", "sphere", "pyramid")
    for size in ("small", "medium", "large")
}
# SMPL-X part ids of contact.body (joint index + 1): right wrist and fingers.
RIGHT_WRIST_PART = 22
_FINGER_PARTS = {  # SMPL-X right-hand joints 40-54 in MANO order, plus one
    "index": (41, 42, 43),
    "middle": (44, 45, 46),
    "pinky": (47, 48, 49),
    "ring": (50, 51, 52),
    "thumb": (53, 54, 55),
}
# Initial frame choice (thesis Sec. 3.6.1). At GRAB's 120 Hz, 12 frames are
# 0.1 s, about the human grip-force response time (thesis Sec. 1.1): a contact
# set that lasts that long is a grasp, not a brush.
MIN_CONTACT_FINGERS = 2
STABLE_FRAMES = 12
RELEASE_FRAMES = 12
# Radii: a fraction of the median distance of a segment's skinned vertices to
# its axis, so the capsule is inscribed in the mesh (thesis Sec. 3.6), clipped
# to a plausible range for adult fingers (m).
_RADIUS_FRACTION = 0.85
_RADIUS_RANGE = (0.004, 0.013)
# Our keypoint order (wrist, thumb, index, middle, ring, pinky) from MANO's
# 21 (wrist, index1-3, middle1-3, pinky1-3, ring1-3, thumb1-3, tips T I M R P).
_MANO_TO_KEYPOINTS = np.array(
    [0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20]
)
# MANO joint whose vertices skin each of our segments (metacarpals: the root).
_SEGMENT_MANO_JOINT = np.array([0, 13, 14, 15, 0, 1, 2, 3, 0, 4, 5, 6, 0, 10, 11, 12, 0, 7, 8, 9])


class GrabSequenceError(ValueError):
    """A GRAB sequence that cannot be imported; the message says why."""


def _unwrap(value: Any) -> Any:
    """GRAB stores dicts and strings as 0-d object arrays."""
    if isinstance(value, np.ndarray) and value.dtype == object and value.shape == ():
        return value.item()
    return value


def _get(data: Mapping[str, Any], path: str, source: str) -> Any:
    node: Any = data
    for part in path.split("."):
        node = _unwrap(node)
        if not isinstance(node, Mapping) or part not in node:
            raise GrabSequenceError(f"{source}: missing key {path!r}")
        node = node[part]
    return _unwrap(node)


def _array(data: Mapping[str, Any], path: str, shape: tuple[int | None, ...], source: str):
    value = np.asarray(_get(data, path, source), dtype=np.float64)
    if value.ndim != len(shape) or any(
        s is not None and s != v for s, v in zip(shape, value.shape)
    ):
        raise GrabSequenceError(f"{source}: key {path!r} has shape {value.shape}, expected {shape}")
    if not np.all(np.isfinite(value)):
        raise GrabSequenceError(f"{source}: key {path!r} has non-finite values")
    return value


@dataclasses.dataclass(frozen=True)
class GrabSequence:
    """The parts of a GRAB sequence the import uses."""

    path: str
    subject: str
    gender: str
    object_name: str  # GRAB's name
    intent: str
    frame_rate: float
    hand_orient: np.ndarray  # (T, 3) axis-angle
    hand_transl: np.ndarray  # (T, 3)
    hand_pose: np.ndarray  # (T, 45)
    vtemp: str  # path of the subject's hand template
    object_orient: np.ndarray  # (T, 3)
    object_transl: np.ndarray  # (T, 3)
    contact_body: np.ndarray  # (T, 10475) int part ids
    object_mesh: str | None


_NPY_HEADER_READERS = {
    (1, 0): np.lib.format.read_array_header_1_0,
    (2, 0): np.lib.format.read_array_header_2_0,
}


def _read_member(f: BinaryIO) -> np.ndarray:
    """One ``.npy`` member: plain arrays without pickle, object arrays restricted."""
    read_header = _NPY_HEADER_READERS.get(np.lib.format.read_magic(f))
    if read_header is not None:
        shape, _, dtype = read_header(f)
        if dtype.hasobject:
            # The rest of the member is a pickle of the whole array (np.save).
            array = RestrictedUnpickler(f, encoding="latin1").load()
            if not isinstance(array, np.ndarray) or array.shape != shape:
                raise ValueError(
                    f"its pickle holds {type(array).__name__} {getattr(array, 'shape', '')}, "
                    f"not the array of shape {shape} its header declares"
                )
            return array
    f.seek(0)
    return np.lib.format.read_array(f, allow_pickle=False)


def _read_npz(path: str) -> dict[str, np.ndarray]:
    """The members of a GRAB ``.npz``, unpickling only built-in and NumPy types.

    Raises:
      GrabSequenceError: The file is not an ``.npz``, a member is unreadable,
        or a member's pickle names any other global (code it would run).
    """
    try:
        archive = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as e:
        raise GrabSequenceError(f"{path}: not a readable GRAB sequence (.npz): {e}") from e
    data = {}
    with archive:
        for member in archive.namelist():
            key = member.removesuffix(".npy")
            if key == member:
                raise GrabSequenceError(
                    f"{path}: member {member!r} is not an .npy array; "
                    "a GRAB sequence holds only .npy members"
                )
            try:
                with archive.open(member) as f:
                    data[key] = _read_member(f)
            except RefusedGlobalError as e:
                raise GrabSequenceError(
                    f"{path}: member {key!r} pickles the global {e.qualified_name}; refused, "
                    "since unpickling it could run code (a GRAB sequence holds only built-in "
                    "containers and NumPy arrays). Check where this file came from."
                ) from e
            except Exception as e:  # zip, format and pickle errors
                raise GrabSequenceError(
                    f"{path}: member {key!r} is not a readable array ({type(e).__name__}: {e})"
                ) from e
    return data


def read_sequence(path: str | os.PathLike[str], grab_dir: str | None = None) -> GrabSequence:
    """Reads and checks one GRAB sequence file (pickled members restricted, see above).

    Raises:
      FileNotFoundError: No file at ``path``.
      GrabSequenceError: The file is unreadable, pickles a global other than
        a built-in container or NumPy type, or lacks a key or has a wrong
        shape; the message names the file and the member or key.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"GRAB sequence not found: {path}")
    data = _read_npz(path)
    n = int(_get(data, "n_frames", path))
    transl = _array(data, "rhand.params.transl", (n, 3), path)
    grab_dir = grab_dir or os.path.dirname(path)
    vtemp = str(_get(data, "rhand.vtemp", path))
    mesh = None
    try:
        mesh = str(_get(data, "object.object_mesh", path))
    except GrabSequenceError:
        pass

    def resolve(p):
        return p if os.path.isabs(p) else os.path.join(grab_dir, p)

    subject = str(_get(data, "sbj_id", path))
    if not is_file_name(subject):
        # The subject names the episode, and the episode its output file.
        raise GrabSequenceError(
            f"{path}: key 'sbj_id' is {subject!r}, which is not a subject id "
            "(GRAB's are s1 to s10; it must not be empty or hold a path separator)"
        )
    contact = np.asarray(_get(data, "contact.body", path))
    if contact.ndim != 2 or contact.shape[0] != n:
        raise GrabSequenceError(
            f"{path}: key 'contact.body' has shape {contact.shape}, expected ({n}, V)"
        )
    return GrabSequence(
        path=path,
        subject=subject,
        gender=str(_get(data, "gender", path)),
        object_name=str(_get(data, "obj_name", path)),
        intent=str(_get(data, "motion_intent", path)),
        frame_rate=float(_get(data, "framerate", path)),
        hand_orient=_array(data, "rhand.params.global_orient", (n, 3), path),
        hand_transl=transl,
        hand_pose=_array(data, "rhand.params.fullpose", (n, 45), path),
        vtemp=resolve(vtemp),
        object_orient=_array(data, "object.params.global_orient", (n, 3), path),
        object_transl=_array(data, "object.params.transl", (n, 3), path),
        contact_body=contact.astype(np.int64),
        object_mesh=resolve(mesh) if mesh else None,
    )


def grab_object_vertices(
    vertices: np.ndarray, global_orient: np.ndarray, transl: np.ndarray
) -> np.ndarray:
    """GRAB's own formula: ``v @ Rodrigues(global_orient) + transl``, per frame."""
    rot = Rotation.from_rotvec(np.atleast_2d(global_orient)).as_matrix()
    return np.einsum("vi,tij->tvj", vertices, rot) + np.atleast_2d(transl)[:, None]


def object_world_pose(
    global_orient: np.ndarray, transl: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World rotation matrices (T,3,3) and positions (T,3) of a GRAB object.

    GRAB applies the rotation as ``v @ R``, so the world rotation is ``R.T``.
    """
    rot = Rotation.from_rotvec(np.atleast_2d(global_orient)).as_matrix()
    return np.transpose(rot, (0, 2, 1)), np.atleast_2d(transl)


def fingers_in_contact(contact_body: np.ndarray) -> np.ndarray:
    """(T, 5) bool, fingers (in ``FINGERS`` order) touching the object per frame."""
    out = np.zeros((contact_body.shape[0], len(FINGERS)), dtype=bool)
    for f, finger in enumerate(FINGERS):
        out[:, f] = np.isin(contact_body, _FINGER_PARTS[finger]).any(axis=1)
    return out


def grasp_segment(contacts: np.ndarray) -> tuple[int, int] | None:
    """(first, last) frame of the grasp (thesis Sec. 3.6.1), or None if there is none."""
    counts = contacts.sum(axis=1)
    n = len(counts)
    start = None
    for t in range(n - STABLE_FRAMES + 1):
        window = counts[t : t + STABLE_FRAMES]
        if counts[t] >= MIN_CONTACT_FINGERS and np.all(window == counts[t]):
            start = t
            break
    if start is None:
        return None
    low = counts < MIN_CONTACT_FINGERS
    for t in range(start + STABLE_FRAMES, n - RELEASE_FRAMES + 1):
        if np.all(low[t : t + RELEASE_FRAMES]):
            return start, t
    return start, n - 1


def _radii(vertices: np.ndarray, weights: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """Per-segment capsule radii from the template mesh (inscribed, clipped)."""
    owner = np.argmax(weights, axis=1)
    radii = np.empty(len(SEGMENTS))
    for i, (_, s, e) in enumerate(SEGMENTS):
        if i % 4 == 0:
            continue  # metacarpals: set below
        a, b = keypoints[s], keypoints[e]
        axis = b - a
        length = np.linalg.norm(axis)
        pts = vertices[owner == _SEGMENT_MANO_JOINT[i]]
        along = (pts - a) @ axis / length**2
        pts = pts[(along > 0.2) & (along < 0.8)]
        if len(pts) < 3:
            radii[i] = np.mean(_RADIUS_RANGE)
            continue
        along = (pts - a) @ axis / length**2
        perp = np.linalg.norm(pts - a - np.outer(along, axis), axis=1)
        radii[i] = _RADIUS_FRACTION * np.median(perp)
    radii = np.clip(radii, *_RADIUS_RANGE)
    # The palm is one blob skinned to the root, so a metacarpal's own radius
    # is ill-defined: it takes its finger's proximal radius.
    radii[0::4] = radii[1::4]
    return radii


def _template(path: str) -> np.ndarray:
    if not os.path.isfile(path):
        raise GrabSequenceError(f"subject hand template not found: {path}")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:
        raise GrabSequenceError(f"{path}: cannot read hand template: {e}") from e
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    if vertices.shape != (778, 3):
        raise GrabSequenceError(
            f"{path}: hand template has {vertices.shape[0]} vertices, expected MANO's 778"
        )
    return vertices


def _object_centre(mesh_path: str | None) -> np.ndarray:
    """Centre of mass of the GRAB object mesh in its own frame (0 if no mesh).

    That of the mesh as ``MeshProp`` closes it (``grab_suite.entities.meshes.
    repaired``), so that the episode's object pose is that of the prop's body.
    """
    if mesh_path is None or not os.path.isfile(mesh_path):
        return np.zeros(3)
    mesh = trimesh.load(mesh_path, force="mesh")
    if mesh.is_watertight:
        return np.asarray(mesh.center_mass)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # MeshProp warns when the mesh is built
        closed, _ = repaired(mesh, mesh_path)
    return np.asarray(closed.center_mass)


def _selected(objects: Sequence[str] | str | None, grab_name: str, ours: str | None) -> bool:
    """Whether a GRAB object is selected: by our name, its GRAB name, or ``"all"``."""
    if objects is None:
        return ours is not None
    if isinstance(objects, str):
        objects = (objects,)
    return "all" in objects or grab_name in objects or (ours is not None and ours in objects)


def convert_sequence(
    path: str | os.PathLike[str],
    mano: ManoModel,
    *,
    grab_dir: str | None = None,
    objects: Sequence[str] | str | None = None,
    intents: Sequence[str] | None = None,
) -> Episode:
    """Converts one GRAB sequence into an episode.

    ``objects`` selects by our names (``cube_medium``) or GRAB's (``mug``);
    ``"all"`` takes every object, the non-convex ones (under their GRAB name,
    their mesh listed in the episode folder) included; None takes the 12
    convex ones.

    Raises:
      GrabSequenceError: the sequence is skipped (a non-convex object not
        selected, another intent, no stable grasp, bad data); the message
        says why.
    """
    seq = read_sequence(path, grab_dir)
    ours = CONVEX_GRAB_OBJECTS.get(seq.object_name)
    if objects is None and ours is None:
        raise GrabSequenceError(
            f"{seq.path}: object {seq.object_name!r} is not one of the convex objects "
            f"(thesis Sec. 3.5); pass objects='all' (--objects all) to import it with "
            f"convex decomposition"
        )
    if not _selected(objects, seq.object_name, ours):
        raise GrabSequenceError(f"{seq.path}: object {ours or seq.object_name!r} not selected")
    if ours is None:
        if not is_object_name(seq.object_name):
            raise GrabSequenceError(f"{seq.path}: {seq.object_name!r} is not an object name")
        if seq.object_mesh is None or not os.path.isfile(seq.object_mesh):
            raise GrabSequenceError(
                f"{seq.path}: object {seq.object_name!r} needs its mesh, "
                f"{seq.object_mesh or 'object.object_mesh'}, which is missing"
            )
    object_name = ours or seq.object_name
    if seq.intent not in INTENTS:
        raise GrabSequenceError(
            f"{seq.path}: intent {seq.intent!r} is not one of {', '.join(INTENTS)}"
        )
    if intents is not None and seq.intent not in intents:
        raise GrabSequenceError(f"{seq.path}: intent {seq.intent!r} not selected")
    contacts = fingers_in_contact(seq.contact_body)
    segment = grasp_segment(contacts)
    if segment is None:
        raise GrabSequenceError(
            f"{seq.path}: no stable grasp ({MIN_CONTACT_FINGERS}+ fingers "
            f"for {STABLE_FRAMES} frames)"
        )
    start, end = segment
    if end - start < 4:
        raise GrabSequenceError(f"{seq.path}: grasp too short ({end - start + 1} frames)")
    vtemp = _template(seq.vtemp)
    frames = slice(start, end + 1)
    posed = mano_forward(
        mano,
        global_orient=seq.hand_orient[frames],
        hand_pose=seq.hand_pose[frames],
        transl=seq.hand_transl[frames],
        v_template=vtemp,
    )
    rest = mano_forward(mano, global_orient=np.zeros(3), hand_pose=np.zeros(45), v_template=vtemp)
    rest_kp = rest.joints[0][_MANO_TO_KEYPOINTS]
    frame = wrist_frame(rest_kp)  # wrist axes in MANO's canonical frame
    skeleton_kp = (rest_kp - rest_kp[0]) @ frame
    radii = _radii((rest.vertices[0] - rest_kp[0]) @ frame, mano.weights, skeleton_kp)
    skeleton = HandSkeleton(skeleton_kp, radii, f"grab_{seq.subject}")

    # Wrist pose per frame: MANO's root rotates about the wrist joint.
    hand_rot = Rotation.from_rotvec(seq.hand_orient[frames]).as_matrix() @ frame
    wrist_pos = posed.joints[:, 0]
    kp0 = (posed.joints[0][_MANO_TO_KEYPOINTS] - wrist_pos[0]) @ hand_rot[0]
    fit = fit_joint_angles(skeleton, kp0)

    obj_rot, obj_pos = object_world_pose(seq.object_orient[frames], seq.object_transl[frames])
    centre = obj_rot[0] @ _object_centre(seq.object_mesh) + obj_pos[0]
    rel_pos = hand_rot[0].T @ (centre - wrist_pos[0])
    rel_quat = wxyz(Rotation.from_matrix(hand_rot[0].T @ obj_rot[0]).as_quat())
    wrist_quat = wxyz(Rotation.from_matrix(hand_rot).as_quat())
    trajectory = WristTrajectory.from_samples(
        np.arange(len(wrist_pos)) / seq.frame_rate, wrist_pos, wrist_quat
    )
    name = os.path.splitext(os.path.basename(seq.path))[0]
    return Episode(
        id=f"grab_{seq.subject}_{name}",
        subject=seq.subject,
        object_name=object_name,
        intent=seq.intent,
        source="grab",
        frame_rate=seq.frame_rate,
        skeleton=skeleton,
        initial_qpos=fit.qpos,
        object_pos=rel_pos,
        object_quat=rel_quat,
        wrist_pos=wrist_pos,
        wrist_quat=wrist_quat,
        fingers_in_contact=contacts[start],
        fit_error_mm=1e3 * fit.rms_error_m,
        metadata={
            "sequence": os.path.abspath(seq.path),
            "gender": seq.gender,
            "first_frame": int(start),
            "last_frame": int(end),
            **({"object_mesh": os.path.abspath(seq.object_mesh)} if ours is None else {}),
            "max_linear_acceleration_m_s2": trajectory.max_linear_acceleration,
            "max_angular_acceleration_rad_s2": trajectory.max_angular_acceleration,
        },
    )


def find_sequences(grab_dir: str | os.PathLike[str]) -> list[str]:
    """All GRAB sequence files below ``grab_dir`` (``tools/`` excluded), sorted."""
    grab_dir = os.fspath(grab_dir)
    if not os.path.isdir(grab_dir):
        raise FileNotFoundError(f"GRAB folder not found: {grab_dir}")
    found = []
    for root, dirs, files in os.walk(grab_dir):
        dirs[:] = sorted(d for d in dirs if d != "tools")
        found += [os.path.join(root, f) for f in sorted(files) if f.endswith(".npz")]
    return found


_WORKER_MANO: ManoModel | None = None


def _init_worker(mano_path: str) -> None:
    global _WORKER_MANO
    _WORKER_MANO = load_mano(mano_path)


def _convert_one(path: str, grab_dir: str, objects, intents) -> Episode | str:
    try:
        return convert_sequence(
            path, _WORKER_MANO, grab_dir=grab_dir, objects=objects, intents=intents
        )
    except (GrabSequenceError, FileNotFoundError) as e:
        return str(e)


def convert_grab(
    grab_dir: str | os.PathLike[str],
    mano_path: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    objects: Sequence[str] | str | None = None,
    intents: Sequence[str] | None = None,
    workers: int = 1,
    progress: bool = True,
    decomposition: Decomposition = Decomposition(),
) -> dict[str, Any]:
    """Converts every usable GRAB sequence below ``grab_dir`` into ``out_dir``.

    Sequences that cannot be used are skipped and listed in the report (in
    the manifest's ``report`` and returned); the run goes on. ``objects`` is
    as in :func:`convert_sequence`; the meshes of non-convex objects are
    copied into ``out_dir/objects`` and listed in the manifest with
    ``decomposition``, the CoACD settings their props are built with.

    Returns:
      The conversion report: counts, skipped sequences with reasons, timing.
    """
    import time
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    grab_dir = os.fspath(grab_dir)
    mano = load_mano(mano_path)  # fail early, with the registration message
    sequences = find_sequences(grab_dir)
    t0 = time.perf_counter()
    results: list[Episode | str] = []
    if workers <= 1:
        global _WORKER_MANO
        _WORKER_MANO = mano
        for path in tqdm(sequences, desc="convert", unit="seq", disable=not progress):
            results.append(_convert_one(path, grab_dir, objects, intents))
    else:
        with ProcessPoolExecutor(
            workers, initializer=_init_worker, initargs=(mano.source,)
        ) as pool:
            futures = [pool.submit(_convert_one, p, grab_dir, objects, intents) for p in sequences]
            for future in tqdm(futures, desc="convert", unit="seq", disable=not progress):
                results.append(future.result())
    elapsed = time.perf_counter() - t0
    episodes = [r for r in results if isinstance(r, Episode)]
    skipped = [
        {"sequence": p, "reason": r} for p, r in zip(sequences, results) if isinstance(r, str)
    ]
    report = {
        "grab_dir": os.path.abspath(grab_dir),
        "mano": mano.source,
        "n_sequences": len(sequences),
        "n_episodes": len(episodes),
        "n_skipped": len(skipped),
        "skipped": skipped,
        "seconds": elapsed,
        "mean_fit_error_mm": float(np.mean([e.fit_error_mm for e in episodes]))
        if episodes
        else None,
    }
    write_episode_dir(
        out_dir, episodes, report=report, objects=_copy_meshes(out_dir, episodes, decomposition)
    )
    return report


def _copy_meshes(
    out_dir: str | os.PathLike[str], episodes: Sequence[Episode], decomposition: Decomposition
) -> dict[str, dict[str, Any]]:
    """Copies the meshes of the non-convex objects into ``out_dir/objects``; their entries."""
    objects: dict[str, dict[str, Any]] = {}
    for episode in episodes:
        name = episode.object_name
        if name in OBJECT_NAMES or name in objects:
            continue
        source = episode.metadata["object_mesh"]
        file = os.path.join("objects", name + os.path.splitext(source)[1].lower())
        with open(source, "rb") as f:
            data = f.read()
        write_bytes(os.path.join(os.fspath(out_dir), file), data)
        objects[name] = {
            "mesh": file,
            "scale": 1.0,  # GRAB's object meshes are in metres
            "sha256": hashlib.sha256(data).hexdigest(),
            "decomposition": dataclasses.asdict(decomposition),
            "grab_mesh": os.path.abspath(source),
        }
    return objects
