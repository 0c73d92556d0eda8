"""Grasp episodes: the dataclass, its npz format, directories and splits.

An episode is one grasp segment of a GRAB sequence (or a synthetic one): the
subject's hand skeleton, the initial finger angles, the object's pose in the
wrist frame at the initial frame, the raw wrist trajectory, and the fingers
expected in contact. The transfer pipeline (issue 4) adds the corrected
finger angles and the initial joint forces.

On disk an episode is one ``.npz`` file (plain arrays only, read with
``allow_pickle=False``), and a directory of episodes has a ``manifest.json``
listing them. Every write goes to a temporary file that is then renamed, so
an interrupted run never leaves a half-written episode or manifest.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from importlib import resources
from typing import Any

import numpy as np

from grab_suite.entities import FINGERS, PROP_SIZES, HandSkeleton

__all__ = [
    "EPISODES_ENV_VAR",
    "FORMAT_VERSION",
    "INTENTS",
    "OBJECT_NAMES",
    "SOURCES",
    "SPLITS",
    "TEST_FRACTION",
    "Episode",
    "EpisodeFormatError",
    "assign_splits",
    "embedded_episodes_dir",
    "load_episode",
    "load_episodes",
    "read_manifest",
    "save_episode",
    "write_episode_dir",
]

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
EPISODES_ENV_VAR = "GRAB_SUITE_EPISODES"
# The four GRAB intents (thesis Sec. 3.3): "use", "pass", "lift", "off-hand pass".
INTENTS: tuple[str, ...] = ("lift", "pass", "offhand", "use")
# "stand_in": grasps made in code around a user's own prop (no recorded
# data); their object may be any prop, not only a GRAB object.
SOURCES: tuple[str, ...] = ("grab", "synthetic", "stand_in")
SPLITS: tuple[str, ...] = ("all", "train", "test")
OBJECT_NAMES: tuple[str, ...] = tuple(
    f"{shape}_{size}" for shape in PROP_SIZES for size in PROP_SIZES[shape]
)
# Thesis Sec. 3.11: an 80% / 20% train / test split.
TEST_FRACTION = 0.2


class EpisodeFormatError(ValueError):
    """An episode file or manifest that cannot be used; the message names file and key."""


@dataclasses.dataclass(frozen=True, eq=False)
class Episode:
    """One grasp episode.

    Attributes:
      id: Unique id, e.g. ``s1_cube_medium_lift_0``.
      subject: Subject id.
      object_name: One of ``OBJECT_NAMES`` (any prop name for stand-in grasps).
      intent: One of ``INTENTS`` (``"hold"``, a still wrist, for stand-in grasps).
      source: ``"grab"``, ``"synthetic"`` or ``"stand_in"``.
      frame_rate: Samples per second of the wrist trajectory (GRAB: 120 Hz).
      skeleton: The subject's capsule-hand skeleton.
      initial_qpos: (20,) finger joint angles at the initial frame (rad).
      object_pos: (3,) object centre of mass in the wrist frame at the initial
        frame (m).
      object_quat: (4,) object orientation in the wrist frame (w, x, y, z).
      wrist_pos: (T, 3) raw wrist positions in the world (m).
      wrist_quat: (T, 4) raw wrist orientations in the world (w, x, y, z).
      fingers_in_contact: (5,) bool, fingers expected in contact, in ``FINGERS`` order.
      fit_error_mm: RMS keypoint error of the retargeting fit (mm).
      corrected_qpos: (20,) finger angles after pose adaptation (issue 4), or None.
      initial_joint_forces: (20,) joint torques after force balancing (N*m), or None.
      transfer_key: Hash of the transfer parameters that produced the two
        fields above, or "".
      metadata: Free-form JSON-serialisable facts (sequence file, frames, seed, ...).
    """

    id: str
    subject: str
    object_name: str
    intent: str
    source: str
    frame_rate: float
    skeleton: HandSkeleton
    initial_qpos: np.ndarray
    object_pos: np.ndarray
    object_quat: np.ndarray
    wrist_pos: np.ndarray
    wrist_quat: np.ndarray
    fingers_in_contact: np.ndarray
    fit_error_mm: float = 0.0
    corrected_qpos: np.ndarray | None = None
    initial_joint_forces: np.ndarray | None = None
    transfer_key: str = ""
    metadata: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        _validate(self, f"episode {self.id!r}")

    @property
    def n_frames(self) -> int:
        return int(self.wrist_pos.shape[0])

    @property
    def duration_s(self) -> float:
        """Length of the trajectory in seconds."""
        return (self.n_frames - 1) / self.frame_rate

    @property
    def times(self) -> np.ndarray:
        """(T,) sample times in s, from 0."""
        return np.arange(self.n_frames) / self.frame_rate

    @property
    def contact_fingers(self) -> tuple[str, ...]:
        return tuple(f for f, c in zip(FINGERS, self.fingers_in_contact) if c)

    @property
    def transferred(self) -> bool:
        return self.corrected_qpos is not None and self.initial_joint_forces is not None

    def replace(self, **changes: Any) -> Episode:
        return dataclasses.replace(self, **changes)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Episode):
            return NotImplemented
        a, b = _to_arrays(self), _to_arrays(other)
        return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)

    __hash__ = None  # type: ignore[assignment]


_STR_FIELDS = ("id", "subject", "object_name", "intent", "source", "transfer_key")
_ARRAY_SHAPES: Mapping[str, tuple[int | None, ...]] = {
    "initial_qpos": (20,),
    "object_pos": (3,),
    "object_quat": (4,),
    "wrist_pos": (None, 3),
    "wrist_quat": (None, 4),
}
_OPTIONAL_SHAPES: Mapping[str, tuple[int, ...]] = {
    "corrected_qpos": (20,),
    "initial_joint_forces": (20,),
}
_MIN_FRAMES = 4  # a cubic smoothing spline needs at least 4 samples


def _fail(where: str, key: str, message: str) -> EpisodeFormatError:
    return EpisodeFormatError(f"{where}: key {key!r}: {message}")


def _validate(ep: Episode, where: str) -> None:
    """Checks every field and freezes the arrays (read-only float64 copies)."""
    for key in _STR_FIELDS:
        if not isinstance(getattr(ep, key), str):
            raise _fail(where, key, f"must be a string, got {type(getattr(ep, key)).__name__}")
    if not ep.id:
        raise _fail(where, "id", "must not be empty")
    if ep.source != "stand_in" and ep.object_name not in OBJECT_NAMES:
        raise _fail(
            where,
            "object_name",
            f"unknown object {ep.object_name!r}; valid: {', '.join(OBJECT_NAMES)}",
        )
    if ep.intent not in INTENTS and not (ep.source == "stand_in" and ep.intent == "hold"):
        raise _fail(where, "intent", f"unknown intent {ep.intent!r}; valid: {', '.join(INTENTS)}")
    if ep.source not in SOURCES:
        raise _fail(where, "source", f"unknown source {ep.source!r}; valid: {', '.join(SOURCES)}")
    if not isinstance(ep.skeleton, HandSkeleton):
        raise _fail(where, "skeleton", "must be a HandSkeleton")
    for key in ("frame_rate", "fit_error_mm"):
        value = getattr(ep, key)
        if not (isinstance(value, (int, float, np.floating)) and np.isfinite(value)):
            raise _fail(where, key, f"must be a finite number, got {value!r}")
    if ep.frame_rate <= 0:
        raise _fail(where, "frame_rate", f"must be positive, got {ep.frame_rate!r}")
    object.__setattr__(ep, "frame_rate", float(ep.frame_rate))
    object.__setattr__(ep, "fit_error_mm", float(ep.fit_error_mm))
    shapes = dict(_ARRAY_SHAPES)
    for key, shape in _OPTIONAL_SHAPES.items():
        if getattr(ep, key) is not None:
            shapes[key] = shape
    for key, shape in shapes.items():
        object.__setattr__(ep, key, _checked_array(getattr(ep, key), shape, where, key))
    if ep.wrist_quat.shape[0] != ep.wrist_pos.shape[0]:
        raise _fail(
            where,
            "wrist_quat",
            f"has {ep.wrist_quat.shape[0]} frames but wrist_pos has {ep.wrist_pos.shape[0]}",
        )
    if ep.wrist_pos.shape[0] < _MIN_FRAMES:
        raise _fail(
            where, "wrist_pos", f"needs at least {_MIN_FRAMES} frames, got {ep.wrist_pos.shape[0]}"
        )
    for key in ("object_quat", "wrist_quat"):
        norms = np.linalg.norm(getattr(ep, key).reshape(-1, 4), axis=1)
        bad = np.flatnonzero(np.abs(norms - 1.0) > 1e-6)
        if bad.size:
            raise _fail(where, key, f"quaternion {bad[0]} is not unit (norm {norms[bad[0]]:.6g})")
    fingers = np.asarray(ep.fingers_in_contact)
    if fingers.shape != (len(FINGERS),) or fingers.dtype.kind not in "bi":
        raise _fail(
            where,
            "fingers_in_contact",
            f"must be {len(FINGERS)} booleans, got shape {fingers.shape} dtype {fingers.dtype}",
        )
    fingers = fingers.astype(bool)
    fingers.setflags(write=False)
    object.__setattr__(ep, "fingers_in_contact", fingers)
    try:
        json.dumps(dict(ep.metadata))
    except (TypeError, ValueError) as e:
        raise _fail(where, "metadata", f"must be JSON-serialisable: {e}")
    object.__setattr__(ep, "metadata", dict(ep.metadata))


def _checked_array(value: Any, shape: tuple[int | None, ...], where: str, key: str) -> np.ndarray:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise _fail(where, key, f"must be numeric: {e}")
    if array.ndim != len(shape) or any(
        s is not None and s != a for s, a in zip(shape, array.shape)
    ):
        expected = "(" + ", ".join("T" if s is None else str(s) for s in shape) + ")"
        raise _fail(where, key, f"must have shape {expected}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        index = np.argwhere(~np.isfinite(array))[0]
        raise _fail(where, key, f"has a non-finite value at index {tuple(int(i) for i in index)}")
    array.setflags(write=False)
    return array


# -- npz files ---------------------------------------------------------------


def _to_arrays(ep: Episode) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {"format_version": np.array(FORMAT_VERSION)}
    for key in _STR_FIELDS:
        out[key] = np.array(getattr(ep, key))
    out["frame_rate"] = np.array(ep.frame_rate)
    out["fit_error_mm"] = np.array(ep.fit_error_mm)
    out["skeleton_keypoints"] = ep.skeleton.keypoints
    out["skeleton_radii"] = ep.skeleton.radii
    out["skeleton_name"] = np.array(ep.skeleton.name)
    for key in _ARRAY_SHAPES:
        out[key] = getattr(ep, key)
    for key in _OPTIONAL_SHAPES:
        if getattr(ep, key) is not None:
            out[key] = getattr(ep, key)
    out["fingers_in_contact"] = ep.fingers_in_contact
    out["metadata"] = np.array(json.dumps(ep.metadata, sort_keys=True))
    return out


def _atomic_write(path: str, write: Any, suffix: str) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=suffix)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_episode(path: str | os.PathLike[str], episode: Episode) -> None:
    """Writes ``episode`` to ``path`` (.npz) atomically."""
    arrays = _to_arrays(episode)
    _atomic_write(os.fspath(path), lambda f: np.savez_compressed(f, **arrays), ".npz")


def load_episode(path: str | os.PathLike[str]) -> Episode:
    """Reads and validates one episode file; errors name the file and the key."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"episode file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise EpisodeFormatError(f"{path}: not a readable episode file: {e}") from e
    required = [
        "format_version",
        *_STR_FIELDS,
        "frame_rate",
        "fit_error_mm",
        "skeleton_keypoints",
        "skeleton_radii",
        "skeleton_name",
        *_ARRAY_SHAPES,
        "fingers_in_contact",
        "metadata",
    ]
    for key in required:
        if key not in arrays:
            raise _fail(path, key, "is missing")
    version = int(arrays["format_version"])
    if version != FORMAT_VERSION:
        raise _fail(path, "format_version", f"is {version}; this grab_suite reads {FORMAT_VERSION}")
    try:
        skeleton = HandSkeleton(
            arrays["skeleton_keypoints"], arrays["skeleton_radii"], str(arrays["skeleton_name"])
        )
    except ValueError as e:
        raise _fail(path, "skeleton_keypoints", str(e)) from e
    try:
        metadata = json.loads(str(arrays["metadata"]))
    except json.JSONDecodeError as e:
        raise _fail(path, "metadata", f"is not JSON: {e}") from e
    fields = {key: str(arrays[key]) for key in _STR_FIELDS}
    try:
        return Episode(
            **fields,
            frame_rate=float(arrays["frame_rate"]),
            fit_error_mm=float(arrays["fit_error_mm"]),
            skeleton=skeleton,
            **{key: arrays[key] for key in _ARRAY_SHAPES},
            **{key: arrays.get(key) for key in _OPTIONAL_SHAPES},
            fingers_in_contact=arrays["fingers_in_contact"],
            metadata=metadata,
        )
    except EpisodeFormatError as e:
        # Re-raise naming the file instead of the episode id.
        raise EpisodeFormatError(f"{path}: {str(e).split(': ', 1)[1]}") from e


