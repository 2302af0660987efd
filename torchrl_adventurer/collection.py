"""Collectors and their weight-sync schemes: the workers' envs (novelty scored
in them, the resettable premise), one-process, multi-process and Ray
collectors, and the schemes that send the policy's and the estimator's
weights to the workers after each update.

They take explicit arguments (no recipe config), so a pipeline of one's own
can call them; :class:`~torchrl_adventurer.trainers.AdventurerTrainer` maps
its config onto them.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.envs import Compose, EnvBase, ParallelEnv, TransformedEnv
from torchrl.envs.utils import RandomPolicy
from torchrl.weight_update import MultiProcessWeightSyncScheme

from ._compat import forget_sender_state, set_ray_weight_sync_timeout
from .envs.factory import make_env
from .envs.intrinsic import NoveltyTransform
from .envs.memory import AdaptiveResetShare, NoveltyMemory, ResetToNovelState
from .models import ExploreFromMemory

__all__ = [
    "ESTIMATOR_MODEL_ID",
    "MP_WEIGHT_SYNC_TIMEOUT_S",
    "NoveltyCollector",
    "POLICY_AND_ESTIMATOR_MODEL_ID",
    "PatientSyncScheme",
    "SyncedBatches",
    "make_collector",
    "make_worker_env",
    "ray_scoring_problem",
    "resettable_memory",
    "resettable_share",
]


def _copy(novelty: NoveltyTransform) -> NoveltyTransform:
    """Another transform over the same estimator (one transform object per env)."""
    return NoveltyTransform(novelty.estimator, in_keys=novelty.in_keys, last_frames=novelty.last_frames)


#: the model id of the estimator in the weight-sync schemes: an attribute of
#: the workers' collector (:class:`NoveltyCollector`), without dots
ESTIMATOR_MODEL_ID = "estimator"
#: the model id of the policy and the estimator together, on Ray (:class:`NoveltyCollector`)
POLICY_AND_ESTIMATOR_MODEL_ID = "policy_and_estimator"


class NoveltyCollector(Collector):
    """TorchRL's ``Collector`` that exposes the estimator scoring in its env as
    ``collector.estimator``, so a weight-sync scheme reaches it under the model
    id :data:`ESTIMATOR_MODEL_ID`. A dotted path such as
    ``"env.transform[-1].estimator"`` would name it as well, but TorchRL 0.15's
    ``RayCollector`` splits model ids on dots when it connects the remote
    receivers (``cascade_execute(f"_receiver_schemes['{model_id}'].connect")``),
    and the transform's index changes with the resettable premise."""

    def __init__(self, *args, **kwargs):
        set_ray_weight_sync_timeout()  # a remote collector's side of the Ray weight sync
        super().__init__(*args, **kwargs)

    @property
    def policy_and_estimator(self) -> torch.nn.ModuleDict:
        """The policy and the estimator as one module (model id
        :data:`POLICY_AND_ESTIMATOR_MODEL_ID`), for one Ray weight-sync scheme
        that carries both: TorchRL 0.15's remote collector receives on every
        registered scheme whenever any one of them sends, so two Ray schemes
        deadlock. The modules are the collector's own: received weights land
        in them."""
        if getattr(self, "_policy_and_estimator", None) is None:
            self._policy_and_estimator = torch.nn.ModuleDict(
                {"policy": self.get_model("policy"), "estimator": self.estimator}
            )
        return self._policy_and_estimator

    @property
    def estimator(self):
        novelty = _find_transform(self.env, NoveltyTransform)
        if novelty is None:
            raise AttributeError("this collector's env has no NoveltyTransform, so no estimator to sync")
        return novelty.estimator


def _find_transform(env, cls: type):
    """The first transform of type ``cls`` of a ``TransformedEnv``, nested ``Compose`` included (``None``: none)."""
    transforms = [env.transform] if isinstance(env, TransformedEnv) else []
    while transforms:
        t = transforms.pop(0)
        if isinstance(t, cls):
            return t
        if isinstance(t, Compose):
            transforms.extend(t)
    return None


