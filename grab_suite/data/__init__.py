"""Human grasp data: episodes, GRAB + MANO import, retargeting, trajectories.

``load_episodes`` is the entry point::

    from grab_suite.data import load_episodes
    train = load_episodes(split='train', objects=['cube_medium'])

Splits (``SPLITS``): ``test`` is the thesis's held-out 20%, ``validation`` 10% of
the rest (for every choice of model and checkpoint), ``train`` the remainder.
"""

from grab_suite.data.episode import (
    EPISODES_ENV_VAR,
    INTENTS,
    OBJECT_NAMES,
    SPLITS,
    Episode,
    EpisodeFormatError,
    embedded_episodes_dir,
    episode_differences,
    is_object_name,
    load_episode,
    load_episodes,
    object_props,
    read_objects,
    save_episode,
    stored,
    write_episode_dir,
)
from grab_suite.data.trajectory import WristTrajectory

__all__ = [
    "EPISODES_ENV_VAR",
    "INTENTS",
    "OBJECT_NAMES",
    "SPLITS",
    "Episode",
    "EpisodeFormatError",
    "WristTrajectory",
    "embedded_episodes_dir",
    "episode_differences",
    "episode_trajectory",
    "is_object_name",
    "load_episode",
    "load_episodes",
    "object_props",
    "read_objects",
    "save_episode",
    "stored",
    "write_episode_dir",
]


def episode_trajectory(episode: Episode, **smoothing: float) -> WristTrajectory:
    """The smoothed wrist trajectory of an episode (thesis Sec. 3.8)."""
    return WristTrajectory.from_samples(
        episode.times, episode.wrist_pos, episode.wrist_quat, **smoothing
    )
