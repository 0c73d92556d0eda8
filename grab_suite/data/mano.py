"""MANO right-hand model: a chumpy-free loader and a NumPy forward pass.

GRAB (Taheri et al., ECCV 2020) stores its hands as MANO parameters (Romero et
al., "Embodied Hands", SIGGRAPH Asia 2017). This module reads the official
``MANO_RIGHT.pkl`` and evaluates MANO's linear blend skinning in NumPy, so the
suite needs neither torch nor chumpy to turn a GRAB sequence into hand joints.

The official pickle was written with Python 2 and holds ``chumpy`` objects,
and chumpy no longer imports with current NumPy. :func:`load_mano` therefore
never imports chumpy: its unpickler swaps every ``chumpy.*`` class for a small
stand-in that only records the pickled state, and the arrays are taken out of
those states afterwards. The unpickler also refuses any global that is not
one of the few NumPy, SciPy-sparse and built-in names a MANO pickle uses, so
a corrupt or foreign file fails with a :class:`ValueError` instead of
importing arbitrary code.

The forward pass follows the MANO/SMPL formulation (Loper et al., "SMPL",
SIGGRAPH Asia 2015, Sec. 3; Romero et al. 2017, Sec. 4) as implemented by the
``smplx`` package's ``smplx.lbs.lbs``, with ``flat_hand_mean=True`` semantics:
``hand_pose`` is used as given and ``hands_mean`` is not added. Callers that
hold poses relative to the mean hand add ``model.hands_mean`` themselves.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import types
from collections.abc import Mapping
from typing import Any

import numpy as np
import scipy.sparse
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from grab_suite.data._pickle import RestrictedUnpickler

__all__ = [
    "MANO_JOINT_NAMES",
    "REGISTRATION_URL",
    "TIP_VERTEX_IDS",
    "ManoModel",
    "ManoOutput",
    "load_mano",
    "mano_forward",
    "pca_to_full_pose",
]

# Where the MANO model files are licensed and downloaded (MANO project page).
REGISTRATION_URL = "https://mano.is.tue.mpg.de"

# The right-hand model file's name, as distributed on REGISTRATION_URL (and
# as smplx's ``MANO`` class expects it inside a model folder).
MODEL_FILENAME = "MANO_RIGHT.pkl"

# Sub-folders of a model folder also searched for MODEL_FILENAME: the MANO
# download unpacks to ``mano_v*/models/``, and smplx's ``smplx.create`` looks
# under ``<model_path>/mano/``.
_MODEL_SUBDIRS = ("", "mano", "models")

# Sizes of the MANO model: 778 vertices, 16 kinematic joints (wrist + 3 per
# finger), 15 articulated finger joints with 3 axis-angle values each, and
# pose blend shapes over the 9 entries of (R - I) of each finger joint
# (Romero et al. 2017, Sec. 4; the array shapes of MANO_RIGHT.pkl).
NUM_VERTICES = 778
NUM_KINEMATIC_JOINTS = 16
NUM_FINGER_JOINTS = 15
HAND_POSE_DIM = 3 * NUM_FINGER_JOINTS  # 45
NUM_POSE_BLEND_SHAPES = 9 * NUM_FINGER_JOINTS  # 135

# Fingertip vertices of the MANO mesh, from smplx's ``VERTEX_IDS['mano']``
# (smplx/vertex_ids.py, smplx 0.1.28), the ids smplx and GRAB's tooling use
# for MANO's "extra" tip joints. MANO itself has no tip joints, so the choice
# of vertex is a convention; we use smplx's so that our joints match its.
TIP_VERTEX_IDS: Mapping[str, int] = types.MappingProxyType(
    {"thumb": 744, "index": 320, "middle": 443, "ring": 554, "pinky": 671}
)

# Order of the tips appended after the kinematic joints: smplx's order.
_TIP_ORDER = ("thumb", "index", "middle", "ring", "pinky")

# Joint names of ManoOutput.joints. The first 16 follow MANO's kinematic
# order (wrist, then index, middle, pinky, ring, thumb; smplx's
# ``joint_names.JOINT_NAMES`` "right_*" hand entries); the tips follow.
MANO_JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    *(
        f"{finger}{k}"
        for finger in ("index", "middle", "pinky", "ring", "thumb")
        for k in (1, 2, 3)
    ),
    *(f"{finger}_tip" for finger in _TIP_ORDER),
)

# Keys of MANO_RIGHT.pkl this module reads (the official pickle's keys).
_REQUIRED_KEYS = (
    "v_template",
    "shapedirs",
    "posedirs",
    "J_regressor",
    "weights",
    "kintree_table",
    "f",
    "hands_components",
    "hands_mean",
)


# --------------------------------------------------------------------------
# Model and loading
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ManoModel:
    """The arrays of a MANO hand model, as plain read-only NumPy arrays.

    Attributes:
      v_template: (778, 3) template mesh vertices in metres.
      shapedirs: (778, 3, S) shape blend shapes (S = 10 for official MANO).
      posedirs: (778, 3, 135) pose blend shapes.
      J_regressor: (16, 778) dense joint regressor.
      weights: (778, 16) skinning weights.
      parents: (16,) parent of each joint, -1 for the root (the wrist); from
        ``kintree_table[0]``.
      faces: (F, 3) triangle vertex indices (F = 1538 for official MANO).
      hands_components: (45, 45) PCA basis of the finger pose, one component
        per row.
      hands_mean: (45,) mean finger pose (not used by :func:`mano_forward`).
      source: Path of the pickle the model came from.
    """

    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray
    J_regressor: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    faces: np.ndarray
    hands_components: np.ndarray
    hands_mean: np.ndarray
    source: str


class _ChumpyStandIn:
    """Stand-in for any pickled ``chumpy`` object: keeps its pickled state."""

    chumpy_class = "chumpy.?"

    def __new__(cls, *args: Any, **kwargs: Any) -> _ChumpyStandIn:
        obj = super().__new__(cls)
        obj.args = args
        obj.state = None
        return obj

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        self.state = state


@functools.cache
def _chumpy_stand_in(module: str, name: str) -> type:
    """One stand-in class per chumpy class, named after it for error messages."""
    return type(name, (_ChumpyStandIn,), {"chumpy_class": f"{module}.{name}"})


class _ManoUnpickler(RestrictedUnpickler):
    """Adds chumpy stand-ins and scipy.sparse matrices to the restricted unpickler."""

    allowed = "a NumPy, scipy.sparse or chumpy class"

    def find_class(self, module: str, name: str) -> Any:
        if module == "chumpy" or module.startswith("chumpy."):
            return _chumpy_stand_in(module, name)
        if module.startswith("scipy.sparse") and name.endswith(("_matrix", "_array")):
            # Old pickles name private or deprecated modules (scipy.sparse.csc);
            # the public namespace has every format class.
            cls = getattr(scipy.sparse, name, None)
            if isinstance(cls, type):
                return cls
        return super().find_class(module, name)


def _candidate_paths(path: str | os.PathLike) -> list[str]:
    path = os.fspath(path)
    if os.path.isdir(path):
        return [os.path.join(path, sub, MODEL_FILENAME) for sub in _MODEL_SUBDIRS]
    return [path]


def _missing_model_error(looked_at: list[str]) -> FileNotFoundError:
    listed = "\n".join(f"  {p}" for p in looked_at)
    return FileNotFoundError(
        f"MANO model file not found; looked at:\n{listed}\n"
        f"MANO's licence does not allow redistributing it: register at {REGISTRATION_URL}, "
        f"download the MANO models, and pass the path of {MODEL_FILENAME} (the right-hand "
        f"model file, which must be named {MODEL_FILENAME} when a folder is given) or of the "
        "folder that holds it."
    )


def _sparse_to_dense(value: Any, source: str, key: str) -> np.ndarray:
    """A scipy.sparse matrix (MANO's J_regressor) as a dense array."""
    try:
        return np.asarray(value.toarray())
    except Exception as err:
        raise ValueError(f"{source}: cannot convert sparse {key!r} to an array: {err}") from err


def _chumpy_to_array(obj: _ChumpyStandIn, source: str, key: str) -> Any:
    """The array a chumpy object holds (a ``Ch`` keeps it in state ``'x'``)."""
    state = obj.state
    # BUILD may pass (dict_state, slot_state); the dict is what chumpy pickles.
    dicts = [state] if isinstance(state, dict) else []
    if isinstance(state, tuple):
        dicts = [s for s in state if isinstance(s, dict)]
    for candidate in dicts:
        if "x" in candidate:
            return candidate["x"]
    keys = sorted(k for d in dicts for k in d) if dicts else []
    raise ValueError(
        f"{source}: key {key!r} holds a chumpy {obj.chumpy_class} object with no recoverable "
        f"array (its pickled state has no 'x'; state keys: {keys}). Only plain chumpy Ch "
        "values can be read without chumpy; re-save the model with plain NumPy arrays."
    )


def _to_array(value: Any, source: str, key: str) -> np.ndarray:
    """Converts a pickled value (chumpy, sparse or array-like) to an ndarray."""
    for _ in range(8):  # a Ch's 'x' may itself be wrapped; unwrap a few levels
        if isinstance(value, _ChumpyStandIn):
            value = _chumpy_to_array(value, source, key)
        elif scipy.sparse.issparse(value):
            value = _sparse_to_dense(value, source, key)
        else:
            break
    try:
        array = np.asarray(value)
    except Exception as err:
        raise ValueError(f"{source}: key {key!r} is not an array: {err}") from err
    if array.dtype == object or not (
        np.issubdtype(array.dtype, np.number) or np.issubdtype(array.dtype, np.bool_)
    ):
        raise ValueError(
            f"{source}: key {key!r} is not a numeric array "
            f"(got {type(value).__name__} with dtype {array.dtype})"
        )
    return array


def _float_array(data: Mapping[str, Any], key: str, shape: tuple[int | None, ...], source: str):
    """``data[key]`` as a finite float64 array of the given shape (None: any)."""
    array = _to_array(data[key], source, key).astype(np.float64)
    if array.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(array.shape, shape)
    ):
        want_str = "(" + ", ".join("S" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{source}: key {key!r} has shape {array.shape}, expected {want_str}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{source}: key {key!r} has non-finite values")
    return array


def _read_only(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array)
    array.flags.writeable = False
    return array


def load_mano(path: str | os.PathLike) -> ManoModel:
    """Loads the MANO right-hand model from the official pickle.

    Args:
      path: ``MANO_RIGHT.pkl`` itself, or a folder holding it directly or in
        a ``mano/`` or ``models/`` sub-folder.

    Returns:
      The model's arrays, converted from chumpy and scipy.sparse to plain
      read-only NumPy arrays.

    Raises:
      FileNotFoundError: No model file at ``path``; the message says where to
        get one.
      ValueError: The file is not a readable pickle, or a key is missing, has
        the wrong shape or holds non-finite values; the message names the
        file and the key.
    """
    looked_at = _candidate_paths(path)
    source = next((p for p in looked_at if os.path.isfile(p)), None)
    if source is None:
        raise _missing_model_error(looked_at)

    with open(source, "rb") as f:
        try:
            # The official file is a Python 2 pickle: latin1 keeps its byte
            # strings (NumPy buffers) intact, as NumPy's docs advise.
            data = _ManoUnpickler(f, encoding="latin1").load()
        except Exception as err:
            raise ValueError(
                f"{source}: not a readable MANO pickle ({type(err).__name__}: {err})"
            ) from err
    if not isinstance(data, Mapping):
        raise ValueError(f"{source}: expected a dict of model arrays, got {type(data).__name__}")
    for key in _REQUIRED_KEYS:
        if key not in data:
            raise ValueError(f"{source}: key {key!r} is missing from the MANO pickle")

    v, j = NUM_VERTICES, NUM_KINEMATIC_JOINTS
    v_template = _float_array(data, "v_template", (v, 3), source)
    shapedirs = _float_array(data, "shapedirs", (v, 3, None), source)
    posedirs = _float_array(data, "posedirs", (v, 3, NUM_POSE_BLEND_SHAPES), source)
    j_regressor = _float_array(data, "J_regressor", (j, v), source)
    weights = _float_array(data, "weights", (v, j), source)
    hands_components = _float_array(
        data, "hands_components", (HAND_POSE_DIM, HAND_POSE_DIM), source
    )
    hands_mean = _float_array(data, "hands_mean", (HAND_POSE_DIM,), source)

    kintree = _to_array(data["kintree_table"], source, "kintree_table")
    if kintree.shape != (2, j) or not np.issubdtype(kintree.dtype, np.integer):
        raise ValueError(
            f"{source}: key 'kintree_table' must be a (2, {j}) integer array, "
            f"got shape {kintree.shape} and dtype {kintree.dtype}"
        )
    # MANO stores the root's parent as the largest uint32 (4294967295); the
    # other parents must precede their children for the kinematic chain.
    parents = kintree[0].astype(np.int64)
    parents[0] = -1
    if not all(0 <= parents[i] < i for i in range(1, j)):
        raise ValueError(
            f"{source}: key 'kintree_table' row 0 is not a parent list with each parent "
            f"before its child: {parents.tolist()}"
        )

    faces = _to_array(data["f"], source, "f")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(
            f"{source}: key 'f' must be an (F, 3) integer array, "
            f"got shape {faces.shape} and dtype {faces.dtype}"
        )
    if faces.size and (faces.min() < 0 or faces.max() >= v):
        raise ValueError(f"{source}: key 'f' has vertex indices outside [0, {v})")

    return ManoModel(
        v_template=_read_only(v_template),
        shapedirs=_read_only(shapedirs),
        posedirs=_read_only(posedirs),
        J_regressor=_read_only(j_regressor),
        weights=_read_only(weights),
        parents=_read_only(parents),
        faces=_read_only(faces.astype(np.int64)),
        hands_components=_read_only(hands_components),
        hands_mean=_read_only(hands_mean),
        source=source,
    )


# --------------------------------------------------------------------------
# Forward pass
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ManoOutput:
    """Posed MANO hand.

    Attributes:
      vertices: (T, 778, 3) posed mesh vertices in metres.
      joints: (T, 21, 3) the 16 kinematic joints in MANO order, then the
        fingertip vertices of TIP_VERTEX_IDS in the order thumb, index,
        middle, ring, pinky; names in MANO_JOINT_NAMES.
    """

    vertices: np.ndarray
    joints: np.ndarray


def _batched(name: str, value: ArrayLike, width: int) -> np.ndarray:
    """``value`` as a (N, width) float array; a 1-D input gives N = 1."""
    array = np.asarray(value, dtype=np.float64)
    if array.ndim == 1:
        array = array[None]
    if array.ndim != 2 or array.shape[1] != width:
        raise ValueError(f"{name} must have shape (T, {width}) or ({width},), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} has non-finite values")
    return array


def mano_forward(
    model: ManoModel,
    *,
    global_orient: ArrayLike,
    hand_pose: ArrayLike,
    betas: ArrayLike | None = None,
    transl: ArrayLike | None = None,
    v_template: ArrayLike | None = None,
) -> ManoOutput:
    """Poses the MANO hand by linear blend skinning.

    Per frame: v_shaped = v_template + shapedirs . betas; joints J =
    J_regressor @ v_shaped; rotations R_i = exp(pose_i); v_posed = v_shaped +
    posedirs . vec(R_1..15 - I); world transforms along the kinematic chain;
    each vertex moved by its weights' blend of the joints' transforms relative
    to their rest poses; finally everything shifted by ``transl``. This is
    smplx's ``lbs`` (``MANO(flat_hand_mean=True, use_pca=False)``).

    Args:
      model: The loaded model.
      global_orient: (T, 3) or (3,) axis-angle rotation of the wrist.
      hand_pose: (T, 45) or (45,) axis-angle rotations of the 15 finger joints
        in MANO order, used as given (``hands_mean`` is not added).
      betas: (S',) or (T, S') shape coefficients with S' <= S; None: zeros.
      transl: (T, 3) or (3,) translation in metres; None: zeros.
      v_template: (778, 3) per-subject template replacing
        ``model.v_template`` (GRAB gives each subject's hand template).

    Returns:
      The posed vertices and 21 joints. Inputs given as 1-D arrays are shared
      by all T frames; T is 1 when every input is 1-D.

    Raises:
      ValueError: An input has the wrong shape, or the batch sizes disagree.
    """
    orient = _batched("global_orient", global_orient, 3)
    pose = _batched("hand_pose", hand_pose, HAND_POSE_DIM)
    num_betas_max = model.shapedirs.shape[2]
    if betas is None:
        shape = np.zeros((1, num_betas_max))
    else:
        shape = np.asarray(betas, dtype=np.float64)
        width = shape.shape[-1] if shape.ndim in (1, 2) else -1
        if not 0 < width <= num_betas_max:
            raise ValueError(
                f"betas must have shape (S,) or (T, S) with S <= {num_betas_max}, got {shape.shape}"
            )
        shape = _batched("betas", shape, width)
    shift = np.zeros((1, 3)) if transl is None else _batched("transl", transl, 3)
    template = model.v_template
    if v_template is not None:
        template = np.asarray(v_template, dtype=np.float64)
        if template.shape != (NUM_VERTICES, 3):
            raise ValueError(
                f"v_template must have shape ({NUM_VERTICES}, 3), got {template.shape}"
            )

    inputs = {"global_orient": orient, "hand_pose": pose, "betas": shape, "transl": shift}
    try:
        (frames,) = np.broadcast_shapes(*((a.shape[0],) for a in inputs.values()))
    except ValueError:
        sizes = {name: a.shape[0] for name, a in inputs.items()}
        raise ValueError(f"inputs have different numbers of frames: {sizes}") from None
    orient, pose, shape, shift = (np.broadcast_to(a, (frames, a.shape[1])) for a in inputs.values())

    # Shape: rest vertices and rest joints of this hand.
    v_shaped = template + np.einsum("vck,tk->tvc", model.shapedirs[:, :, : shape.shape[1]], shape)
    rest_joints = np.einsum("jv,tvc->tjc", model.J_regressor, v_shaped)

    # Pose: one rotation per kinematic joint, the wrist first.
    rotvecs = np.concatenate([orient[:, None], pose.reshape(frames, NUM_FINGER_JOINTS, 3)], axis=1)
    rotations = Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_matrix()
    rotations = rotations.reshape(frames, NUM_KINEMATIC_JOINTS, 3, 3)
    pose_feature = (rotations[:, 1:] - np.eye(3)).reshape(frames, NUM_POSE_BLEND_SHAPES)
    v_posed = v_shaped + np.einsum("vck,tk->tvc", model.posedirs, pose_feature)

    # Kinematic chain: each joint rotates about its rest position relative to
    # its parent; compose parent-first (parents precede children).
    parents = model.parents
    offsets = rest_joints.copy()
    offsets[:, 1:] -= rest_joints[:, parents[1:]]
    world_rot = np.empty_like(rotations)
    world_pos = np.empty_like(rest_joints)
    world_rot[:, 0], world_pos[:, 0] = rotations[:, 0], offsets[:, 0]
    for i in range(1, NUM_KINEMATIC_JOINTS):
        p = parents[i]
        world_rot[:, i] = world_rot[:, p] @ rotations[:, i]
        world_pos[:, i] = world_pos[:, p] + np.einsum("tab,tb->ta", world_rot[:, p], offsets[:, i])

    # Skinning: transforms relative to the rest pose, blended per vertex.
    rel_pos = world_pos - np.einsum("tjab,tjb->tja", world_rot, rest_joints)
    blend_rot = np.einsum("vj,tjab->tvab", model.weights, world_rot)
    blend_pos = np.einsum("vj,tja->tva", model.weights, rel_pos)
    vertices = np.einsum("tvab,tvb->tva", blend_rot, v_posed) + blend_pos

    vertices += shift[:, None]
    tips = vertices[:, [TIP_VERTEX_IDS[name] for name in _TIP_ORDER]]
    joints = np.concatenate([world_pos + shift[:, None], tips], axis=1)
    return ManoOutput(vertices=vertices, joints=joints)


def pca_to_full_pose(model: ManoModel, pca_coeffs: ArrayLike) -> np.ndarray:
    """Converts PCA finger-pose coefficients to the 45-d axis-angle pose.

    GRAB stores a PCA ``hand_pose`` (24 coefficients) beside the 45-d
    ``fullpose``. As in smplx with ``flat_hand_mean=True``, the pose is
    ``pca_coeffs @ hands_components[:n]`` with no mean added, which is the
    ``hand_pose`` :func:`mano_forward` expects.

    Args:
      model: The loaded model.
      pca_coeffs: (T, n) or (n,) coefficients, n <= 45.

    Returns:
      (T, 45) finger poses; T = 1 for a 1-D input.
    """
    coeffs = np.asarray(pca_coeffs, dtype=np.float64)
    if coeffs.ndim == 1:
        coeffs = coeffs[None]
    if coeffs.ndim != 2 or not 0 < coeffs.shape[1] <= HAND_POSE_DIM:
        raise ValueError(f"pca_coeffs must have shape (T, n) with 0 < n <= 45, got {coeffs.shape}")
    return coeffs @ model.hands_components[: coeffs.shape[1]]