def make_worker_env(
    worker: int,
    name: str,
    *,
    num_envs: int,
    seed: int = 0,
    novelty: NoveltyTransform | None = None,
    memory_size: int | None = None,
    memory_weighting: str = "uniform",
    memory_ranking: str = "novelty",
    epoch_length: int | None = None,
    memory_probability: float | str = 1.0,
    memory_share_rule: str = "goal_learned",
    memory_admission: str = "all",
    **env_kwargs,
) -> EnvBase:
    """Worker ``worker``'s envs (:func:`~torchrl_adventurer.envs.factory.make_env`
    with ``env_kwargs``, seeds from ``seed + 1000 * worker``, always with a batch
    dim), scoring their novelty in the env with ``novelty``; with
    ``memory_size`` (K), the resettable premise after it: a
    :class:`NoveltyMemory` of this worker (ranking states by ``memory_ranking``) whose epoch is ``epoch_length`` steps
    (one collector batch of the worker), in a :class:`ResetToNovelState` over
    :class:`~torchrl_adventurer.envs.EnvSnapshot` that starts a reset from
    memory with probability ``memory_probability`` (``"auto"``: an
    :class:`~torchrl_adventurer.envs.AdaptiveResetShare` with rule
    ``memory_share_rule``), and whose memory takes the states of the episodes
    ``memory_admission`` names (``ResetToNovelState``'s ``admit_from``). Picklable as a
    ``functools.partial``, for collector workers."""
    if memory_size is not None and novelty is None:
        raise ValueError("the resettable premise (memory_size) needs a novelty estimator to rank states by")
    env = make_env(
        name,
        num_envs=num_envs,
        seed=seed + 1000 * worker,
        snapshots=memory_size is not None,
        batched=True,
        **env_kwargs,
    )
    if novelty is not None:
        env.append_transform(_copy(novelty))
    if memory_size is not None:
        share = AdaptiveResetShare(rule=memory_share_rule) if memory_probability == "auto" else memory_probability
        env.append_transform(
            ResetToNovelState(
                NoveltyMemory(
                    memory_size,
                    weighting=memory_weighting,
                    ranking=memory_ranking,
                    epoch_length=epoch_length,
                    seed=seed + worker,
                ),
                probability=share,
                admit_from=memory_admission,
            )
        )
    return env


