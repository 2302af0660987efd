"""The novelty-estimator protocol, its input normaliser, trainer and registry.

Every estimator (BiGAN, RND, VAE, GAEX) is a :class:`NoveltyEstimator`: it
scores a batch of observations (higher = more novel) and returns its training
losses as a TensorDict of ``loss_*`` terms. Optimisers never live inside an
estimator: :class:`NoveltyTrainer` owns them, so a recipe, a validation script
or a user fits any estimator in a few lines::

    >>> import torch
    >>> from torchrl_adventurer.novelty import NoveltyTrainer, make_estimator
    >>> est = make_estimator("bigan", (8,))
    >>> trainer = NoveltyTrainer(est)
    >>> logs = trainer.step(torch.randn(32, 8))
    >>> sorted(k for k in logs if k.startswith("loss_"))
    ['loss_discriminator', 'loss_generator', 'loss_reconstruction']
    >>> est.score(torch.randn(5, 8)).shape
    torch.Size([5])
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn
from torch.nn.utils import parametrize

from ..stats import fold_moments

__all__ = [
    "NoveltyEstimator",
    "NoveltyTrainer",
    "RunningObsNorm",
    "make_estimator",
    "check_observations",
    "prepare_observations",
    "register_estimator",
    "estimator_names",
    "familiarity_drop",
    "is_estimator_name",
]


class RunningObsNorm(nn.Module):
    """Per-element running mean / std of observations (Chan et al. parallel update).

    Statistics have the full observation shape (per pixel for ``C x H x W``
    frames, per feature for vectors), unlike TorchRL's ``RNDTransform`` which
    keeps ``obs.shape[-1:]`` (per image column). Normalised inputs are clipped to
    ``[-clip, clip]`` as in RND (Burda et al. 2018).

    Args:
        shape: the observation shape (without batch dimensions).

    Keyword Args:
        clip: clipping bound of the normalised input. Default: 5.
        eps: floor on the variance, so constant pixels map to 0 and a new value
            there maps to ``+-clip``. Default: 1e-4 (inputs live in [0, 1]).
    """

    def __init__(self, shape: Sequence[int], *, clip: float = 5.0, eps: float = 1e-4):
        super().__init__()
        self.clip = float(clip)
        self.eps = float(eps)
        self.register_buffer("mean", torch.zeros(tuple(shape)))
        self.register_buffer("var", torch.ones(tuple(shape)))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Fold a batch ``[N, *shape]`` into the running statistics."""
        x = x.reshape(-1, *self.mean.shape).float()
        n = x.shape[0]
        if n == 0:
            return
        fold_moments(self.mean, self.var, self.count, x.mean(0), x.var(0, unbiased=False), n)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.count == 0:
            return x
        std = (self.var + self.eps).sqrt()
        return ((x - self.mean) / std).clamp(-self.clip, self.clip)


def check_observations(obs: torch.Tensor, shape: tuple[int, ...], *, owner: str) -> None:
    """Raise a clear error, naming ``owner`` and the fix, for observations that are not ``[..., *shape]``
    uint8 images or finite floats (float images in [0, 1])."""
    if not isinstance(obs, torch.Tensor):
        raise TypeError(f"{owner} expects a torch.Tensor, got {type(obs).__name__}")
    nd = len(shape)
    if obs.ndim < nd or tuple(obs.shape[obs.ndim - nd :]) != shape:
        hint = ""
        if nd == 3 and obs.ndim >= 3 and tuple(obs.shape[-3:]) == tuple(shape[i] for i in (1, 2, 0)):
            hint = (
                ": these look channels-last (H, W, C); put TorchRL's ToTensorImage (or a permute) before the estimator"
            )
        elif nd == 3 and obs.ndim >= 3 and tuple(obs.shape[-2:]) == shape[1:] and obs.shape[-3] > shape[0]:
            c = shape[0]
            hint = (
                f": a stack of {obs.shape[-3]} frames where the estimator takes {c}; give it the newest, "
                f"obs[..., -{c}:, :, :] (NoveltyTransform(last_frames={c}).input_of does this)"
            )
        raise ValueError(
            f"{owner} expects observations of shape [..., {', '.join(map(str, shape))}], got {tuple(obs.shape)}{hint}"
        )
    if obs.dtype == torch.uint8:
        return
    if not obs.is_floating_point():
        raise TypeError(f"{owner} expects uint8 images or floating-point observations, got dtype {obs.dtype}")
    if not torch.isfinite(obs).all():
        raise ValueError(f"{owner} got non-finite (NaN or Inf) observations")
    if len(shape) == 3 and obs.numel() and float(obs.amax()) > 1.0 + 1e-3:
        # the same frames would score differently from their uint8 originals (scaled by 255)
        raise ValueError(
            f"{owner} got float images with values up to {float(obs.amax()):.4g}: "
            "float images must lie in [0, 1] (uint8 frames are scaled by 255 here); "
            "pass uint8 frames or divide by 255 (TorchRL's ToTensorImage does)"
        )


