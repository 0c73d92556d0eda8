"""Episode files: round trip, validation naming file and key, atomic writes, splits."""

import json
import os

import numpy as np
import pytest

from grab_suite.data import episode as ep_mod
from grab_suite.data.episode import (
    Episode,
    EpisodeFormatError,
    assign_splits,
    load_episode,
    load_episodes,
    save_episode,
    write_episode_dir,
)
from grab_suite.entities import HandSkeleton


def make_episode(i=0, object_name="cube_medium", intent="lift", n=50, **changes):
    t = np.arange(n) / 120.0
    pos = np.stack([0.1 * t, 0 * t, 0.3 + 0.05 * t], axis=1)
    quat = np.tile([1.0, 0, 0, 0], (n, 1))
    fields = dict(
        id=f"synthetic_s{i % 3}_{object_name}_{intent}_{i}",
        subject=f"s{i % 3}",
        object_name=object_name,
        intent=intent,
        source="synthetic",
        frame_rate=120.0,
        skeleton=HandSkeleton.default(),
        initial_qpos=np.full(20, 0.1),
        object_pos=[0.06, 0, -0.05],
        object_quat=[1, 0, 0, 0],
        wrist_pos=pos,
        wrist_quat=quat,
        fingers_in_contact=[True, True, True, False, False],
        fit_error_mm=1.5,
        metadata={"seed": i},
    )
    fields.update(changes)
    return Episode(**fields)


def test_round_trip(tmp_path):
    episode = make_episode(
        corrected_qpos=np.zeros(20), initial_joint_forces=np.ones(20), transfer_key="abc"
    )
    path = tmp_path / "e.npz"
    save_episode(path, episode)
    loaded = load_episode(path)
    assert loaded == episode
    assert loaded.duration_s == pytest.approx(49 / 120)
    assert loaded.contact_fingers == ("thumb", "index", "middle")
    assert loaded.transferred and not make_episode().transferred


def test_arrays_are_read_only():
    with pytest.raises(ValueError):
        make_episode().wrist_pos[0, 0] = 1.0


@pytest.mark.parametrize(
    "changes,key",
    [
        ({"object_name": "mug"}, "object_name"),
        ({"intent": "throw"}, "intent"),
        ({"source": "web"}, "source"),
        ({"initial_qpos": np.zeros(19)}, "initial_qpos"),
        ({"wrist_pos": np.zeros((50, 2))}, "wrist_pos"),
        ({"wrist_quat": np.tile([2.0, 0, 0, 0], (50, 1))}, "wrist_quat"),
        ({"object_pos": [0, np.nan, 0]}, "object_pos"),
        ({"frame_rate": 0.0}, "frame_rate"),
        ({"fingers_in_contact": [True, False]}, "fingers_in_contact"),
    ],
)
def test_validation_names_key(changes, key):
    with pytest.raises(EpisodeFormatError, match=f"key '{key}'"):
        make_episode(**changes)


def _rewrite(path, **overrides):
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    for k, v in overrides.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    np.savez(path, **arrays)


def test_bad_files_name_file_and_key(tmp_path):
    path = tmp_path / "e.npz"
    save_episode(path, make_episode())
    _rewrite(path, wrist_pos=None)
    with pytest.raises(EpisodeFormatError, match=r"e\.npz.*'wrist_pos'.*missing"):
        load_episode(path)
    save_episode(path, make_episode())
    bad = np.zeros((50, 3))
    bad[7, 1] = np.inf
    _rewrite(path, wrist_pos=bad)
    with pytest.raises(EpisodeFormatError, match=r"e\.npz.*'wrist_pos'.*non-finite.*\(7, 1\)"):
        load_episode(path)
    save_episode(path, make_episode())
    _rewrite(path, object_name=np.array("teapot"))
    with pytest.raises(EpisodeFormatError, match=r"e\.npz.*'object_name'.*teapot"):
        load_episode(path)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(EpisodeFormatError, match="junk.npz"):
        load_episode(tmp_path / "junk.npz")
    with pytest.raises(FileNotFoundError, match="absent.npz"):
        load_episode(tmp_path / "absent.npz")


def test_interrupted_write_leaves_old_file(tmp_path, monkeypatch):
    path = tmp_path / "e.npz"
    save_episode(path, make_episode(0))
    before = path.read_bytes()

    def explode(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ep_mod.np, "savez_compressed", explode)
    with pytest.raises(KeyboardInterrupt):
        save_episode(path, make_episode(1))
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["e.npz"]  # no temporary left