def make_collector(
    env_fn: Callable[[int], EnvBase],
    actor,
    *,
    frames_per_batch: int,
    total_frames: int,
    num_workers: int | None = None,
    asynchronous: bool = False,
    novelty: NoveltyTransform | None = None,
    device: str = "cpu",
    start_method: str | None = None,
    ray_collectors: int | None = None,
    workers_per_collector: int = 1,
    ray_address: str | None = None,
    explore_from_memory: bool = False,
):
    """The collector of a run. ``env_fn(worker)`` builds a worker's envs (a
    ``functools.partial`` of :func:`make_worker_env`); ``novelty`` is the
    learner's transform when those envs score novelty (worker-side scoring),
    else ``None`` (the learner scores the collected batch). ``actor=None``: a
    uniform-random policy; ``explore_from_memory``: ``actor`` in the episodes
    from the env's start, uniform-random actions in those the resettable
    premise started from its memory (:class:`~torchrl_adventurer.models.ExploreFromMemory`,
    one process only). The policy is feed-forward, so the collectors add
    none of TorchRL's recurrent-policy transforms.

    - ``num_workers=None``, ``ray_collectors=None``: one ``Collector`` in this
      process; a worker-side estimator is the learner's own.
    - ``num_workers=N``: a ``MultiSyncCollector`` of N processes, started with
      TorchRL's start method (``spawn`` unless the program set one), or with
      ``start_method``, which this sets as the program's global start method
      (the only one TorchRL 0.15's ``MultiSyncCollector`` reads). With
      ``asynchronous=True``, TorchRL's ``MultiAsyncCollector`` instead: its
      workers collect on while the learner updates, and each iteration yields
      the batch one worker finished (``frames_per_batch`` frames of its envs).
      With one worker, a batch starts with the weights of one update before
      and the worker applies newer ones as they arrive: at most one update
      behind.
    - ``ray_collectors=N``: TorchRL's ``RayCollector`` with N remote
      collectors of ``workers_per_collector`` env processes each, on a local
      Ray instance sized to this machine or, with ``ray_address`` (``auto``,
      ``HOST:PORT``), on a running cluster (:class:`SyncedBatches`).

    In the last two, ``update_policy_weights_()`` sends the policy's weights
    and, with worker-side scoring, the estimator's (parameters and buffers, the
    input normaliser's statistics among them) to every worker, through the
    same TorchRL weight-sync scheme: ``MultiProcessWeightSyncScheme``, or
    ``RayWeightSyncScheme`` on Ray; the workers' collectors are
    :class:`NoveltyCollector`, whose ``estimator`` attribute (model id
    :data:`ESTIMATOR_MODEL_ID`) is the one in their env. A worker applies them
    between two batches, so each batch is collected and scored with one
    version of both."""
    if num_workers is None and ray_collectors is None:
        env = env_fn(0)
        if explore_from_memory:
            if actor is None:
                raise ValueError("explore_from_memory switches a policy's actions per episode: pass the policy")
            actor = ExploreFromMemory(actor, env.full_action_spec)
        actor = RandomPolicy(env.full_action_spec) if actor is None else actor
        return Collector(
            env,
            actor,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            device=device,
            storing_device=device,  # the batch lands where the learner works on it
            env_device="cpu",
            auto_register_policy_transforms=False,
        )
    if explore_from_memory:
        raise ValueError(
            "explore_from_memory runs in one process (the policy that switches per episode is built on the "
            "collector's env): num_workers=None and ray_collectors=None"
        )
    if actor is None:
        raise ValueError(
            "a multi-process or Ray collector needs a policy (a random one runs in one process: num_workers=None)"
        )
    estimator = novelty.estimator.sync_copies_by_scheme() if novelty is not None else None
    if ray_collectors is not None:
        return SyncedBatches.on_ray(
            env_fn,
            actor,
            estimator,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            num_collectors=ray_collectors,
            workers_per_collector=workers_per_collector,
            address=ray_address,
        )
    if start_method is not None:
        torch.multiprocessing.set_start_method(start_method, force=True)
    schemes = {"policy": PatientSyncScheme(strategy="tensordict")}
    if estimator is not None:
        schemes[ESTIMATOR_MODEL_ID] = scheme = EnvModelSyncScheme(strategy="tensordict")
        # TorchRL's choice of start method when the program set none
        ctx = torch.multiprocessing.get_context(torch.multiprocessing.get_start_method(allow_none=True) or "spawn")
        scheme.init_on_sender(
            model=estimator,
            model_id=ESTIMATOR_MODEL_ID,
            devices=[torch.device("cpu")] * num_workers,
            num_workers=num_workers,
            ctx=ctx,
        )
    collector = (MultiAsyncCollector if asynchronous else functools.partial(MultiSyncCollector, cat_results=0))(
        [functools.partial(env_fn, w) for w in range(num_workers)],
        actor,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        device="cpu",
        storing_device="cpu",
        auto_register_policy_transforms=False,
        weight_sync_schemes=schemes,
        collector_class=NoveltyCollector,
    )
    return SyncedBatches(
        collector, {"policy": actor, **({ESTIMATOR_MODEL_ID: estimator} if estimator is not None else {})}
    )


#: how long a worker waits for weights, and the trainer for a worker's acknowledgement
MP_WEIGHT_SYNC_TIMEOUT_S = 600.0