def prepare_observations(
    obs: torch.Tensor, shape: tuple[int, ...], *, owner: str, norm: RunningObsNorm | None = None
) -> torch.Tensor:
    """:func:`check_observations`, then ``[N, *shape]`` floats: ``uint8`` scaled to [0, 1], the batch dims
    flattened, and normalised by ``norm`` when given."""
    check_observations(obs, shape, owner=owner)
    x = obs.reshape(-1, *shape)
    x = x.float().div_(255.0) if obs.dtype == torch.uint8 else x.float()
    return x if norm is None else norm(x)


class NoveltyEstimator(nn.Module):
    """Base class of novelty estimators.

    Subclasses implement :meth:`_score` and :meth:`_loss` on *preprocessed*
    inputs of shape ``[N, *observation_shape]`` and declare :meth:`param_groups`.

    Preprocessing happens in exactly one place, :meth:`preprocess`: it checks
    the trailing shape, the dtype and finiteness, scales ``uint8`` images to
    ``[0, 1]`` (``x / 255``), flattens the batch dimensions and, if the estimator
    has an input normaliser, applies it. Image estimators end their
    ``__init__`` with :meth:`use_channels_last`.

    Args:
        observation_shape: the shape of one observation, e.g. ``(1, 84, 84)`` or ``(31,)``.

    Keyword Args:
        normalize_obs: keep a :class:`RunningObsNorm` of the inputs. Its
            statistics are updated by :meth:`update_normalizer` (the trainer
            calls it on each batch it trains on).
    """

    #: names of the loss terms returned by :meth:`loss`
    loss_keys: tuple[str, ...] = ()
    #: Adam learning rate per parameter group, used when the trainer is given none
    default_lr: dict[str, float] = {}

    def __init__(self, observation_shape: Sequence[int], *, normalize_obs: bool = True):
        super().__init__()
        shape = tuple(int(s) for s in observation_shape)
        if not shape or any(s <= 0 for s in shape):
            raise ValueError(f"observation_shape must be a non-empty tuple of positive ints, got {observation_shape!r}")
        if len(shape) not in (1, 3):
            raise ValueError(f"observation_shape must be (D,) for vectors or (C, H, W) for images, got {shape}")
        if len(shape) == 3 and shape[-1] in (1, 3, 4) and shape[0] > 4:
            raise ValueError(
                f"observation_shape {shape} looks channels-last (H, W, C); the estimators take (C, H, W) images: "
                "put TorchRL's ToTensorImage (or a permute) before them"
            )
        self.observation_shape = shape
        self.obs_norm = RunningObsNorm(shape) if normalize_obs else None
        self._home_pid = os.getpid()

    def __setstate__(self, state):
        super().__setstate__(state)
        if os.getpid() != self._home_pid:
            self._unpickled_in = os.getpid()  # sent to this process by value (a spawned worker's copy)

    def __reduce__(self):
        """Pickle as the :func:`make_estimator` call that built it plus its
        ``state_dict``: torch refuses to pickle parametrized modules (the BiGAN's
        spectral norm) any other way, and a spawned worker needs a copy."""
        recipe = getattr(self, "_recipe", None)
        if recipe is None:
            return super().__reduce__()
        return (
            _rebuild,
            (recipe, self.state_dict(), self._home_pid, self.weight_synced, getattr(self, "_channels_last", False)),
        )

    @property
    def weight_synced(self) -> bool:
        """Whether copies of this estimator in other processes receive the
        trainer's weights through a TorchRL weight-sync scheme (see
        :meth:`sync_copies_by_scheme`)."""
        return getattr(self, "_weight_synced", False)

    def sync_copies_by_scheme(self) -> NoveltyEstimator:
        """Declare that every copy sent to another process (a collector worker,
        a Ray actor) is kept current by a TorchRL weight-sync scheme that sends
        it this estimator's parameters and buffers, the input normaliser's
        statistics among them, after each update: such copies are not stale
        (:meth:`stale_copy_reason`), and are never trained or re-normalised
        where they score. :func:`~torchrl_adventurer.collection.make_collector`
        calls it when it registers the scheme. Returns ``self``."""
        self._weight_synced = True
        return self

    def stale_copy_reason(self) -> str | None:
        """Why this estimator, in this process, may not follow the updates the
        trainer makes to the original (``None``: it does).

        In the process that built it, it is the original. A forked worker shares
        it if its weights and normaliser are in shared memory
        (``share_memory()`` before the fork). A worker started by ``spawn``
        unpickles a copy of its own, even of shared weights (measured with
        TorchRL 0.15's ``ParallelEnv``). Any copy is current if a weight-sync
        scheme sends it the updates (:meth:`sync_copies_by_scheme`)."""
        pid = os.getpid()
        if pid == self._home_pid or self.weight_synced:
            return None
        if getattr(self, "_unpickled_in", None) == pid:
            return (
                "it was sent to this process by value: a spawned worker unpickles its own copy, even of shared weights"
            )
        private = [n for n, t in [*self.named_parameters(), *self.named_buffers()] if not t.is_shared()]
        return f"{private[0]!r} is not in shared memory" if private else None

    @property
    def normalizes_inputs(self) -> bool:
        """Whether :meth:`update_normalizer` has statistics to fill (a warm-up pays off)."""
        return self.obs_norm is not None

    @property
    def is_image(self) -> bool:
        return len(self.observation_shape) == 3

    def use_channels_last(self) -> None:
        """Store conv weights channels-last (NHWC), which oneDNN runs faster on
        CPU (``benchmarks/estimators.py``); image estimators call it at the end
        of ``__init__``, before any ``share_memory()``. Inputs may stay NCHW."""
        if self.is_image:
            self.to(memory_format=torch.channels_last)
            self._channels_last = True

    def use_contiguous_format(self) -> NoveltyEstimator:
        """Store conv weights contiguous (NCHW) again, here and in every copy
        unpickled from this one: TorchRL's ``RayWeightSyncScheme`` sends and
        receives tensors over gloo, which takes contiguous tensors only
        (torchrl 0.15, ray 2.60). Returns ``self``."""
        self.to(memory_format=torch.contiguous_format)
        self._channels_last = False
        return self

    # ------------------------------------------------------------------ input
    def check_obs(self, obs: torch.Tensor) -> None:
        """Raise a clear error for a wrong shape, dtype or non-finite values."""
        check_observations(obs, self.observation_shape, owner=type(self).__name__)

    def preprocess(self, obs: torch.Tensor, *, normalize: bool = True) -> torch.Tensor:
        """Validate, scale uint8 to [0, 1], flatten batch dims, normalise."""
        norm = self.obs_norm if normalize else None
        return prepare_observations(obs, self.observation_shape, owner=type(self).__name__, norm=norm)

    #: the generator a loss draws its noise from (BiGAN's and GAEX's z, GAEX's reference noise); None: torch's
    #: global one. :meth:`drawing_from` sets it for the duration of a training step.
    _rng: torch.Generator | None = None

    @contextmanager
    def drawing_from(self, generator: torch.Generator | None) -> Iterator[None]:
        """Losses computed inside draw their random numbers from ``generator``
        (here and in member estimators, an ensemble's), not from torch's global
        one: a trainer whose update runs beside other work drawing from the
        global generator stays reproducible. ``None`` changes nothing."""
        if generator is None:
            yield
            return
        owners = [m for m in self.modules() if isinstance(m, NoveltyEstimator)]
        before = [m.__dict__.get("_rng", _UNSET) for m in owners]  # a nested call puts back what the outer one set
        for m in owners:
            m._rng = generator
        try:
            yield
        finally:
            for m, old in zip(owners, before):
                if old is _UNSET:
                    del m._rng  # back to the class default, None (nothing unpicklable stays on the instance)
                else:
                    m._rng = old

    def randn_like(self, x: torch.Tensor) -> torch.Tensor:
        """``torch.randn_like(x)``, from :meth:`drawing_from`'s generator when one is set."""
        if self._rng is None:
            return torch.randn_like(x)
        return torch.randn(x.shape, generator=self._rng, dtype=x.dtype, device=x.device)

    @contextmanager
    def scoring(self) -> Iterator[None]:
        """Eval mode while scoring: no spectral-norm power iteration, no dropout,
        so a score never changes the estimator (restores the previous mode)."""
        was_training = self.training
        self.eval()
        try:
            with parametrize.cached():  # spectral-norm weights computed once per call
                yield
        finally:
            self.train(was_training)

    @torch.no_grad()
    def update_normalizer(self, obs: torch.Tensor) -> None:
        if self.obs_norm is not None:
            self.obs_norm.update(self.preprocess(obs, normalize=False))

    # --------------------------------------------------------------- protocol
    @torch.no_grad()
    def score(self, obs: torch.Tensor) -> torch.Tensor:
        """Novelty of each observation, shape ``obs.shape[:-len(observation_shape)]``."""
        batch_shape = obs.shape[: obs.ndim - len(self.observation_shape)] if isinstance(obs, torch.Tensor) else None
        x = self.preprocess(obs)
        with self.scoring():
            return self._score(x).reshape(batch_shape)

    def loss(self, obs: torch.Tensor, *, terms: Iterable[str] | None = None) -> TensorDict:
        """Training losses on a batch, a TensorDict of scalar ``loss_*`` terms.

        ``terms`` restricts the computation to some loss keys (a trainer that
        steps one parameter group at a time uses it to skip work).
        """
        x = self.preprocess(obs)
        wanted = set(self.loss_keys if terms is None else terms)
        unknown = wanted - set(self.loss_keys)
        if unknown:
            raise KeyError(f"{type(self).__name__} has no loss terms {sorted(unknown)}; known: {list(self.loss_keys)}")
        return self._loss(x, wanted)

    @torch.no_grad()
    def embed(self, obs: torch.Tensor) -> torch.Tensor:
        """An embedding ``phi(s)`` of each observation, ``[N, d]`` for ``[N, *observation_shape]``
        (no gradient, never changes the estimator): what
        :class:`~torchrl_adventurer.envs.EpisodicNovelty` measures an episode's
        states with. The BiGAN gives its encoder's E(s), RND its predictor's output."""
        x = self.preprocess(obs)
        with self.scoring():
            return self._embed(x).reshape(x.shape[0], -1)

    def _embed(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError(
            f"{type(self).__name__} has no embedding for an episodic bonus; use one that has (bigan, rnd, "
            "or an ensemble of them), or pass EpisodicNovelty an embedding module of your own"
        )

    @torch.no_grad()
    def diagnostics(self, obs: torch.Tensor) -> dict[str, float]:
        """Estimator-specific numbers to log beside the novelty, on a sample of
        visited states (keys without a namespace; the recipe logs them under
        ``novelty/``). Default: none."""
        return {}

    def on_train_step(self) -> None:
        """Called by :class:`NoveltyTrainer` after each training step (all groups
        stepped): the place for state that follows the weights, such as an EMA
        copy used for scoring. Default: nothing."""

    def param_groups(self) -> dict[str, tuple[list[nn.Parameter], tuple[str, ...]]]:
        """Parameter groups stepped in order, each with the loss terms it minimises.

        Adversarial estimators return the discriminator group first, then the
        encoder / generator group.
        """
        raise NotImplementedError

    def _score(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _loss(self, x: torch.Tensor, terms: set[str]) -> TensorDict:
        raise NotImplementedError

    def extra_repr(self) -> str:
        return f"observation_shape={self.observation_shape}"


class NonFiniteUpdate(FloatingPointError):
    """An estimator update met a non-finite loss or gradient (and was rolled back)."""


def autocast_dtype(compute_dtype: torch.dtype | None) -> torch.dtype | None:
    """The dtype to run ``torch.autocast`` in for a ``compute_dtype`` argument
    (``ImageTrunk``, :class:`NoveltyTrainer`): ``torch.bfloat16``, or ``None``
    for float32 (no autocast); anything else is refused."""
    if compute_dtype not in (None, torch.float32, torch.bfloat16):
        raise ValueError(f"compute_dtype must be None, torch.float32 or torch.bfloat16, got {compute_dtype}")
    return None if compute_dtype == torch.float32 else compute_dtype


#: /proc/cpuinfo flags of CPUs that compute bfloat16 matmuls and convs natively (oneDNN uses them)
NATIVE_BF16_FLAGS = ("avx512_bf16", "amx_bf16")


def cpu_computes_bfloat16(cpuinfo: str | Path = "/proc/cpuinfo") -> bool | None:
    """Whether this CPU computes bfloat16 natively (AVX-512 BF16 or AMX), from
    ``cpuinfo``'s flags; ``None`` where that file does not exist (not Linux).
    Without them torch emulates bfloat16: a BiGAN step on 84 x 84 frames at
    batch 64 took 7x as long as in float32 on an AVX2 CPU, where one with
    AVX-512 BF16 ran it 1.14x faster (Performance page, "bfloat16 compute on
    the CPU")."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return None
    flags = {f for line in text.splitlines() if line.startswith("flags") for f in line.split(":", 1)[-1].split()}
    return any(f in flags for f in NATIVE_BF16_FLAGS)


class NoveltyTrainer:
    """Fits a :class:`NoveltyEstimator`: one optimiser per parameter group.

    ``step(obs)`` does one update on a batch: it folds the batch into the input
    normaliser (optional), then, for each parameter group in order
    (adversarial estimators: discriminator first, then encoder / generator),
    recomputes the group's loss terms with the current weights and takes one
    Adam step on that group only: the alternating updates of Goodfellow et
    al. 2014 and Donahue et al. 2017, E/G's step against the D that D's step
    left. With ``joint_step=True`` every group's terms come from one forward
    pass instead, each group's gradient is taken from it, and then every
    optimiser steps: simultaneous gradient steps, E/G's against the D before
    D's step. For the BiGAN that is one forward pass of E, G and D per step
    instead of two (``benchmarks/estimators.py`` measures both); it is a
    different update, so the grids' runs used the default.

    Args:
        estimator: the estimator to train.

    Keyword Args:
        lr: Adam learning rate, a float or a ``{group: lr}`` dict. Default: the
            estimator's ``default_lr``, else 1e-4.
        betas: Adam betas. Default: (0.5, 0.999), the usual choice for GANs
            (Radford et al. 2016); it also serves the non-adversarial estimators.
        batch_size: if set, each ``step`` trains on a random sub-sample of this
            many observations (RND trains on 25 % of each batch).
        update_normalizer: fold each batch into the estimator's input normaliser.
        max_grad_norm: gradient-norm clip per group (``None``: no clipping).
        max_consecutive_failures: how many :meth:`update` calls in a row may
            meet a non-finite loss or gradient before the trainer gives up.
        joint_step: one forward pass for every group's loss terms, then
            every group's step (see above). Default: False, alternating steps.
        compute_dtype: ``torch.bfloat16`` computes the loss terms under
            ``torch.autocast`` (the networks' matmuls and convs in bfloat16;
            weights, gradients, Adam's state and the losses' reductions in
            float32): on a CPU with AVX-512 BF16 a BiGAN step on frames is
            1.14x faster at batch 64 and about 1.4x at 128. Scoring is not
            affected (:meth:`NoveltyEstimator.score` runs in float32).
            Default: None, float32.
        generator: every random draw of the training (the subsets and
            minibatches :meth:`update` picks, the losses' noise through
            :meth:`NoveltyEstimator.drawing_from`) comes from it, so an
            update that runs beside other work (``novelty_concurrent``, in a
            thread beside the PPO update) draws the same numbers whatever
            that work draws; its state is in :meth:`state_dict`. Default:
            None, torch's global generator.

    A non-finite loss or gradient is never stepped on. :meth:`update` then
    rolls the estimator and the optimisers back to where they were before the
    update, skips the batch (``skipped_updates`` in its logs, 1 for a skipped
    batch) and goes on: a diverging estimator costs that batch's training, not
    the run. Only ``max_consecutive_failures`` skipped batches in a row raise
    :class:`NonFiniteUpdate`. A direct :meth:`step` rolls back its own step and
    raises :class:`NonFiniteUpdate` at once.
    """

    def __init__(
        self,
        estimator: NoveltyEstimator,
        *,
        lr: float | dict[str, float] | None = None,
        betas: tuple[float, float] = (0.5, 0.999),
        batch_size: int | None = None,
        update_normalizer: bool = True,
        max_grad_norm: float | None = 10.0,
        max_consecutive_failures: int = 10,
        joint_step: bool = False,
        compute_dtype: torch.dtype | None = None,
        generator: torch.Generator | None = None,
    ):
        if not isinstance(estimator, NoveltyEstimator):
            raise TypeError(f"NoveltyTrainer needs a NoveltyEstimator, got {type(estimator).__name__}")
        if max_consecutive_failures <= 0:
            raise ValueError(f"max_consecutive_failures must be positive, got {max_consecutive_failures}")
        self.max_consecutive_failures = max_consecutive_failures
        self.compute_dtype = autocast_dtype(compute_dtype)
        self.generator = generator
        #: batches :meth:`update` skipped (non-finite loss or gradient), in all and in a row
        self.skipped_updates, self.consecutive_failures = 0, 0
        if batch_size is not None and batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        self.estimator = estimator
        self.batch_size = batch_size
        self.update_normalizer = update_normalizer
        self.max_grad_norm = max_grad_norm
        self.groups = estimator.param_groups()
        self.joint_step = bool(joint_step)
        if self.joint_step:
            owner: dict[int, str] = {}
            for name, (params, _) in self.groups.items():
                for p in params:
                    if owner.setdefault(id(p), name) != name:
                        raise ValueError(
                            f"joint_step=True needs disjoint parameter groups, but groups {owner[id(p)]!r} and "
                            f"{name!r} share a parameter: one group's gradient would overwrite the other's; "
                            "use joint_step=False"
                        )
        if lr is None:
            lrs = {name: estimator.default_lr.get(name, 1e-4) for name in self.groups}
        elif isinstance(lr, dict):
            lrs = lr
        else:
            lrs = {name: lr for name in self.groups}
        bad = {k: v for k, v in lrs.items() if not float(v) > 0}
        if bad:
            raise ValueError(f"learning rates must be positive, got {bad}")
        missing = set(self.groups) - set(lrs)
        if missing:
            raise ValueError(f"lr dict is missing groups {sorted(missing)}; groups are {list(self.groups)}")
        self.optimizers = {
            name: torch.optim.Adam(params, lr=float(lrs[name]), betas=betas)
            for name, (params, _) in self.groups.items()
        }
        #: novelty, after the last :meth:`update`, of (up to 256) states it trained on
        self.trained_scores: torch.Tensor | None = None

    def _snapshot(self) -> tuple[dict, dict]:
        """The estimator's and the optimisers' state, copied: what a rollback restores."""
        return copy.deepcopy(self.estimator.state_dict()), copy.deepcopy(self.state_dict())

    def _restore(self, snapshot: tuple[dict, dict]) -> None:
        self.estimator.load_state_dict(snapshot[0])
        self.load_state_dict(snapshot[1])

    def step(self, obs: torch.Tensor, *, update_normalizer: bool | None = None) -> dict[str, float]:
        """One update on a batch (every parameter group once, in order).

        ``update_normalizer`` overrides the trainer's setting for this call
        (:meth:`update` folds the whole batch in once, then steps without).
        On a non-finite loss or gradient the step is undone and
        :class:`NonFiniteUpdate` raised."""
        snapshot = self._snapshot()
        try:
            return self._step(obs, update_normalizer=update_normalizer)
        except NonFiniteUpdate:
            self._restore(snapshot)
            raise

    def _step(self, obs: torch.Tensor, *, update_normalizer: bool | None = None) -> dict[str, float]:
        """:meth:`step` without its rollback (:meth:`update` rolls back the whole update)."""
        est = self.estimator
        est.check_obs(obs)
        obs = obs.reshape(-1, *est.observation_shape)
        if self.batch_size is not None and obs.shape[0] > self.batch_size:
            idx = torch.randperm(obs.shape[0], device=obs.device, generator=self.generator)[: self.batch_size]
            obs = obs[idx]
        was_training = est.training
        est.train()
        if self.update_normalizer if update_normalizer is None else update_normalizer:
            est.update_normalizer(obs)
        logs: dict[str, float] = {}
        groups = list(self.groups.items())
        dtype = self.compute_dtype

        def loss(terms):  # the loss terms, computed in the trainer's compute dtype, returned in float32
            if dtype is None:
                return est.loss(obs, terms=terms)
            with torch.autocast(obs.device.type, dtype=dtype):
                return est.loss(obs, terms=terms).float()

        with est.drawing_from(self.generator):  # the losses' noise, from the trainer's generator when it has one
            try:
                if self.joint_step:  # one forward pass; every gradient from it, then every step
                    losses = loss(dict.fromkeys(k for _, (_, keys) in groups for k in keys))
                    for i, (name, (params, keys)) in enumerate(groups):
                        self._backward(name, params, keys, losses, logs, retain_graph=i < len(groups) - 1)
                    logs.update({k: float(v.detach()) for k, v in losses.items()})
                    for name, _ in groups:
                        self.optimizers[name].step()
                else:  # each group's terms with the weights the previous group's step left
                    for name, (params, keys) in groups:
                        losses = loss(keys)
                        self._backward(name, params, keys, losses, logs, retain_graph=False)
                        logs.update({k: float(v.detach()) for k, v in losses.items()})
                        self.optimizers[name].step()
            finally:
                est.train(was_training)
        est.on_train_step()
        return logs

    def _backward(self, name: str, params, keys, losses, logs: dict[str, float], *, retain_graph: bool) -> None:
        """Group ``name``'s gradient of the sum of its ``keys`` in ``losses``,
        clipped; its gradient norm goes into ``logs``. A non-finite
        loss or gradient raises :class:`NonFiniteUpdate` before any step."""
        total = sum(losses[k] for k in keys)
        self.optimizers[name].zero_grad(set_to_none=True)
        total.backward(inputs=params, retain_graph=retain_graph)
        # the total norm, clipped to max_grad_norm (inf: measured only)
        gn = nn.utils.clip_grad_norm_(params, self.max_grad_norm if self.max_grad_norm is not None else math.inf)
        if not (torch.isfinite(total) and torch.isfinite(gn)):
            terms = {k: float(v.detach()) for k, v in losses.items()}
            raise NonFiniteUpdate(
                f"non-finite estimator loss or gradient in group {name!r} (losses {terms}, "
                f"gradient norm {float(gn)}): lower the estimator's learning rate or check the inputs"
            )
        if self.max_grad_norm is not None:
            logs[f"grad_norm_{name}"] = float(gn)

    def update(
        self,
        obs: torch.Tensor,
        *,
        fraction: float = 0.25,
        epochs: int = 4,
        minibatches: int = 4,
        batch_size: int | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, float]:
        """Fit the estimator to one collected batch on RND's schedule (Algorithm 1, lines 11-17).

        The whole batch is folded into the input normaliser once (RND
        normalises with every visited state). Then, ``epochs`` times, a fresh
        random ``fraction`` of the batch is drawn and stepped through in
        ``minibatches`` shuffled minibatches (or in minibatches of
        ``batch_size`` when it is given): ``epochs * minibatches`` steps. This
        is CleanRL's ``ppo_rnd_envpool`` schedule, which puts the predictor loss
        (on a random 25 % of each PPO minibatch) into every minibatch of its 4
        PPO epochs x 4 minibatches: 16 steps of 64 on a 1,024-state batch, of
        128 on 2,048. One step of 256 per batch (the schedule before) moved
        RND's novelty of the trained states by 0.02 sd; 16 steps of 64 by 0.2
        sd (``benchmarks/familiarity.py``).

        Returns the losses averaged over the steps, ``steps``,
        ``skipped_updates`` (1 if a non-finite loss or gradient rolled the
        update back, then ``steps`` is 0) and ``familiarity_drop``: how much
        the update lowered the novelty of the states it trained on
        (:func:`familiarity_drop`; up to 256 of them are scored before and
        after; the scores after are kept as :attr:`trained_scores`, for a
        comparison with fresh states).
        """
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"fraction must lie in (0, 1], got {fraction}")
        if epochs <= 0 or minibatches <= 0 or (batch_size is not None and batch_size <= 0):
            raise ValueError(
                f"epochs, minibatches and batch_size must be positive, got {epochs}, {minibatches}, {batch_size}"
            )
        est = self.estimator
        est.check_obs(obs)
        states = obs.reshape(-1, *est.observation_shape)
        n = states.shape[0]
        if n == 0:
            raise ValueError("NoveltyTrainer.update got an empty batch")
        if self.update_normalizer:
            est.update_normalizer(states)
        k = max(1, int(round(n * fraction)))
        generator = self.generator if generator is None else generator
        size = batch_size if batch_size is not None else max(1, -(-k // minibatches))
        subsets = [torch.randperm(n, generator=generator)[:k] for _ in range(epochs)]
        probe = states[subsets[0][:256]]  # states the update trains on
        before = est.score(probe)
        snapshot = self._snapshot()
        totals: dict[str, float] = {}
        steps = 0
        try:
            for sub in subsets:
                for idx in sub.split(size):
                    for key, v in self._step(states[idx], update_normalizer=False).items():
                        totals[key] = totals.get(key, 0.0) + v
                    steps += 1
        except NonFiniteUpdate as err:
            self._restore(snapshot)
            self.skipped_updates += 1
            self.consecutive_failures += 1
            if self.consecutive_failures >= self.max_consecutive_failures:
                raise NonFiniteUpdate(
                    f"{self.consecutive_failures} estimator updates in a row were rolled back (the last: {err}); "
                    f"giving up after max_consecutive_failures={self.max_consecutive_failures}"
                ) from err
            totals, steps = {}, 0
        else:
            self.consecutive_failures = 0
        self.trained_scores = est.score(probe)
        logs = {key: v / steps for key, v in totals.items()}
        logs["steps"] = float(steps)
        logs["skipped_updates"] = float(steps == 0)
        logs["familiarity_drop"] = familiarity_drop(before, self.trained_scores)
        return logs

    def fit(
        self, data: torch.Tensor, *, steps: int, batch_size: int = 64, generator: torch.Generator | None = None
    ) -> list[dict[str, float]]:
        """Train ``steps`` updates on random minibatches of ``data`` ``[N, *obs_shape]``."""
        history = []
        n = data.shape[0]
        for _ in range(steps):
            idx = torch.randint(n, (min(batch_size, n),), generator=generator)
            history.append(self.step(data[idx]))
        return history

    def state_dict(self) -> dict:
        state = {name: opt.state_dict() for name, opt in self.optimizers.items()}
        if self.generator is not None:  # where its draws stand, for a resume that draws the same next
            state[_GENERATOR_STATE] = self.generator.get_state()  # (a BiGAN's E/G group is called "generator")
        return state

    def load_state_dict(self, state: dict) -> None:
        if self.generator is not None and _GENERATOR_STATE in state:
            self.generator.set_state(state[_GENERATOR_STATE])
        for name, opt in self.optimizers.items():
            opt.load_state_dict(state[name])


_UNSET = object()  # NoveltyEstimator.drawing_from: an estimator without a generator of its own before the call
_GENERATOR_STATE = "_generator_state"  # NoveltyTrainer.state_dict's key of its generator's state


def familiarity_drop(before: torch.Tensor, after: torch.Tensor) -> float:
    """How far an update lowered the novelty of the states it trained on: the
    drop of their mean score over a robust spread of the scores before it,
    ``(mean(before) - mean(after)) / s`` with ``s`` the larger of the
    interquartile range / 1.349 (the std of a normal sample) and a tenth of
    the mean absolute score. The floor keeps it bounded (at most ten times the
    relative drop) where the trained states score alike: measured in their
    std alone it reached -4,156 and 3.5e6 on converged policies' batches.
    0 for fewer than two states.

    >>> round(familiarity_drop(torch.tensor([1.0, 2.0, 3.0, 4.0]), torch.tensor([0.5, 1.5, 2.5, 3.5])), 2)  # 0.5 / 1.11
    0.45
    >>> familiarity_drop(torch.full((8,), 2.0), torch.full((8,), 1.0))  # no spread: over 0.1 * 2
    5.0
    """
    if before.numel() < 2:
        return 0.0
    b, a = before.double().flatten(), after.double().flatten()
    q1, q3 = torch.quantile(b, torch.tensor([0.25, 0.75], dtype=b.dtype))
    scale = max(float(q3 - q1) / 1.349, 0.1 * float(b.abs().mean()), 1e-8)
    return float(b.mean() - a.mean()) / scale


_REGISTRY: dict[str, Callable[..., NoveltyEstimator]] = {}


def register_estimator(name: str, factory: Callable[..., NoveltyEstimator]) -> None:
    """Register ``factory(observation_shape, **kwargs)`` under ``name``."""
    _REGISTRY[name] = factory


def estimator_names() -> list[str]:
    return sorted(_REGISTRY)


def is_estimator_name(name: str) -> bool:
    """Whether :func:`make_estimator` builds ``name``: a registered name, or
    registered names joined by ``+`` (an ensemble)."""
    parts = name.split("+")
    return all(p in _REGISTRY for p in parts) and len(set(parts)) == len(parts)


def make_estimator(name: str, observation_shape: Sequence[int], **kwargs) -> NoveltyEstimator:
    """Build a registered estimator by name (``bigan``, ``bigan_lg``, ``bigan_ld``, ...),
    or an ensemble of them, names joined by ``+`` (``bigan+rnd``:
    :class:`~torchrl_adventurer.novelty.EnsembleNovelty`; keywords ``combine``,
    ``members_kwargs``)."""
    if not is_estimator_name(name):
        raise ValueError(
            f"unknown novelty estimator {name!r}; known estimators: {', '.join(estimator_names())}, "
            "or two or more different ones joined by '+' (an ensemble, e.g. bigan+rnd)"
        )
    if "+" in name:
        from .ensemble import make_ensemble

        estimator = make_ensemble(name.split("+"), observation_shape, **kwargs)
    else:
        estimator = _REGISTRY[name](observation_shape, **kwargs)
    estimator._recipe = (name, tuple(observation_shape), dict(kwargs))  # how to rebuild it when unpickled
    return estimator


def _rebuild(
    recipe: tuple, state: dict, home_pid: int, weight_synced: bool = False, channels_last: bool = False
) -> NoveltyEstimator:
    """Unpickle an estimator that :func:`make_estimator` built: build it again
    (in the memory format of the original), load its state."""
    name, shape, kwargs = recipe
    estimator = make_estimator(name, shape, **kwargs)
    if getattr(estimator, "_channels_last", False) and not channels_last:
        estimator.use_contiguous_format()
    estimator.load_state_dict(state)
    estimator._home_pid = home_pid
    estimator._weight_synced = weight_synced
    if os.getpid() != home_pid:
        estimator._unpickled_in = os.getpid()
    return estimator