def test_split_is_stratified_and_deterministic():
    pairs = [
        (f"ep{i}", obj)
        for obj in ("cube_small", "sphere_large")
        for i in range(50 if obj == "cube_small" else 10)
    ]
    pairs = [(f"{obj}_{i}", obj) for i, obj in pairs]
    splits = assign_splits(pairs)
    for obj, n in (("cube_small", 50), ("sphere_large", 10)):
        test = [i for i, o in pairs if o == obj and splits[i] == "test"]
        assert len(test) == round(0.2 * n)
    assert assign_splits(reversed(pairs)) == splits


def test_directory_round_trip_and_filters(tmp_path, monkeypatch):
    episodes = [
        make_episode(i, obj, intent)
        for i, (obj, intent) in enumerate(
            [(o, it) for o in ("cube_small", "sphere_medium") for it in ("lift", "pass")] * 3
        )
    ]
    write_episode_dir(tmp_path, episodes)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["n_episodes"] == 12
    everything = load_episodes(tmp_path)
    assert [e.id for e in everything] == sorted(e.id for e in episodes)
    train, test = load_episodes(tmp_path, "train"), load_episodes(tmp_path, "test")
    assert len(train) + len(test) == 12 and not {e.id for e in train} & {e.id for e in test}
    cubes = load_episodes(tmp_path, objects=["cube_small"])
    assert {e.object_name for e in cubes} == {"cube_small"}
    # Filters never move an episode between splits.
    assert {e.id for e in load_episodes(tmp_path, "test", objects=["cube_small"])} == {
        e.id for e in test if e.object_name == "cube_small"
    }
    assert {e.intent for e in load_episodes(tmp_path, intents=["pass"])} == {"pass"}
    monkeypatch.setenv("GRAB_SUITE_EPISODES", str(tmp_path))
    assert len(load_episodes()) == 12


def test_directory_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="manifest.json.*synthesize"):
        load_episodes(tmp_path)
    with pytest.raises(ValueError, match="unknown split 'val'"):
        load_episodes(tmp_path, split="val")
    with pytest.raises(ValueError, match="unknown object 'mug'"):
        load_episodes(tmp_path, objects=["mug"])
    (tmp_path / "manifest.json").write_text("{")
    with pytest.raises(EpisodeFormatError, match="manifest.json"):
        load_episodes(tmp_path)
    write_episode_dir(tmp_path, [make_episode(0)])
    os.remove(tmp_path / "episodes" / f"{make_episode(0).id}.npz")
    with pytest.raises(FileNotFoundError, match=make_episode(0).id):
        load_episodes(tmp_path)
    with pytest.raises(ValueError, match="duplicate"):
        write_episode_dir(tmp_path, [make_episode(0), make_episode(0)])


def _small_dir(path, n=5):
    """A directory of n cube_small lift episodes (one test split) and its manifest dict."""
    write_episode_dir(path, [make_episode(i, "cube_small") for i in range(n)])
    return json.loads((path / "manifest.json").read_text())