class PatientSyncScheme(MultiProcessWeightSyncScheme):
    """``MultiProcessWeightSyncScheme`` whose queues wait
    :data:`MP_WEIGHT_SYNC_TIMEOUT_S` instead of TorchRL 0.15's fixed 10 s.

    A spawned worker starts waiting for its initial weights as soon as it is
    up, while the trainer sends them only once every worker is up: on 2
    loaded cores (an exploration grid beside the run) the next worker's
    imports took longer than 10 s, and the first failed with ``queue.Empty``
    deep inside ``MultiSyncCollector``. The timeout is the transports' own
    ``timeout``, set through the scheme's public ``sender_transports`` /
    ``receiver_transport``."""

    def init_on_sender(self, *args, **kwargs):
        out = super().init_on_sender(*args, **kwargs)
        for transport in self.sender_transports.values():
            transport.timeout = MP_WEIGHT_SYNC_TIMEOUT_S
        return out

    def init_on_receiver(self, *args, **kwargs):
        out = super().init_on_receiver(*args, **kwargs)
        if self.receiver_transport is not None:
            self.receiver_transport.timeout = MP_WEIGHT_SYNC_TIMEOUT_S
        return out


class EnvModelSyncScheme(PatientSyncScheme):
    """``MultiProcessWeightSyncScheme`` for a model inside the workers' envs
    (the estimator), initialised on the sender before the collector starts:
    ``MultiSyncCollector`` resolves model ids on itself, and has no env.

    A spawned worker unpickles the scheme, which drops its sender state. A
    forked one inherits it, and TorchRL 0.15's ``register_scheme_receiver``
    refuses a scheme initialised on both sides (its ``"policy"`` scheme is
    spared only because the worker sets it up earlier). So in any process
    but the sender's the scheme reads as uninitialised on the sender, and
    sets up its receiver from the state pickling would have left."""

    def init_on_sender(self, *args, **kwargs):
        self._sender_pid = os.getpid()
        return super().init_on_sender(*args, **kwargs)

    @property
    def initialized_on_sender(self) -> bool:
        return super().initialized_on_sender and getattr(self, "_sender_pid", None) == os.getpid()

    def init_on_receiver(self, *args, **kwargs):
        if getattr(self, "_sender_pid", os.getpid()) != os.getpid():
            forget_sender_state(self)  # what spawn's pickling does
        return super().init_on_receiver(*args, **kwargs)


def ray_scoring_problem(*, worker_side_scoring: bool, workers_per_collector: int) -> str | None:
    """Why a Ray layout cannot score novelty in its remote collectors (``None``: it can).

    With the resettable premise the remote collectors score novelty in their
    envs, and the estimator's weight-sync scheme reaches each remote
    collector's own process only, not env processes under it. The config
    and :meth:`SyncedBatches.on_ray` both ask this."""
    if worker_side_scoring and workers_per_collector > 1:
        return (
            "resettable=true with collector=ray scores novelty in the remote collectors, whose estimator weights "
            "reach their own process only: set num_workers_per_collector=1 (and raise num_collectors)"
        )
    return None


def resettable_memory(collector) -> NoveltyMemory | None:
    """The resettable premise's memory of a one-process ``Collector``, for its
    checkpoint; ``None`` when its envs have none, or when they live in worker
    processes (``collector=multi`` or ``ray``, whose memories are not
    checkpointed)."""
    reset = _find_transform(collector.env, ResetToNovelState) if isinstance(collector, Collector) else None
    return None if reset is None else reset.memory


def resettable_share(collector) -> AdaptiveResetShare | None:
    """The adaptive reset share of a one-process ``Collector``'s resettable
    premise (``memory_probability=auto``), for its checkpoint; else ``None``."""
    reset = _find_transform(collector.env, ResetToNovelState) if isinstance(collector, Collector) else None
    return None if reset is None else reset.share


def _parallel_workers(env_fn: Callable[[int], EnvBase], workers: range) -> EnvBase:
    """The envs of ``workers``, each in a process of one ``ParallelEnv``."""
    return ParallelEnv(len(workers), [functools.partial(env_fn, w) for w in workers])


