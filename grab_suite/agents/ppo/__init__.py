"""Proximal policy optimisation (thesis Sec. 3.10, Eq. 3.14) for any dm_env environment.

acme-style layout: `config` (one dataclass and the named presets), `networks`
(`make_networks(spec, config)`), `learning` (GAE, loss, `PPOLearner`), `acting`
(`PPOActor`, `Batch`, collectors), `builder` (`PPOBuilder`) and `training` (the driver).
"""

from grab_suite.agents.ppo.acting import (
    MODES,
    PHYSICS_ERRORS,
    Batch,
    Collector,
    LocalCollector,
    PolicyStep,
    PPOActor,
    batch_seeds,
    collect_batch,
    derive_seed,
    reseed,
)
from grab_suite.agents.ppo.builder import PPOBuilder
from grab_suite.agents.ppo.config import CONFIGS, PPOConfig, get_config
from grab_suite.agents.ppo.distributed import (
    CollectionError,
    RayCollector,
    make_collector,
    split_slots,
)
from grab_suite.agents.ppo.learning import (
    METRICS,
    PPOLearner,
    compute_gae,
    explained_variance,
    ppo_loss,
)
from grab_suite.agents.ppo.networks import (
    ObservationNormalizer,
    PPONetworks,
    make_networks,
    spec_from_dict,
    spec_to_dict,
)
from grab_suite.agents.ppo.training import CSV_COLUMNS, TIME_COLUMNS, load_policy, train

__all__ = [
    "CONFIGS",
    "CSV_COLUMNS",
    "METRICS",
    "MODES",
    "PHYSICS_ERRORS",
    "TIME_COLUMNS",
    "Batch",
    "CollectionError",
    "Collector",
    "LocalCollector",
    "ObservationNormalizer",
    "PPOActor",
    "PPOBuilder",
    "PPOConfig",
    "PPOLearner",
    "PPONetworks",
    "PolicyStep",
    "RayCollector",
    "batch_seeds",
    "collect_batch",
    "compute_gae",
    "derive_seed",
    "explained_variance",
    "get_config",
    "load_policy",
    "make_collector",
    "make_networks",
    "ppo_loss",
    "reseed",
    "spec_from_dict",
    "spec_to_dict",
    "split_slots",
    "train",
]
