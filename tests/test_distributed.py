"""RayCollector: bit-identical to LocalCollector, survives worker death, trains; make_collector.

A local Ray instance listens on loopback only. One Ray instance (2 CPUs, started by
`start_local_ray`) serves the module. The environment is the grasp
task without slip (~2 ms a step), wrapped to record each batch's episode ids per slot and,
for the worker-death tests, to kill its own process at a given step.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import ipaddress
import logging
import os
import sys
from pathlib import Path
from typing import Any

import dm_env
import pytest
import torch
from dm_control.rl import control

ray = pytest.importorskip("ray")
psutil = pytest.importorskip("psutil")  # a dependency of Ray

from grab_suite import suite  # noqa: E402
from grab_suite.agents import ppo  # noqa: E402
from grab_suite.agents.ppo import distributed  # noqa: E402
from grab_suite.agents.ppo.distributed import _batches_equal, start_local_ray  # noqa: E402
from grab_suite.benchmarking import collection_throughput  # noqa: E402

# Ray's workers cannot import this test module by name: its classes travel by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

DOMAIN, TASK = "sphere_medium", "stabilize_constant_noslip"
TASK_KWARGS = {"random": 0, "action_mode": "residual", "split": "train"}
# 4 slots of 64 steps; a pass-through start with a small std gives episodes of ~5-12 steps.
CONFIG = ppo.get_config(
    "quick", num_envs=4, batch_size=256, zero_init_policy_output=True, action_std=0.05
)
CRASH_STEP = 10
# Every environment's step of this number (counted from the batch's start) raises
# PhysicsError, so that every batch exercises the recoverable-error path.
PHYSICS_ERROR_STEP = 20
# Ray CPUs per worker: the module's 2-CPU instance holds the shared 2-worker collector and
# another collector of up to 2 workers side by side.
WORKER_CPUS = 0.5


class GraspEnv(dm_env.Environment):
    """The `DOMAIN`/`TASK` grasp environment that records episode ids and can crash.

    ``episode_ids`` lists the episodes started since the last `reseed` (i.e. in the
    current batch). Step `PHYSICS_ERROR_STEP` after a reseed raises PhysicsError. With
    ``crash_flag``, step `CRASH_STEP` after a reseed ends the process
    (``os._exit``) if that file exists: always with ``crash_always``, otherwise only in
    the one process that manages to delete the file (so exactly one crash per flag).
    """

    def __init__(self, crash_flag: str | None = None, crash_always: bool = False) -> None:
        self._env = suite.load(DOMAIN, TASK, task_kwargs=TASK_KWARGS)
        self._crash_flag = crash_flag
        self._crash_always = crash_always
        self._steps = 0
        self.episode_ids: list[str] = []

    def reseed(self, seed: int) -> None:
        self._env.random_state.seed(seed)
        self._steps = 0
        self.episode_ids = []

    def reset(self) -> dm_env.TimeStep:
        timestep = self._env.reset()
        self.episode_ids.append(self._env.task.episode.id)
        return timestep

    def step(self, action: Any) -> dm_env.TimeStep:
        self._steps += 1
        if self._crash_flag is not None and self._steps == CRASH_STEP:
            self._maybe_crash(self._crash_flag)
        if self._steps == PHYSICS_ERROR_STEP:
            raise control.PhysicsError("test: simulated divergence")
        return self._env.step(action)

    def _maybe_crash(self, flag: str) -> None:
        if not os.path.exists(flag):
            return
        if not self._crash_always:
            try:
                os.unlink(flag)
            except FileNotFoundError:  # another worker took it
                return
        os._exit(1)

    def observation_spec(self) -> Any:
        return self._env.observation_spec()

    def action_spec(self) -> Any:
        return self._env.action_spec()

    def close(self) -> None:
        self._env.close()


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Small MLPs run fastest on one thread, and far faster on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def assert_batches_equal(a: ppo.Batch, b: ppo.Batch) -> None:
    for field in dataclasses.fields(ppo.Batch):
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, torch.Tensor):
            assert x.dtype == y.dtype and x.shape == y.shape, field.name
            assert torch.equal(x, y), field.name
        else:
            assert x == y, field.name
    assert _batches_equal(a, b)


def is_loopback(host: str) -> bool:
    """127.0.0.0/8 or ::1, also written as an IPv4-mapped IPv6 address (::ffff:127.0.0.1)."""
    address = ipaddress.ip_address(host.split("%")[0])
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped
    return address.is_loopback


def listening_sockets(processes: list[Any]) -> list[tuple[str, int, str, int]]:
    """(process name, pid, address, port) of every listening TCP socket of ``processes``."""
    found = []
    for process in processes:
        with contextlib.suppress(psutil.NoSuchProcess):  # e.g. a worker that just exited
            name = process.name()
            for connection in process.net_connections(kind="tcp"):
                if connection.status == psutil.CONN_LISTEN:
                    found.append((name, process.pid, connection.laddr.ip, connection.laddr.port))
    return found


def process_id() -> int:
    return os.getpid()


def test_local_ray_listens_on_loopback_only_and_reports_no_usage(monkeypatch):
    """Every process of a local Ray instance (this driver, the GCS, the raylet, agents,
    workers) listens on loopback only, none would report usage stats, and RAY_ADDRESS
    does not make the local start join another cluster. Runs before the module's Ray
    instance exists (in file order); skipped otherwise."""
    if ray.is_initialized():
        pytest.skip("Ray is already running in this process")
    # A nightly wheel reports usage by default; the user's environment asks for it too.
    usage_lib = pytest.importorskip("ray._common.usage.usage_lib")
    monkeypatch.setattr(usage_lib, "is_nightly_wheel", lambda: True)
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "1")
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:9")  # nothing listens there
    start_local_ray(num_cpus=1)
    try:
        worker_pid = ray.get(ray.remote(process_id).remote())
        driver = psutil.Process()
        processes = [driver, *driver.children(recursive=True)]
        assert worker_pid in {process.pid for process in processes}
        sockets = listening_sockets(processes)
        assert {"gcs_server", "raylet"} <= {name for name, *_ in sockets}, sockets
        assert driver.pid in {pid for _, pid, *_ in sockets}, sockets  # its core worker
        exposed = [socket for socket in sockets if not is_loopback(socket[2])]
        assert not exposed, f"listening beyond loopback: {exposed}"
        # Usage is reported by the dashboard head process (in Ray's minimal mode too).
        assert not usage_lib.usage_stats_enabled()
        checked = []
        for process in processes[1:]:  # the driver's /proc environ is its initial one
            with contextlib.suppress(psutil.NoSuchProcess):
                # Processes named ray::... overwrite their environ with their title.
                if environment := process.environ():
                    assert environment.get("RAY_USAGE_STATS_ENABLED") == "0", process.name()
                    checked.append(" ".join(process.cmdline()))
        assert any("dashboard.py" in command for command in checked), checked
    finally:
        ray.shutdown()


def test_make_collector_and_validation():
    factory = functools.partial(GraspEnv)
    collector = ppo.make_collector(factory, CONFIG, workers=1)
    assert isinstance(collector, ppo.LocalCollector)
    collector.close()
    assert ppo.split_slots(4, 2) == (range(0, 2), range(2, 4))
    assert ppo.split_slots(8, 3) == (range(0, 2), range(2, 5), range(5, 8))
    for workers in (0, 5):  # checked before Ray starts
        with pytest.raises(ValueError, match="num_workers"):
            ppo.RayCollector(factory, CONFIG, num_workers=workers)
    with pytest.raises(ValueError, match="max_restarts"):
        ppo.RayCollector(factory, CONFIG, num_workers=2, max_restarts=-1)
    with pytest.raises(ValueError, match="workers_list"):
        collection_throughput(factory, CONFIG, workers_list=(0,))
    for key in ("address", "_node_ip_address", "include_dashboard", "dashboard_host"):
        with pytest.raises(ValueError, match=f"may not set {key}: .* 127.0.0.1 only"):
            start_local_ray(1, {key: "0.0.0.0"})
        with pytest.raises(ValueError, match=key):  # checked before Ray starts
            ppo.RayCollector(factory, CONFIG, num_workers=1, ray_init_kwargs={key: "0.0.0.0"})
    assert not ray.is_initialized()


def test_local_ray_that_would_listen_beyond_loopback_is_shut_down(monkeypatch):
    """Should Ray stop honouring the single-machine switch, the start fails closed."""
    if ray.is_initialized():
        pytest.skip("Ray is already running in this process")
    monkeypatch.setattr(distributed, "_loopback_node_address", contextlib.nullcontext)
    try:
        start_local_ray(num_cpus=1)
    except RuntimeError as error:
        assert "would listen on every interface; it was shut down" in str(error)
        assert "--ray-address" in str(error)
        assert not ray.is_initialized()
    else:
        address = ray.util.get_node_ip_address()
        ray.shutdown()
        assert is_loopback(address)
        pytest.skip("this machine has no address but loopback")


@pytest.mark.slow
def test_ray_collector_starts_and_stops_its_own_ray():
    """Runs before the module's Ray instance exists (in file order); skipped otherwise."""
    if ray.is_initialized():
        pytest.skip("Ray is already running in this process")
    config = dataclasses.replace(CONFIG, batch_size=64)
    local = ppo.LocalCollector(GraspEnv, config)
    networks = ppo.make_networks(local.environment_spec, config)
    (variables,) = ppo.PPOLearner(networks, config).get_variables(["policy"])
    expected = local.collect(variables, 3)
    local.close()
    collector = ppo.RayCollector(GraspEnv, config, num_workers=1)
    assert collector.owns_ray and ray.is_initialized()
    assert is_loopback(ray.util.get_node_ip_address())
    assert_batches_equal(collector.collect(variables, 3), expected)
    collector.close()
    assert not ray.is_initialized()
    collector.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        collector.collect(variables, 3)


