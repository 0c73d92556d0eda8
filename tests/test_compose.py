"""Composing new objects: a task from a convex mesh alone; the per-prop cache."""

import json
import pathlib
import time

import numpy as np
import pytest
import trimesh
from dm_control import composer
from grab_suite.tasks import make_task

from grab_suite import physics_defaults
from grab_suite.data import episode as episode_format
from grab_suite.data.episode import OBJECT_NAMES
from grab_suite.entities import Cube, MeshProp, Sphere, make_prop
from grab_suite.scene import PropSpec
from grab_suite.synthesis import (
    SIZE_CLASS_BOUNDS,
    prop_extents,
    size_class,
    synthesize_for_prop,
)
from grab_suite.synthesis import cache as synthetic_cache
from grab_suite.synthesis import generator as synthetic
from grab_suite.transfer import TransferConfig, is_usable, transfer_episode, transfer_key

# One subject and two intents keep a synthesis at about five seconds; for this
# egg both of that subject's grasps transfer as usable.
SYNTHESIS = {"n_subjects": 1, "intents": ("lift", "offhand"), "progress": False}


def _egg(extents=(0.07, 0.06, 0.055), n=300, seed=0, wobble=0.05) -> trimesh.Trimesh:
    """A slightly irregular convex hull of points on an ellipsoid (extents in m)."""
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(n, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    points *= 1 + wobble * rng.uniform(-1, 1, (n, 1))
    return trimesh.convex.convex_hull(points * np.asarray(extents) / 2)


@pytest.fixture(scope="module")
def egg_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("mesh") / "egg.stl"
    _egg().export(path)
    return path


@pytest.fixture(scope="module")
def cache_root(tmp_path_factory):
    """One cache for the module, so the task test's synthesis is reused."""
    return str(tmp_path_factory.mktemp("cache"))


@pytest.fixture(autouse=True)
def _cache_env(monkeypatch, cache_root):
    monkeypatch.setenv(synthetic_cache.CACHE_ENV_VAR, cache_root)


def test_make_task_from_a_mesh_alone_holds_the_object(egg_path):
    prop = MeshProp.from_file(egg_path)
    assert size_class(prop) == "medium"
    task = make_task(prop, synthesis=SYNTHESIS)
    assert task.episodes, "no episodes"
    for episode in task.episodes:
        assert episode.object_name == "egg" and episode.source == "stand_in"
        assert episode.transferred and is_usable(episode)
        assert episode.metadata["synthetic_config"]["intents"] == ["lift", "offhand"]
        assert episode.metadata["prop"]["size_class"] == "medium"
    env = composer.Environment(task, random_state=0)
    held = []
    for episode in task.episodes:
        task.select_episode(episode.id)
        timestep = env.reset()
        for _ in range(25):  # 0.25 s at the 10 ms control step
            timestep = env.step(env.task.initial_joint_forces)
            assert np.isfinite(timestep.reward)
            if timestep.last():
                break
        held.append(env.task.episode_metrics["stable_duration_s"])
    # The constant-force baseline keeps the object in the hand for 0.2 s.
    assert max(held) >= 0.2, held


def test_second_synthesis_comes_from_the_cache(egg_path, monkeypatch):
    prop = MeshProp.from_file(egg_path)
    first = synthesize_for_prop(prop, **SYNTHESIS)  # cached by the task test (or now)

    def fail(*args, **kwargs):
        raise AssertionError("synthesised again despite the cache")

    monkeypatch.setattr(synthetic_cache, "synthesize_episodes", fail)
    second = synthesize_for_prop(MeshProp.from_file(egg_path), **SYNTHESIS)
    assert len(second) == len(first) and all(a == b for a, b in zip(first, second))
    # A prop inside a task (attached, its contacts configured) is the same entry.
    task = make_task(prop, synthesis=SYNTHESIS)
    assert len(synthesize_for_prop(task.prop, **SYNTHESIS)) == len(first)
    # A different configuration is a different entry.
    with pytest.raises(AssertionError, match="synthesised again"):
        synthesize_for_prop(prop, **{**SYNTHESIS, "seed": 1})


def test_corrupt_cache_entry_is_regenerated_with_a_warning(egg_path, cache_root):
    prop = MeshProp.from_file(egg_path)
    first = synthesize_for_prop(prop, **SYNTHESIS)
    (entry,) = (pathlib.Path(cache_root) / "props").glob("egg-*")
    victim = sorted(entry.rglob("*.npz"))[0]
    victim.write_bytes(b"not an npz file")
    with pytest.warns(RuntimeWarning, match="unusable"):
        again = synthesize_for_prop(prop, **SYNTHESIS)
    assert len(again) == len(first) and all(a == b for a, b in zip(first, again))
    for file in entry.rglob("*.npz"):  # rewritten whole
        episode_format.load_episode(file)


def test_prop_without_a_usable_grasp_is_a_clear_error():
    with pytest.raises(ValueError, match=r"(?s)prop 'crate' .*no grasp that holds"):
        make_task(
            Cube(0.3, name="crate"),
            synthesis={"n_subjects": 1, "intents": ("lift",), "progress": False, "cache": False},
        )


def test_non_convex_mesh_is_refused_when_decomposition_is_off(tmp_path):
    path = tmp_path / "bowl.stl"
    trimesh.creation.annulus(r_min=0.02, r_max=0.04, height=0.03).export(path)
    with pytest.raises(ValueError, match="not convex"):
        MeshProp.from_file(path, decomposition=None)


def test_grab_objects_fall_in_the_size_class_of_their_name():
    assert SIZE_CLASS_BOUNDS == pytest.approx((0.06, 0.09))
    for name in OBJECT_NAMES:
        assert size_class(make_prop(name)) == name.split("_")[1], name
    np.testing.assert_allclose(prop_extents(make_prop("pyramid_large")), [0.1, 0.1, 0.1 / 2**0.5])


def test_a_grab_identical_prop_is_treated_as_that_object():
    """make_prop(name) gets the shipped set's episodes (GRAB path unchanged)."""
    episode = synthetic.synthesize_episode(
        synthetic.make_subjects()[0], make_prop("cube_small"), "lift"
    )
    reference = synthetic.synthesize_episode(synthetic.make_subjects()[0], "cube_small", "lift")
    assert episode.source == "synthetic" and episode == reference


def test_prop_spec_copies_compile_to_the_same_model(egg_path):
    prop = MeshProp.from_file(egg_path)
    spec = PropSpec.of(prop)
    copy = spec.build()
    assert copy is not prop and copy.mjcf_model.model == "egg" and copy.shape == "mesh"
    assert PropSpec.of(copy) == spec and spec.digest() == PropSpec.of(copy).digest()
    assert PropSpec.of(Sphere(0.05, name="egg")).digest() != spec.digest()


def test_transfer_of_a_custom_prop_needs_the_prop(egg_path):
    prop = MeshProp.from_file(egg_path)
    episode = synthesize_for_prop(prop, **SYNTHESIS)[0]
    with pytest.raises(ValueError, match="not a GRAB object"):
        transfer_episode(episode)
    with pytest.raises(ValueError, match="prop given is 'sphere'"):
        transfer_episode(episode, prop=Sphere(0.05))


# -- the cache: tampered and malformed entries -------------------------------


@pytest.fixture
def stored_episodes():
    """Two usable episodes relabelled as the egg's (shipped ones: no synthesis)."""
    tkey = transfer_key(TransferConfig(), physics_defaults.DEFAULT)
    shipped = episode_format.load_episodes(
        episode_format.embedded_episodes_dir(), objects=["sphere_medium"]
    )
    shipped = [e for e in shipped if is_usable(e)][:2]
    return [
        e.replace(
            id=e.id.replace("sphere_medium", "egg"),
            object_name="egg",
            source="stand_in",
            transfer_key=tkey,
        )
        for e in shipped
    ]


@pytest.fixture
def counted_synthesis(monkeypatch, stored_episodes):
    """Synthesis and transfer replaced by ``stored_episodes``; counts the syntheses."""
    calls = []

    def synthesize(*args, **kwargs):
        calls.append(1)
        return list(stored_episodes), ["syn_s1_egg_pass: no grasp found"]

    monkeypatch.setattr(synthetic_cache, "synthesize_episodes", synthesize)
    monkeypatch.setattr(synthetic_cache, "transfer_episodes", lambda episodes, *a, **k: episodes)
    return calls


def _entry(root) -> pathlib.Path:
    (entry,) = (pathlib.Path(root) / "props").glob("egg-*")
    return entry


def _store_and_reload(prop, root, calls, damage):
    """Stores the egg's entry, applies ``damage`` to it, then reads it back."""
    first = synthesize_for_prop(prop, cache=root, **SYNTHESIS)
    assert len(calls) == 1
    damage(_entry(root))
    with pytest.warns(RuntimeWarning, match=r"cache entry .*egg-.*regenerating"):
        again = synthesize_for_prop(prop, cache=root, **SYNTHESIS)
    assert len(calls) == 2, "the damaged entry was not rebuilt"
    assert again == first
    # The rebuilt entry is whole again: read without a warning or a synthesis.
    assert synthesize_for_prop(prop, cache=root, **SYNTHESIS) == first and len(calls) == 2
    return first


def test_a_tampered_episode_file_is_detected_and_rebuilt(
    egg_path, tmp_path, counted_synthesis, stored_episodes
):
    prop = MeshProp.from_file(egg_path)

    def tamper(entry):
        # A well-formed episode file with other contents: only a digest tells.
        victim = sorted(entry.rglob("*.npz"))[0]
        episode = episode_format.load_episode(victim)
        episode_format.save_episode(victim, episode.replace(fit_error_mm=episode.fit_error_mm + 1))

    first = _store_and_reload(prop, tmp_path, counted_synthesis, tamper)
    assert first == stored_episodes
    # The altered copy is gone: the entry holds its record and one episode directory.
    assert len([p for p in _entry(tmp_path).iterdir() if p.is_dir()]) == 1


def _edit_manifest(edit):
    def damage(entry):
        (manifest,) = entry.rglob("manifest.json")
        data = json.loads(manifest.read_text())
        edit(data)
        manifest.write_text(json.dumps(data))

    return damage


@pytest.mark.parametrize(
    "damage",
    [
        _edit_manifest(lambda m: m.update(report=["not", "an", "object"])),
        _edit_manifest(lambda m: m["report"].update(failed="not a list")),
        _edit_manifest(lambda m: m.update(n_episodes="two")),
        lambda entry: (entry / "entry.json").write_text("[1, 2]"),
        lambda entry: (entry / "entry.json").write_text('{"files": "everything"}'),
    ],
    ids=["report-list", "failed-string", "count-string", "record-list", "record-shape"],
)
def test_a_malformed_cache_entry_is_rebuilt_with_a_warning(
    egg_path, tmp_path, counted_synthesis, damage
):
    _store_and_reload(MeshProp.from_file(egg_path), tmp_path, counted_synthesis, damage)


def test_no_cache_key_is_computed_without_a_cache(egg_path, counted_synthesis, monkeypatch):
    def no_key(*args, **kwargs):
        raise AssertionError("a cache key was computed with cache=False")

    monkeypatch.setattr(synthetic_cache, "_cache_key", no_key)
    assert synthesize_for_prop(MeshProp.from_file(egg_path), **{**SYNTHESIS, "cache": False})


# -- the cache key: the mesh, not its MJCF text --------------------------------


def _key(prop, transfer=TransferConfig()):
    spec = prop if isinstance(prop, PropSpec) else PropSpec.of(prop)
    config = synthetic.SyntheticConfig(n_subjects=1, objects=(spec.name,), intents=("lift",))
    subjects = synthetic.make_subjects(config)
    return synthetic_cache._cache_key(spec, config, subjects, transfer_key(transfer))


@pytest.mark.slow  # about 10 s, most of it building the prop and its MJCF text
def test_the_cache_key_of_a_very_fine_mesh_is_quick():
    # 163842 vertices: its MJCF text (17 MB) is past what lxml parses by default.
    mesh = trimesh.creation.icosphere(subdivisions=7, radius=0.035)
    spec = PropSpec.of(MeshProp(mesh, name="fine_sphere"))
    start = time.perf_counter()
    key = _key(spec)
    assert time.perf_counter() - start < 5.0
    assert len(key) == 64 and key == _key(spec)
    # Copying it for synthesis is refused with the fix, not a raw lxml error.
    with pytest.raises(ValueError, match="'fine_sphere'.*simplify the mesh"):
        spec.build()


def test_the_cache_key_follows_the_mesh_and_mass_not_the_contact_values():
    mesh = _egg(n=60)
    key = _key(MeshProp(mesh, name="egg"))
    assert _key(MeshProp(mesh.copy(), name="egg")) == key
    custom = physics_defaults.PhysicsParameters(friction=(0.5, 0.01, 0.0001))
    assert _key(MeshProp(mesh, name="egg", params=custom)) == key  # the scenes set their own
    moved = mesh.copy()
    moved.vertices[0] *= 1.0 + 1e-12
    assert _key(MeshProp(moved, name="egg")) != key
    assert _key(MeshProp(mesh, name="egg", mass=0.2)) != key
    assert _key(MeshProp(mesh, name="egg"), TransferConfig(overgrip=1.3)) != key
