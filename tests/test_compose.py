"""Composing new objects: a task from a convex mesh alone (issue 6)."""

import os

import numpy as np
import pytest
import trimesh
from dm_control import composer
from grab_suite.tasks import make_task

from grab_suite.data import episode as episode_format
from grab_suite.data import synthetic
from grab_suite.data.episode import OBJECT_NAMES
from grab_suite.data.synthetic import (
    SIZE_CLASS_BOUNDS,
    prop_extents,
    size_class,
    synthesize_for_prop,
)
from grab_suite.entities import Cube, MeshProp, Sphere, make_prop
from grab_suite.scene import PropSpec
from grab_suite.transfer import is_usable, transfer_episode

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
    monkeypatch.setenv(synthetic.CACHE_ENV_VAR, cache_root)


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

    monkeypatch.setattr(synthetic, "synthesize_episodes", fail)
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
    (entry,) = [d for d in os.listdir(os.path.join(cache_root, "props")) if d.startswith("egg-")]
    files = os.path.join(cache_root, "props", entry, "episodes")
    victim = os.path.join(files, sorted(os.listdir(files))[0])
    with open(victim, "wb") as f:
        f.write(b"not an npz file")
    with pytest.warns(RuntimeWarning, match="unreadable"):
        again = synthesize_for_prop(prop, **SYNTHESIS)
    assert len(again) == len(first) and all(a == b for a, b in zip(first, again))
    episode_format.load_episode(victim)  # rewritten whole


def test_prop_without_a_usable_grasp_is_a_clear_error():
    with pytest.raises(ValueError, match=r"(?s)prop 'crate' .*no grasp that holds"):
        make_task(
            Cube(0.3, name="crate"),
            synthesis={"n_subjects": 1, "intents": ("lift",), "progress": False, "cache": False},
        )


def test_non_convex_mesh_is_refused(tmp_path):
    path = tmp_path / "bowl.stl"
    trimesh.creation.annulus(r_min=0.02, r_max=0.04, height=0.03).export(path)
    with pytest.raises(ValueError, match="not convex"):
        MeshProp.from_file(path)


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