class SyncedBatches:
    """A TorchRL multi-process or Ray collector whose
    ``update_policy_weights_()`` sends every synced model's current weights
    (the policy's, and the estimator's with worker-side scoring) through its
    weight-sync schemes: TorchRL's own call without arguments sends the
    policy's only. Batches come laid out ``[num_envs, T]`` whatever the
    collector stacks (Ray: ``[collectors, envs, T]``), and :meth:`shutdown`
    also stops the Ray instance that :meth:`on_ray` started."""

    def __init__(self, collector, models: dict[str, torch.nn.Module], *, owns_ray: bool = False):
        self.collector, self.models, self._owns_ray = collector, models, owns_ray

    @classmethod
    def on_ray(
        cls,
        env_fn: Callable[[int], EnvBase],
        actor,
        estimator=None,
        *,
        frames_per_batch: int,
        total_frames: int,
        num_collectors: int,
        workers_per_collector: int = 1,
        address: str | None = None,
    ) -> SyncedBatches:
        """TorchRL's ``RayCollector``, synchronous (one batch from every remote
        collector per iteration, all collected with the same weights). With
        ``workers_per_collector > 1`` each remote collector steps a
        ``ParallelEnv`` of that many workers' envs (``env_fn(w)`` for its own
        workers ``w``, so every env keeps its own seed), with learner-side
        scoring only (a weight-sync scheme reaches one process level).

        ``RayWeightSyncScheme`` sends over gloo, which takes contiguous tensors
        only (torchrl 0.15, ray 2.60): the image trunk and estimators keep conv
        weights channels-last for speed, so the synced ones are made
        contiguous here (the trunk still runs channels-last inputs)."""
        try:
            import ray
            from torchrl.collectors.distributed import RayCollector
            from torchrl.weight_update import RayWeightSyncScheme
        except ImportError:
            raise ImportError("collector=ray needs Ray: pip install 'torchrl-adventurer[ray]'") from None

        if (
            problem := ray_scoring_problem(
                worker_side_scoring=estimator is not None, workers_per_collector=workers_per_collector
            )
        ) is not None:
            raise ValueError(problem)
        for p in actor.parameters():
            p.data = p.data.contiguous()
        if estimator is not None:  # one scheme for both (NoveltyCollector.policy_and_estimator says why)
            if estimator.is_image:
                estimator.use_contiguous_format()
            models = {POLICY_AND_ESTIMATOR_MODEL_ID: torch.nn.ModuleDict({"policy": actor, "estimator": estimator})}
        else:
            models = {"policy": actor}
        schemes = {model_id: RayWeightSyncScheme(strategy="tensordict") for model_id in models}
        set_ray_weight_sync_timeout()
        owns_ray = not ray.is_initialized()
        init = (
            {"address": address}
            if address
            else {"num_cpus": os.cpu_count(), "include_dashboard": False, "log_to_driver": False}
        )
        n = workers_per_collector
        env_fns = [
            functools.partial(env_fn, c)
            if n == 1
            else functools.partial(_parallel_workers, env_fn, range(c * n, (c + 1) * n))
            for c in range(num_collectors)
        ]
        collector = RayCollector(
            env_fns,
            actor,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            num_collectors=num_collectors,
            sync=True,
            ray_init_config=init,
            collector_class=NoveltyCollector,
            collector_kwargs={"auto_register_policy_transforms": False},
            weight_sync_schemes=schemes,
        )
        if estimator is not None:  # RayCollector resolves model ids on itself; the estimator lives in the workers' envs
            schemes[POLICY_AND_ESTIMATOR_MODEL_ID].model = models[POLICY_AND_ESTIMATOR_MODEL_ID]
        return cls(collector, models, owns_ray=owns_ray)

    def __iter__(self):
        for batch in self.collector:
            yield batch.reshape(-1, batch.shape[-1])

    def update_policy_weights_(self) -> None:
        self.collector.update_policy_weights_(
            weights_dict={k: TensorDict.from_module(m).data for k, m in self.models.items()}
        )

    def shutdown(self) -> None:
        try:
            self.collector.shutdown()
        finally:
            if self._owns_ray:
                import ray

                if ray.is_initialized():
                    ray.shutdown()