@pytest.fixture(scope="module")
def ray_instance():
    if ray.is_initialized():
        yield
        return
    start_local_ray(num_cpus=2)  # as RayCollector starts Ray
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def crash_flag(tmp_path_factory) -> Path:
    """Creating this file makes one worker of `ray_collector` die mid-batch."""
    return tmp_path_factory.mktemp("crash") / "crash"


@pytest.fixture(scope="module")
def local_collector():
    collector = ppo.LocalCollector(GraspEnv, CONFIG)
    yield collector
    collector.close()


@pytest.fixture(scope="module")
def ray_collector(ray_instance, crash_flag):
    collector = ppo.RayCollector(
        functools.partial(GraspEnv, crash_flag=str(crash_flag)),
        CONFIG,
        num_workers=2,
        worker_cpus=WORKER_CPUS,
    )
    assert not collector.owns_ray
    yield collector
    collector.close()


@pytest.fixture(scope="module")
def reference(local_collector):
    """Variables for batches 0 and 1 (after one update, so the normaliser is fitted) and
    the local collector's batches and per-slot episode ids for them."""
    learner = ppo.PPOLearner(ppo.make_networks(local_collector.environment_spec, CONFIG), CONFIG)
    out = []
    for batch_index in range(2):
        (variables,) = learner.get_variables(["policy"])
        batch = local_collector.collect(variables, batch_index)
        ids = [list(env.episode_ids) for env in local_collector.environments]
        out.append((variables, batch, ids))
        learner.learn(batch)
    return out


