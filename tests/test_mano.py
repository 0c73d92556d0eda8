"""Tests for grab_suite.data.mano: the chumpy-free loader and the forward pass.

The real MANO model may not be redistributed, so the fixture writes a
synthetic model in MANO's own pickle format: the same keys, shapes and
parent structure, J_regressor as a scipy.sparse matrix, and the arrays
MANO wraps in chumpy wrapped here in a stand-in ``chumpy.ch.Ch`` class that
exists only while the pickle is written.
"""

from __future__ import annotations

import contextlib
import dataclasses
import pickle
import sys
import types
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse
from scipy.spatial.transform import Rotation

from grab_suite.data import mano

# MANO's kinematic tree (kintree_table[0] of MANO_RIGHT.pkl, as smplx reads
# it): wrist, then index, middle, pinky, ring, thumb, three joints each.
MANO_PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]
# MANO stores the root's parent as the largest uint32.
ROOT_PARENT_SENTINEL = 4294967295
# Number of faces of the MANO mesh (Romero et al. 2017; MANO_RIGHT.pkl 'f').
NUM_FACES = 1538
# Vertices each synthetic joint regressor row averages over (MANO's rows are
# sparse convex combinations of nearby vertices).
VERTICES_PER_JOINT = 6
# The arrays the official pickle holds as chumpy objects (the ones smplx's
# loader has to un-chumpy); kept as chumpy stand-ins here too.
CHUMPY_KEYS = ("v_template", "shapedirs", "posedirs", "weights")