def _write_manifest(path, manifest):
    (path / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize(
    "key,value", [("object_name", "sphere_large"), ("intent", "pass"), ("split", None)]
)
def test_manifest_must_agree_with_episodes(tmp_path, key, value):
    manifest = _small_dir(tmp_path)
    entry = manifest["episodes"][2]
    if value is None:  # the split the id does not give
        value = {"train": "test", "test": "train"}[entry["split"]]
    entry[key] = value
    _write_manifest(tmp_path, manifest)
    with pytest.raises(EpisodeFormatError, match=rf"episodes\[2\].*{entry['id']}.*'{key}'"):
        load_episodes(tmp_path)
    # A filter on the manifest's claim neither hides nor admits the episode.
    filters = {"object_name": "objects", "intent": "intents", "split": "split"}
    claim = value if key == "split" else [value]
    with pytest.raises(EpisodeFormatError, match=entry["id"]):
        load_episodes(tmp_path, **{filters[key]: claim})


def test_split_is_recomputed_from_ids(tmp_path):
    episodes = [make_episode(i, "cube_small") for i in range(10)]
    manifest = _small_dir(tmp_path, 10)
    expected = assign_splits((e.id, e.object_name) for e in episodes)
    test = {e.id for e in load_episodes(tmp_path, "test")}
    assert test == {i for i, s in expected.items() if s == "test"} and len(test) == 2
    assert {e["id"] for e in manifest["episodes"] if e["split"] == "test"} == test


def _outside_episode(tmp_path):
    """A valid episode file outside the episode directory, with entry 0's id."""
    outside = tmp_path / "outside.npz"
    save_episode(outside, make_episode(0, "cube_small"))
    return outside


@pytest.mark.parametrize("how", ["dotdot", "absolute", "symlink"])
def test_manifest_file_must_stay_inside_directory(tmp_path, how):
    folder = tmp_path / "set"
    folder.mkdir()
    manifest = _small_dir(folder)
    outside = _outside_episode(tmp_path)
    entry = manifest["episodes"][0]
    if how == "dotdot":
        entry["file"] = "../outside.npz"
    elif how == "absolute":
        entry["file"] = str(outside)
    else:
        link = folder / entry["file"]
        link.unlink()
        link.symlink_to(outside)
    _write_manifest(folder, manifest)
    with pytest.raises(EpisodeFormatError, match=rf"episodes\[0\].*{entry['id']}.*'file'.*outside"):
        load_episodes(folder)


def test_symlink_inside_directory_is_allowed(tmp_path):
    manifest = _small_dir(tmp_path)
    entry = manifest["episodes"][0]
    target = tmp_path / "store" / "kept.npz"
    target.parent.mkdir()
    (tmp_path / entry["file"]).rename(target)
    (tmp_path / entry["file"]).symlink_to(target)
    assert len(load_episodes(tmp_path)) == 5


@pytest.mark.parametrize("same", ["entry", "file"])
def test_duplicate_entries_are_refused(tmp_path, same):
    manifest = _small_dir(tmp_path)
    copy = dict(manifest["episodes"][1])
    if same == "file":  # another id listing the same file
        copy["id"] = "synthetic_s9_cube_small_lift_99"
        copy["file"] = copy["file"].replace("episodes/", "episodes/./")
    manifest["episodes"].append(copy)
    _write_manifest(tmp_path, manifest)
    with pytest.raises(EpisodeFormatError, match=r"episodes\[5\].*episodes\[1\]"):
        load_episodes(tmp_path)


@pytest.mark.parametrize(
    "edit",
    [
        lambda m: None,
        lambda m: [m],
        lambda m: m | {"episodes": None},
        lambda m: m | {"episodes": {"0": m["episodes"][0]}},
        lambda m: m | {"episodes": [7, *m["episodes"][1:]]},
        lambda m: m | {"episodes": [None, *m["episodes"][1:]]},
        lambda m: m | {"episodes": [[m["episodes"][0]], *m["episodes"][1:]]},
        lambda m: m | {"episodes": [{"id": "x"}, *m["episodes"][1:]]},
        lambda m: m | {"episodes": [m["episodes"][0] | {"file": 3}, *m["episodes"][1:]]},
        lambda m: m | {"episodes": [m["episodes"][0] | {"id": ["a"]}, *m["episodes"][1:]]},
        lambda m: m | {"report": []},
    ],
    ids=[
        "null",
        "list",
        "episodes-null",
        "episodes-dict",
        "int-entry",
        "null-entry",
        "list-entry",
        "missing-keys",
        "int-file",
        "list-id",
        "report-list",
    ],
)
def test_manifest_of_wrong_shape(tmp_path, edit):
    manifest = _small_dir(tmp_path)
    _write_manifest(tmp_path, edit(manifest))
    with pytest.raises(EpisodeFormatError, match="manifest.json"):
        load_episodes(tmp_path)


def test_written_files_get_usual_permissions(tmp_path):
    umask = os.umask(0o022)
    os.umask(umask)
    _small_dir(tmp_path, 1)
    (episode,) = (tmp_path / "episodes").iterdir()
    for path in (episode, tmp_path / "manifest.json"):
        assert path.stat().st_mode & 0o777 == 0o666 & ~umask, path


def test_embedded_set_loads():
    cubes = load_episodes(ep_mod.embedded_episodes_dir(), objects=["cube_small"])
    assert cubes and {e.object_name for e in cubes} == {"cube_small"}
    assert {e.source for e in cubes} == {"synthetic"}


@pytest.mark.parametrize("bad_id", ["../../escaped", "a/b", ".."])
def test_ids_that_are_not_file_names_are_not_written(tmp_path, bad_id):
    folder = tmp_path / "a" / "set"
    with pytest.raises(EpisodeFormatError, match=rf"key 'id'.*{bad_id}"):
        write_episode_dir(folder, [make_episode(0), make_episode(1, id=bad_id)])
    assert not list(tmp_path.rglob("*.npz")) and not list(tmp_path.rglob("manifest.json"))