# -- directories, manifests and splits ---------------------------------------


def assign_splits(episodes: Iterable[tuple[str, str]]) -> dict[str, str]:
    """Train/test split, stratified by object and deterministic from the ids.

    Within each object the episode ids are ordered by their SHA-256 digest and
    the first ``round(TEST_FRACTION * n)`` are the test split (thesis Sec.
    3.11: 80/20). The split depends only on the ids, never on order or seed.

    Args:
      episodes: (episode id, object name) pairs.

    Returns:
      episode id -> "train" or "test".
    """
    by_object: dict[str, list[str]] = {}
    for episode_id, object_name in episodes:
        by_object.setdefault(object_name, []).append(episode_id)
    splits = {}
    for ids in by_object.values():
        ranked = sorted(ids, key=lambda i: hashlib.sha256(i.encode()).hexdigest())
        n_test = round(TEST_FRACTION * len(ranked))
        for rank, episode_id in enumerate(ranked):
            splits[episode_id] = "test" if rank < n_test else "train"
    return splits


# Metadata copied into the manifest, when an episode has it (Table 4.1 inputs).
_MANIFEST_METADATA = ("max_linear_acceleration_m_s2", "max_angular_acceleration_rad_s2")


def _manifest_entry(ep: Episode, file: str, split: str) -> dict[str, Any]:
    extra = {k: ep.metadata[k] for k in _MANIFEST_METADATA if k in ep.metadata}
    return extra | {
        "id": ep.id,
        "file": file,
        "subject": ep.subject,
        "object_name": ep.object_name,
        "intent": ep.intent,
        "source": ep.source,
        "split": split,
        "n_frames": ep.n_frames,
        "duration_s": ep.duration_s,
        "fit_error_mm": ep.fit_error_mm,
        "transferred": ep.transferred,
        "transfer_key": ep.transfer_key,
    }