def _model_arrays(seed: int = 0) -> dict[str, object]:
    """Random but valid MANO arrays (J_regressor sparse, as in MANO)."""
    rng = np.random.default_rng(seed)
    nv, nj = mano.NUM_VERTICES, mano.NUM_KINEMATIC_JOINTS
    # A hand-sized blob: about 0.1 m across.
    v_template = rng.uniform(-0.05, 0.05, size=(nv, 3)) * np.array([1.0, 0.4, 0.8])
    regressor = np.zeros((nj, nv))
    for j in range(nj):
        ids = rng.choice(nv, size=VERTICES_PER_JOINT, replace=False)
        regressor[j, ids] = rng.dirichlet(np.ones(VERTICES_PER_JOINT))
    kintree = np.array([MANO_PARENTS, list(range(nj))], dtype=np.int64)
    kintree[0, 0] = ROOT_PARENT_SENTINEL
    components, _ = np.linalg.qr(rng.normal(size=(45, 45)))
    return {
        "v_template": v_template,
        "shapedirs": rng.normal(scale=1e-3, size=(nv, 3, 10)),
        "posedirs": rng.normal(scale=1e-3, size=(nv, 3, mano.NUM_POSE_BLEND_SHAPES)),
        "J_regressor": scipy.sparse.csc_matrix(regressor),
        "weights": rng.dirichlet(0.3 * np.ones(nj), size=nv),
        "kintree_table": kintree,
        "f": rng.integers(0, nv, size=(NUM_FACES, 3)).astype(np.uint32),
        "hands_components": components,
        "hands_mean": rng.normal(scale=0.1, size=45),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


@contextlib.contextmanager
def _fake_chumpy() -> Iterator[types.SimpleNamespace]:
    """Puts fake ``chumpy`` and ``chumpy.ch`` modules in sys.modules, then removes them.

    Yields their classes: ``Ch`` pickles as ``chumpy.ch.Ch`` with state
    ``{'x': array}`` (REDUCE + BUILD), ``Add`` as ``chumpy.ch_ops.add`` with
    state ``{'a': ..., 'b': ...}`` (NEWOBJ + BUILD), a derived chumpy
    expression that holds no value of its own.
    """

    class Ch:
        def __init__(self, x: np.ndarray) -> None:
            self.x = x

        def __reduce__(self):
            return (Ch, (), {"x": self.x})

    class Add:
        def __init__(self, a: object, b: object) -> None:
            self.a, self.b = a, b

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    Add.__module__, Add.__qualname__ = "chumpy.ch_ops", "add"
    modules = {
        "chumpy": types.ModuleType("chumpy"),
        "chumpy.ch": types.ModuleType("chumpy.ch"),
        "chumpy.ch_ops": types.ModuleType("chumpy.ch_ops"),
    }
    modules["chumpy.ch"].Ch = Ch
    modules["chumpy.ch_ops"].add = Add
    absent = object()
    saved = {name: sys.modules.get(name, absent) for name in modules}
    sys.modules.update(modules)
    try:
        yield types.SimpleNamespace(Ch=Ch, Add=Add)
    finally:
        for name, module in saved.items():
            if module is absent:
                del sys.modules[name]
            else:
                sys.modules[name] = module


def _write_pickle(path: Path, data: dict[str, object]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump(data, f, protocol=2)
    return path


def _write_chumpy_pickle(path: Path, arrays: dict[str, object]) -> Path:
    """Writes ``arrays`` with the CHUMPY_KEYS wrapped in chumpy.ch.Ch."""
    with _fake_chumpy() as chumpy:
        data = {k: chumpy.Ch(v) if k in CHUMPY_KEYS else v for k, v in arrays.items()}
        _write_pickle(path, data)
    return path


@pytest.fixture(scope="module")
def model_files(tmp_path_factory: pytest.TempPathFactory) -> types.SimpleNamespace:
    """A chumpy-format MANO_RIGHT.pkl, a plain-NumPy copy for smplx, and the arrays."""
    root = tmp_path_factory.mktemp("mano")
    arrays = _model_arrays()
    chumpy_file = _write_chumpy_pickle(root / "chumpy" / mano.MODEL_FILENAME, arrays)
    # smplx unpickles with the stock pickle module, which would need chumpy
    # importable; it gets the same model with plain arrays instead.
    plain_file = _write_pickle(root / "plain" / mano.MODEL_FILENAME, arrays)
    assert "chumpy" not in sys.modules and "chumpy.ch" not in sys.modules
    return types.SimpleNamespace(
        chumpy_file=chumpy_file, plain_dir=plain_file.parent, arrays=arrays
    )


@pytest.fixture
def no_chumpy(monkeypatch: pytest.MonkeyPatch) -> None:
    """Makes ``import chumpy`` fail, proving the loader never needs it."""
    monkeypatch.setitem(sys.modules, "chumpy", None)


@pytest.fixture
def model(model_files: types.SimpleNamespace, no_chumpy: None) -> mano.ManoModel:
    return mano.load_mano(model_files.chumpy_file)


def _random_pose(rng: np.random.Generator, frames: int) -> dict[str, np.ndarray]:
    return {
        "global_orient": rng.normal(scale=1.0, size=(frames, 3)),
        "hand_pose": rng.normal(scale=0.5, size=(frames, 45)),
        "betas": rng.normal(scale=1.0, size=(frames, 10)),
        "transl": rng.normal(scale=0.2, size=(frames, 3)),
    }


# --------------------------------------------------------------------------
# Constants
# --------------------------------------------------------------------------


def test_joint_names_and_tips() -> None:
    assert len(mano.MANO_JOINT_NAMES) == 21
    assert len(set(mano.MANO_JOINT_NAMES)) == 21
    assert mano.MANO_JOINT_NAMES[:4] == ("wrist", "index1", "index2", "index3")
    assert mano.MANO_JOINT_NAMES[13:16] == ("thumb1", "thumb2", "thumb3")
    assert mano.MANO_JOINT_NAMES[16:] == (
        "thumb_tip",
        "index_tip",
        "middle_tip",
        "ring_tip",
        "pinky_tip",
    )
    assert dict(mano.TIP_VERTEX_IDS) == {
        "thumb": 744,
        "index": 320,
        "middle": 443,
        "ring": 554,
        "pinky": 671,
    }


# --------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------


def test_load_chumpy_pickle_without_chumpy(
    model_files: types.SimpleNamespace, model: mano.ManoModel
) -> None:
    arrays = model_files.arrays
    for key in CHUMPY_KEYS:
        value = getattr(model, key)
        assert type(value) is np.ndarray and value.dtype == np.float64, key
        np.testing.assert_array_equal(value, arrays[key], err_msg=key)
    assert type(model.J_regressor) is np.ndarray
    np.testing.assert_array_equal(model.J_regressor, arrays["J_regressor"].toarray())
    np.testing.assert_array_equal(model.parents, MANO_PARENTS)
    np.testing.assert_array_equal(model.faces, arrays["f"])
    assert np.issubdtype(model.faces.dtype, np.integer)
    np.testing.assert_array_equal(model.hands_components, arrays["hands_components"])
    np.testing.assert_array_equal(model.hands_mean, arrays["hands_mean"])
    assert model.source == str(model_files.chumpy_file)
    assert not model.v_template.flags.writeable
    assert sys.modules["chumpy"] is None  # the loader imported no chumpy


@pytest.mark.parametrize("subdir", ["", "mano", "models"])
def test_load_from_folder(
    tmp_path: Path, model_files: types.SimpleNamespace, subdir: str, no_chumpy: None
) -> None:
    target = tmp_path / subdir / mano.MODEL_FILENAME
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(model_files.chumpy_file.read_bytes())
    assert mano.load_mano(tmp_path).source == str(target)


def test_missing_file_says_where_to_get_mano(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError) as info:
        mano.load_mano(tmp_path)
    message = str(info.value)
    assert mano.REGISTRATION_URL in message
    assert "MANO_RIGHT.pkl" in message
    assert str(tmp_path / "models" / "MANO_RIGHT.pkl") in message
    with pytest.raises(FileNotFoundError, match="MANO_RIGHT.pkl"):
        mano.load_mano(tmp_path / "nope.pkl")


def test_corrupt_file(tmp_path: Path) -> None:
    path = tmp_path / mano.MODEL_FILENAME
    path.write_bytes(np.random.default_rng(1).bytes(4096))
    with pytest.raises(ValueError) as info:
        mano.load_mano(path)
    assert str(path) in str(info.value)


def test_foreign_global_is_refused(tmp_path: Path) -> None:
    # A pickle that would call os.system: refused, not run.
    path = tmp_path / mano.MODEL_FILENAME
    path.write_bytes(b"cos\nsystem\n(S'true'\ntR.")
    with pytest.raises(ValueError, match=r"os\.system"):
        mano.load_mano(path)


def test_missing_key(tmp_path: Path, model_files: types.SimpleNamespace) -> None:
    arrays = dict(model_files.arrays)
    del arrays["J_regressor"]
    path = _write_pickle(tmp_path / mano.MODEL_FILENAME, arrays)
    with pytest.raises(ValueError, match="'J_regressor'") as info:
        mano.load_mano(path)
    assert str(path) in str(info.value)


def test_wrong_shape(tmp_path: Path, model_files: types.SimpleNamespace) -> None:
    arrays = dict(model_files.arrays, v_template=np.zeros((777, 3)))
    path = _write_chumpy_pickle(tmp_path / mano.MODEL_FILENAME, arrays)
    with pytest.raises(ValueError, match="'v_template'") as info:
        mano.load_mano(path)
    assert str(path) in str(info.value)


def test_non_finite(tmp_path: Path, model_files: types.SimpleNamespace) -> None:
    weights = model_files.arrays["weights"].copy()
    weights[3, 2] = np.nan
    path = _write_pickle(tmp_path / mano.MODEL_FILENAME, dict(model_files.arrays, weights=weights))
    with pytest.raises(ValueError, match="'weights'.*non-finite"):
        mano.load_mano(path)


def test_chumpy_object_without_value(tmp_path: Path, model_files: types.SimpleNamespace) -> None:
    path = tmp_path / mano.MODEL_FILENAME
    with _fake_chumpy() as chumpy:
        shapedirs = model_files.arrays["shapedirs"]
        data = dict(model_files.arrays, shapedirs=chumpy.Add(shapedirs, shapedirs))
        _write_pickle(path, data)
    with pytest.raises(ValueError, match=r"'shapedirs'.*chumpy\.ch_ops\.add"):
        mano.load_mano(path)


# --------------------------------------------------------------------------
# Forward pass
# --------------------------------------------------------------------------


def test_rest_pose(model: mano.ManoModel) -> None:
    transl = np.array([0.1, -0.2, 0.3])
    out = mano.mano_forward(
        model, global_orient=np.zeros(3), hand_pose=np.zeros((2, 45)), transl=transl
    )
    assert out.vertices.shape == (2, 778, 3) and out.joints.shape == (2, 21, 3)
    rest_joints = model.J_regressor @ model.v_template
    expected_joints = np.broadcast_to(rest_joints + transl, (2, 16, 3))
    expected_vertices = np.broadcast_to(model.v_template + transl, (2, 778, 3))
    np.testing.assert_allclose(out.joints[:, :16], expected_joints, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.vertices, expected_vertices, rtol=0, atol=1e-12)
    tips = [mano.TIP_VERTEX_IDS[f] for f in ("thumb", "index", "middle", "ring", "pinky")]
    np.testing.assert_array_equal(out.joints[:, 16:], out.vertices[:, tips])


def test_subject_template_replaces_model_template(model: mano.ManoModel) -> None:
    template = model.v_template * 1.1 + 0.01
    out = mano.mano_forward(
        model, global_orient=np.zeros(3), hand_pose=np.zeros(45), v_template=template
    )
    np.testing.assert_allclose(out.vertices[0], template, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.joints[0, :16], model.J_regressor @ template, rtol=0, atol=1e-12)


def test_rigid_global_motion(model: mano.ManoModel) -> None:
    """With fingers at rest, the hand turns rigidly about the wrist."""
    rotvec = np.array([0.3, -1.1, 0.7])
    out = mano.mano_forward(model, global_orient=rotvec, hand_pose=np.zeros(45))
    wrist = model.J_regressor[0] @ model.v_template
    expected = (model.v_template - wrist) @ Rotation.from_rotvec(rotvec).as_matrix().T + wrist
    np.testing.assert_allclose(out.vertices[0], expected, rtol=0, atol=1e-12)


def test_batch_mismatch_is_an_error(model: mano.ManoModel) -> None:
    with pytest.raises(ValueError, match="frames"):
        mano.mano_forward(model, global_orient=np.zeros((2, 3)), hand_pose=np.zeros((3, 45)))
    with pytest.raises(ValueError, match="hand_pose"):
        mano.mano_forward(model, global_orient=np.zeros(3), hand_pose=np.zeros(24))


def test_matches_smplx(model_files: types.SimpleNamespace, model: mano.ManoModel) -> None:
    smplx = pytest.importorskip("smplx")
    torch = pytest.importorskip("torch")
    frames = 4
    layer = smplx.MANO(
        model_path=str(model_files.plain_dir),
        is_rhand=True,
        use_pca=False,
        flat_hand_mean=True,
        num_betas=10,
        batch_size=frames,
        dtype=torch.float64,
    )
    pose = _random_pose(np.random.default_rng(7), frames)
    with torch.no_grad():
        ref = layer(**{k: torch.from_numpy(v) for k, v in pose.items()})
    ref_vertices = ref.vertices.numpy()
    ref_joints = ref.joints.numpy()
    # smplx 0.1.28's MANO.forward returns only the 16 kinematic joints: the
    # vertex_joint_selector call that would append the TIP_VERTEX_IDS tips is
    # commented out. Append them from smplx's own vertices for the comparison.
    if ref_joints.shape[1] == 16:
        tips = [mano.TIP_VERTEX_IDS[f] for f in ("thumb", "index", "middle", "ring", "pinky")]
        ref_joints = np.concatenate([ref_joints, ref_vertices[:, tips]], axis=1)
    assert ref_joints.shape == (frames, 21, 3)

    out = mano.mano_forward(model, **pose)
    np.testing.assert_allclose(out.vertices, ref_vertices, rtol=0, atol=1e-6)
    np.testing.assert_allclose(out.joints, ref_joints, rtol=0, atol=1e-6)

    # GRAB's 24-d PCA hand_pose: smplx's use_pca=True path.
    pca_layer = smplx.MANO(
        model_path=str(model_files.plain_dir),
        is_rhand=True,
        use_pca=True,
        num_pca_comps=24,
        flat_hand_mean=True,
        num_betas=10,
        batch_size=frames,
        dtype=torch.float64,
    )
    coeffs = np.random.default_rng(8).normal(size=(frames, 24))
    pca_pose = dict(pose, hand_pose=coeffs)
    with torch.no_grad():
        ref = pca_layer(**{k: torch.from_numpy(v) for k, v in pca_pose.items()})
    pca_pose["hand_pose"] = mano.pca_to_full_pose(model, coeffs)
    out = mano.mano_forward(model, **pca_pose)
    np.testing.assert_allclose(out.vertices, ref.vertices.numpy(), rtol=0, atol=1e-6)


# --------------------------------------------------------------------------
# PCA poses
# --------------------------------------------------------------------------


def test_pca_to_full_pose_identity_components(model: mano.ManoModel) -> None:
    identity = dataclasses.replace(model, hands_components=np.eye(45))
    coeffs = np.random.default_rng(3).normal(size=(5, 24))
    full = mano.pca_to_full_pose(identity, coeffs)
    np.testing.assert_array_equal(full, np.pad(coeffs, ((0, 0), (0, 21))))
    assert mano.pca_to_full_pose(identity, coeffs[0]).shape == (1, 45)


def test_pca_to_full_pose_adds_no_mean(model: mano.ManoModel) -> None:
    coeffs = np.random.default_rng(4).normal(size=(3, 24))
    full = mano.pca_to_full_pose(model, coeffs)
    np.testing.assert_allclose(full, coeffs @ model.hands_components[:24], rtol=0, atol=1e-15)
    # Orthonormal components: projecting back recovers the coefficients.
    np.testing.assert_allclose(full @ model.hands_components[:24].T, coeffs, atol=1e-12)


def test_legacy_module_names(tmp_path: Path, model_files: types.SimpleNamespace) -> None:
    """Globals as the 2017 file names them (NumPy 1.x, scipy.sparse.csc) load too."""
    data = model_files.chumpy_file.read_bytes()
    assert b"cnumpy._core.multiarray\n" in data and b"cscipy.sparse._csc\n" in data
    data = data.replace(b"cnumpy._core.multiarray\n", b"cnumpy.core.multiarray\n")
    data = data.replace(b"cscipy.sparse._csc\n", b"cscipy.sparse.csc\n")
    path = tmp_path / mano.MODEL_FILENAME
    path.write_bytes(data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no deprecated-module warnings either
        loaded = mano.load_mano(path)
    np.testing.assert_array_equal(loaded.J_regressor, model_files.arrays["J_regressor"].toarray())
    np.testing.assert_array_equal(loaded.posedirs, model_files.arrays["posedirs"])


def test_python2_builtin_names(tmp_path: Path, model_files: types.SimpleNamespace) -> None:
    """A protocol-2 pickle names built-ins as Python 2 did (``__builtin__.set``)."""
    arrays = dict(model_files.arrays, bs_style={"lbs"}, bs_type=frozenset({"lrotmin"}))
    path = _write_pickle(tmp_path / mano.MODEL_FILENAME, arrays)
    assert b"c__builtin__\nset\n" in path.read_bytes()
    loaded = mano.load_mano(path)
    np.testing.assert_array_equal(loaded.hands_mean, model_files.arrays["hands_mean"])