@pytest.mark.slow
def test_ray_collector_matches_local_bit_for_bit(ray_collector, local_collector, reference):
    assert ray_collector.slots == (range(0, 2), range(2, 4))
    assert ray_collector.environment_spec == local_collector.environment_spec
    for batch_index, (variables, expected, expected_ids) in enumerate(reference):
        batch = ray_collector.collect(variables, batch_index)
        assert batch.observations.shape == (CONFIG.steps_per_env, 4, expected.observations.shape[2])
        assert_batches_equal(batch, expected)
        assert batch.stats() == expected.stats()
        # The same episodes in every slot: ids of all episodes started in this batch.
        ids = ray_collector.map_environments(lambda env: list(env.episode_ids))
        assert ids == expected_ids
        assert all(len(slot_ids) >= 2 for slot_ids in ids)  # episodes ended and reset
        assert int(batch.episode_ends.sum()) == batch.episode_returns.numel() > 0
        assert batch.num_physics_errors == 4  # one per slot, at PHYSICS_ERROR_STEP
        assert torch.all(batch.discounts[PHYSICS_ERROR_STEP - 1] == 0)
    assert len(ray_collector.worker_times_s) == 2
    # The batches differ from each other: the seeds follow the batch index.
    assert not torch.equal(reference[0][1].observations[0], reference[1][1].observations[0])


@pytest.mark.slow
def test_inexact_collector_agrees_up_to_round_off(ray_instance, reference):
    """exact=False: each worker evaluates its own [2, D] stack; first steps agree closely."""
    variables, expected, _ = reference[0]
    with ppo.RayCollector(
        GraspEnv, CONFIG, num_workers=2, exact=False, worker_cpus=WORKER_CPUS
    ) as collector:
        batch = collector.collect(variables, 0)
    assert batch.actions.shape == expected.actions.shape
    assert torch.equal(batch.observations[0], expected.observations[0])  # same resets
    torch.testing.assert_close(batch.actions[0], expected.actions[0], rtol=0, atol=1e-5)
    torch.testing.assert_close(batch.values[0], expected.values[0], rtol=0, atol=1e-5)


def slip_env() -> dm_env.Environment:
    return suite.load(
        DOMAIN,
        "stabilize_constant",
        task_kwargs={**TASK_KWARGS, "slip_prediction": "exact"},
    )


@pytest.mark.slow
def test_workers_batching_their_branches_match_local_bit_for_bit(ray_instance):
    """branch_threads on Ray workers: each batches its own slots' slip branches."""
    config = dataclasses.replace(CONFIG, batch_size=64)
    local = ppo.LocalCollector(slip_env, config)
    networks = ppo.make_networks(local.environment_spec, config)
    (variables,) = ppo.PPOLearner(networks, config).get_variables(["policy"])
    expected = local.collect(variables, 0)
    local.close()
    with ppo.make_collector(
        slip_env, config, workers=2, branch_threads=2, worker_cpus=WORKER_CPUS
    ) as collector:
        calls = collector.map_environments(lambda env: env.task.slip_predictor.batcher.calls)
        assert_batches_equal(collector.collect(variables, 0), expected)
        after = collector.map_environments(lambda env: env.task.slip_predictor.batcher.calls)
    assert [a > c for a, c in zip(after, calls)] == [True] * config.num_envs