def write_episode_dir(
    directory: str | os.PathLike[str],
    episodes: Sequence[Episode],
    *,
    report: Mapping[str, Any] | None = None,
) -> str:
    """Writes episodes and then their manifest into ``directory``; returns the manifest path.

    Each episode goes to ``episodes/<id>.npz``. The manifest is written last
    and atomically, so a reader never sees a manifest naming missing files.
    """
    directory = os.fspath(directory)
    ids = [ep.id for ep in episodes]
    duplicates = sorted({i for i in ids if ids.count(i) > 1})
    if duplicates:
        raise ValueError(f"duplicate episode ids: {duplicates[:5]}")
    splits = assign_splits((ep.id, ep.object_name) for ep in episodes)
    entries = []
    for ep in episodes:
        file = os.path.join("episodes", f"{ep.id}.npz")
        save_episode(os.path.join(directory, file), ep)
        entries.append(_manifest_entry(ep, file, splits[ep.id]))
    sources = sorted({ep.source for ep in episodes})
    manifest = {
        "format_version": FORMAT_VERSION,
        "sources": sources,
        "n_episodes": len(episodes),
        "episodes": entries,
        "report": dict(report or {}),
    }
    path = os.path.join(directory, MANIFEST)
    text = json.dumps(manifest, indent=1, sort_keys=True).encode()
    _atomic_write(path, lambda f: f.write(text), ".json")
    return path


