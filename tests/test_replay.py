"""The replay engine: results independent of workers, chunks and order; bad jobs refused."""

import dataclasses

import pytest

from grab_suite.replay import (
    BaselineActor,
    ReplayJob,
    ReplaySetup,
    _chunks,
    replay_episodes,
)
from grab_suite.transfer import TransferConfig, usable_episodes

SETUP = ReplaySetup(BaselineActor, task="stabilize_constant_noslip")


@pytest.fixture(scope="module")
def episodes():
    usable = usable_episodes(split="test")
    # Two objects of two subjects each, so that chunks change hand and object.
    chosen, seen = [], set()
    for episode in usable:
        pair = (episode.subject, episode.object_name)
        if (
            episode.object_name in {usable[0].object_name, usable[1].object_name}
            and pair not in seen
        ):
            chosen.append(episode)
            seen.add(pair)
        if len(chosen) == 5:
            break
    return chosen


@pytest.fixture(scope="module")
def serial(episodes):
    (outcome,) = replay_episodes([ReplayJob(SETUP, episodes)], progress=False)
    return outcome


def test_results_come_in_the_jobs_order_one_per_episode(serial, episodes):
    assert [r.episode_id for r in serial.results] == [e.id for e in episodes]
    assert all(r.steps > 0 for r in serial.results)
    assert not serial.infeasible and not serial.transfers  # no transfer asked for


@pytest.mark.slow
def test_results_do_not_depend_on_workers_chunks_or_order(serial, episodes):
    reordered = episodes[::-1]
    per_object = dataclasses.replace(SETUP, domain=None)  # one environment per object
    a, b = replay_episodes(
        [ReplayJob(SETUP, reordered), ReplayJob(per_object, episodes)], workers=2, progress=False
    )
    assert [r.episode_id for r in a.results] == [e.id for e in reordered]
    assert a.results[::-1] == serial.results
    assert b.results == serial.results


def test_chunks_hold_one_object_when_the_domain_is_each_episodes(episodes):
    chunks = _chunks([ReplayJob(dataclasses.replace(SETUP, domain=None), episodes)], workers=2)
    assert all(len({e.object_name for e in c.episodes}) == 1 for c in chunks)
    assert sorted(e.id for c in chunks for e in c.episodes) == sorted(e.id for e in episodes)
    mixed = _chunks([ReplayJob(SETUP, episodes)], workers=1)
    assert len(mixed) == min(len(episodes), 4)


def test_a_stored_transfer_is_kept_and_reported(episodes):
    setup = dataclasses.replace(SETUP, transfer=TransferConfig())
    (outcome,) = replay_episodes([ReplayJob(setup, episodes[:1])], progress=False)
    (episode,) = episodes[:1]
    assert outcome.transfers == {episode.id: episode.metadata["transfer"]}


def test_bad_jobs_are_refused(episodes):
    with pytest.raises(ValueError, match="job 0 lists an episode twice"):
        replay_episodes([ReplayJob(SETUP, [episodes[0], episodes[0]])], progress=False)
    with pytest.raises(TypeError, match=r"task_kwargs \['random'\]"):
        ReplaySetup(BaselineActor, task_kwargs={"random": 1})