@pytest.mark.slow
def test_worker_killed_before_a_batch_is_replaced(ray_collector, reference, caplog):
    variables, expected, _ = reference[1]
    restarts = ray_collector.restarts
    ray.kill(ray_collector.workers[1], no_restart=True)
    with caplog.at_level(logging.WARNING, logger="grab_suite.agents.ppo.distributed"):
        batch = ray_collector.collect(variables, 1)
    assert_batches_equal(batch, expected)
    assert ray_collector.restarts == restarts + 1
    assert any("Ray worker 1 (slots 2-3) died" in r.getMessage() for r in caplog.records)


@pytest.mark.slow
def test_worker_dying_mid_batch_is_replaced(ray_collector, reference, crash_flag, caplog):
    variables, expected, _ = reference[0]
    restarts = ray_collector.restarts
    crash_flag.touch()  # the first worker to reach step CRASH_STEP deletes it and exits
    with caplog.at_level(logging.WARNING, logger="grab_suite.agents.ppo.distributed"):
        batch = ray_collector.collect(variables, 0)
    assert not crash_flag.exists()
    assert_batches_equal(batch, expected)
    assert ray_collector.restarts == restarts + 1
    assert any("died during batch 0" in r.getMessage() for r in caplog.records)


@pytest.mark.slow
def test_workers_dying_too_often_raise(ray_instance, reference, tmp_path):
    flag = tmp_path / "crash"
    flag.touch()  # every worker dies at step CRASH_STEP of every batch
    factory = functools.partial(GraspEnv, crash_flag=str(flag), crash_always=True)
    variables = reference[0][0]
    with ppo.RayCollector(
        factory, CONFIG, num_workers=1, max_restarts=1, worker_cpus=WORKER_CPUS
    ) as collector:
        message = r"worker 0 \(slots 0-3\) died during batch 0 .*max_restarts=1"
        with pytest.raises(ppo.CollectionError, match=message):
            collector.collect(variables, 0)
        assert collector.restarts == 2  # one retry, then a fresh worker for the next batch
        flag.unlink()
        batch = collector.collect(variables, 0)  # usable again once the cause is gone
    assert_batches_equal(batch, reference[0][1])


@pytest.mark.slow
def test_train_with_ray_collector_equals_local_training(ray_collector, tmp_path):
    config = dataclasses.replace(CONFIG, num_batches=2)
    ray_run = ppo.train(None, config, tmp_path / "ray", collector=ray_collector, progress=False)
    local_run = ppo.train(GraspEnv, config, tmp_path / "local", progress=False)
    for run in (ray_run, local_run):
        assert (run / "checkpoints" / "ckpt_00002.pt").exists()
        assert (run / "checkpoints" / "latest.pt").exists()
    ray_state = torch.load(ray_run / "checkpoints" / "latest.pt", weights_only=True)
    local_state = torch.load(local_run / "checkpoints" / "latest.pt", weights_only=True)
    for key, value in local_state["learner"]["networks"].items():
        assert torch.equal(ray_state["learner"]["networks"][key], value), key

    def rows(run: Path) -> list[dict[str, str]]:
        with (run / "metrics.csv").open(newline="") as file:
            return [
                {k: v for k, v in row.items() if k not in ppo.TIME_COLUMNS}
                for row in csv.DictReader(file)
            ]

    assert rows(ray_run) == rows(local_run)
    assert len(rows(ray_run)) == 2


def test_local_ray_is_not_started_twice(ray_instance):
    with pytest.raises(RuntimeError, match="already initialised"):
        start_local_ray(num_cpus=1)


def test_workers_that_cannot_be_placed_raise(ray_instance):
    with pytest.raises(ppo.CollectionError, match="did not start within"):
        ppo.make_collector(GraspEnv, CONFIG, workers=2, worker_cpus=3, start_timeout_s=1)


@pytest.mark.slow
def test_collection_throughput(ray_instance):
    config = dataclasses.replace(CONFIG, batch_size=64)
    rows = collection_throughput(
        GraspEnv, config, workers_list=(1,), batches=1, worker_cpus=WORKER_CPUS
    )
    assert ray.is_initialized()  # it used the module's instance and left it running
    assert [(row["collector"], row["workers"]) for row in rows] == [("local", 0), ("ray", 1)]
    for row in rows:
        assert row["env_steps_per_s"] > 0 and row["learn_s"] > 0 and row["setup_s"] > 0
        assert row["identical_to_local"]