def read_manifest(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """Reads and checks ``directory/manifest.json``."""
    path = os.path.join(os.fspath(directory), MANIFEST)
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"no episode manifest at {path}; convert GRAB with `grab-suite convert` or "
            f"synthesise episodes with `grab-suite synthesize`"
        )
    try:
        with open(path, encoding="utf-8") as f:
            manifest = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise EpisodeFormatError(f"{path}: not valid JSON: {e}") from e
    for key in ("format_version", "episodes"):
        if key not in manifest:
            raise _fail(path, key, "is missing")
    if manifest["format_version"] != FORMAT_VERSION:
        raise _fail(
            path,
            "format_version",
            f"is {manifest['format_version']}; this grab_suite reads {FORMAT_VERSION}",
        )
    for i, entry in enumerate(manifest["episodes"]):
        for key in ("id", "file", "object_name", "intent", "split"):
            if key not in entry:
                raise _fail(path, f"episodes[{i}].{key}", "is missing")
    return manifest


def embedded_episodes_dir() -> str:
    """The synthetic episode set shipped in ``grab_suite.mjcf_assets``."""
    return str(resources.files("grab_suite.mjcf_assets").joinpath("episodes"))


def load_episodes(
    source: str | os.PathLike[str] | None = None,
    split: str = "all",
    objects: Sequence[str] | None = None,
    intents: Sequence[str] | None = None,
) -> list[Episode]:
    """Loads a directory of episodes.

    Args:
      source: A directory with a ``manifest.json``; if None, the directory in
        ``$GRAB_SUITE_EPISODES`` or else the embedded synthetic set.
      split: ``"all"``, ``"train"`` or ``"test"``. The split is computed over
        the whole directory before filtering, so filters never move an
        episode between splits.
      objects: Keep only these object names.
      intents: Keep only these intents.

    Returns:
      The episodes, sorted by id.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
    for name in objects or ():
        if name not in OBJECT_NAMES:
            raise ValueError(f"unknown object {name!r}; valid: {', '.join(OBJECT_NAMES)}")
    for name in intents or ():
        if name not in INTENTS:
            raise ValueError(f"unknown intent {name!r}; valid: {', '.join(INTENTS)}")
    if source is None:
        source = os.environ.get(EPISODES_ENV_VAR) or embedded_episodes_dir()
    directory = os.fspath(source)
    manifest = read_manifest(directory)
    episodes = []
    for entry in sorted(manifest["episodes"], key=lambda e: e["id"]):
        if split != "all" and entry["split"] != split:
            continue
        if objects is not None and entry["object_name"] not in objects:
            continue
        if intents is not None and entry["intent"] not in intents:
            continue
        episode = load_episode(os.path.join(directory, entry["file"]))
        if episode.id != entry["id"]:
            raise EpisodeFormatError(
                f"{os.path.join(directory, entry['file'])}: key 'id': is {episode.id!r} but the "
                f"manifest lists {entry['id']!r}"
            )
        episodes.append(episode)
    return episodes
