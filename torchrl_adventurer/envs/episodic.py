"""Episodic novelty: E3B's elliptical bonus (Henaff et al. 2022, arXiv 2210.05805)
and its combination with a global novelty score (Henaff et al. 2023, arXiv 2306.03236).

Global bonuses (RND, the BiGAN) score a state against everything seen so far
and fade on tasks that draw a new layout every episode; an episodic bonus
scores it against the states of the running episode only. E3B's bonus is
the elliptical potential of an embedding ``phi``::

    b_t = phi(s_t)^T C_{t-1}^{-1} phi(s_t),    C_t = lambda I + sum_{k <= t} phi(s_k) phi(s_k)^T

with ``C^{-1}`` kept by Sherman-Morrison rank-one updates and reset at every
episode start. Henaff et al. 2023 find the product of a global and an
episodic bonus the most robust over fixed and procedural tasks.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Composite, Unbounded
from torchrl.envs.transforms import Transform

from .. import keys as K
from ..novelty.base import NoveltyEstimator
from ..stats import fold_moments
from .intrinsic import check_observation_keys

__all__ = ["CombinedNovelty", "EpisodicNovelty", "combine_novelty", "elliptical_bonus", "elliptical_update"]


def elliptical_update(cov_inv: torch.Tensor, phi: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """One step of E3B's bonus for a batch of episodes, in place.

    Returns ``b = phi^T C^{-1} phi`` (shape ``[N]``) and folds ``phi`` into
    ``C`` by Sherman-Morrison: ``C^{-1} <- C^{-1} - u u^T / (1 + b)`` with
    ``u = C^{-1} phi``.

    Args:
        cov_inv: ``[N, d, d]``, the inverse of each episode's ``C``, updated in place.
        phi: ``[N, d]`` embeddings.
        mask: optional ``[N]`` bool: only these episodes fold ``phi`` in (the
            bonus is returned for all).
    """
    u = torch.bmm(cov_inv, phi.unsqueeze(-1)).squeeze(-1)
    b = (phi * u).sum(-1)
    scale = 1.0 / (1.0 + b)
    if mask is not None:
        scale = scale * mask.to(scale.dtype)
    cov_inv.baddbmm_((u * -scale[:, None]).unsqueeze(-1), u.unsqueeze(-2))  # one pass over the [N, d, d] matrices
    return b


def elliptical_bonus(phi: torch.Tensor, ridge: float) -> torch.Tensor:
    """The bonus of each state of one episode ``phi: [T, d]``, from the matrix
    itself (a reference for :func:`elliptical_update`): ``b_t = phi_t^T
    (lambda I + sum_{k < t} phi_k phi_k^T)^{-1} phi_t``.

    >>> phi = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    >>> elliptical_bonus(phi, ridge=1.0)
    tensor([1.0000, 0.5000, 1.0000])
    """
    d = phi.shape[-1]
    out = []
    cov = ridge * torch.eye(d, dtype=phi.dtype, device=phi.device)
    for p in phi:
        out.append(p @ torch.linalg.solve(cov, p))
        cov = cov + torch.outer(p, p)
    return torch.stack(out)


def _nested(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


class EpisodicNovelty(Transform):
    """E3B's elliptical episodic bonus (Henaff et al. 2022) of the next observation.

    ``b_t = phi(s_t)^T C_{t-1}^{-1} phi(s_t)``, ``C`` the ridge ``lambda I`` plus
    the outer products of the embeddings of the running episode's earlier
    states, the reset state included; one ``C^{-1}`` per env, reset at every
    episode start (a state restored by
    :class:`~torchrl_adventurer.envs.ResetToNovelState` starts an episode too).

    Two modes, with the same numbers:

    * in an env (``_reset`` / ``_step``): writes ``out_key`` at every step, one
      embedding call per step for all envs of a batched env;
    * on collected batches (``forward``, ``[*envs, T]`` with ``("next",
      "done")``): the embeddings of the whole batch in one call, then a loop
      over time. Episodes run on from one batch to the next: the matrices and
      whether each env's next step starts an episode are kept between calls,
      so successive batches of one collector get what the env mode would
      give with the estimator's weights of the time. A batch of other envs
      (another count) is refused; :meth:`reset_episodes` forgets them.

    The embedding's weights change between batches (they train with the
    estimator); ``C`` keeps the embeddings as computed when their states were
    visited, as in E3B.

    Args:
        embedding: ``phi``, a callable ``[N, *obs_shape] -> [N, d]``; a
            :class:`~torchrl_adventurer.novelty.NoveltyEstimator` stands for its
            :meth:`~torchrl_adventurer.novelty.NoveltyEstimator.embed` (the
            BiGAN's encoder E(s), RND's predictor features).
        in_keys: the observation key, one entry. Default: ``["observation"]``.
        out_keys: the bonus key, one entry. Default: ``["episodic_novelty"]``.

    Keyword Args:
        ridge: lambda of ``C``'s ridge. Default: 0.1 (E3B).
        last_frames: embed only the newest ``last_frames`` channels of a frame
            stack (as :class:`~torchrl_adventurer.envs.NoveltyTransform`). Default: None.
        max_dim: embeddings wider than this are projected to ``max_dim`` by a
            fixed random Gaussian matrix (scaled by ``1 / sqrt(max_dim)``, which
            keeps inner products in expectation, Johnson-Lindenstrauss): each
            step costs ``O(d^2)`` per env, and RND's 512-d predictor output made
            the bonus cost a quarter of a MiniGrid batch. None: never. Default: 64.
        seed: the projection's seed. Default: 0.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = EpisodicNovelty(lambda obs: obs, ridge=1.0)
        >>> obs = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]])  # one env, 3 steps
        >>> batch = TensorDict({"observation": torch.zeros(1, 3, 2), "next": {"observation": obs,
        ...     "done": torch.zeros(1, 3, 1, dtype=torch.bool)}}, [1, 3])
        >>> t(batch)["next", "episodic_novelty"].squeeze(-1)
        tensor([[1.0000, 0.5000, 0.3333]])
    """

    def __init__(
        self,
        embedding: Callable[[torch.Tensor], torch.Tensor],
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        *,
        ridge: float = 0.1,
        last_frames: int | None = None,
        max_dim: int | None = 64,
        seed: int = 0,
    ):
        in_keys = [K.OBSERVATION] if in_keys is None else list(in_keys)
        out_keys = [K.EPISODIC_NOVELTY] if out_keys is None else list(out_keys)
        if len(in_keys) != 1 or len(out_keys) != 1:
            raise ValueError(f"EpisodicNovelty takes one in_key and one out_key, got {in_keys} and {out_keys}")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        if not callable(embedding):
            raise TypeError(
                f"EpisodicNovelty needs a callable embedding (or a NoveltyEstimator), got {type(embedding).__name__}"
            )
        if not ridge > 0:
            raise ValueError(f"ridge must be positive, got {ridge}")
        if last_frames is not None and last_frames <= 0:
            raise ValueError(f"last_frames must be positive, got {last_frames}")
        if isinstance(embedding, NoveltyEstimator):
            self.estimator = embedding  # a sub-module: state_dict and weight sync carry it
            self._embed = embedding.embed
        else:
            self.estimator = None
            self._embed = embedding
        if max_dim is not None and max_dim <= 0:
            raise ValueError(f"max_dim must be positive or None, got {max_dim}")
        self.ridge = float(ridge)
        self.last_frames = last_frames
        self.max_dim, self.seed = max_dim, int(seed)
        self._projection: torch.Tensor | None = None
        self._cov_inv: torch.Tensor | None = None  # [n_envs, d, d]
        self._starts: torch.Tensor | None = None  # [n_envs]: the env's next step starts an episode (batch mode)

    # ------------------------------------------------------------ helpers
    def embed(self, obs: torch.Tensor, batch_shape: torch.Size) -> torch.Tensor:
        """``phi`` of ``obs`` (batch dims ``batch_shape``), flattened to ``[N, d]``."""
        if self.last_frames is not None:
            obs = obs[..., -self.last_frames :, :, :]
        n = batch_shape.numel()
        if self.estimator is not None and (reason := self.estimator.stale_copy_reason()) is not None:
            raise RuntimeError(
                f"EpisodicNovelty is embedding with a private copy of the estimator ({reason}), which would go "
                "stale as the trainer updates the original: run it in the process that trains the estimator "
                "(on the batched env, or on collected batches with transform(batch))"
            )
        with torch.no_grad():
            phi = self._embed(obs.reshape(n, *obs.shape[len(batch_shape) :]))
        if phi.ndim != 2 or phi.shape[0] != n:
            raise ValueError(
                f"EpisodicNovelty: the embedding must map [N, *obs] to [N, d], got shape {tuple(phi.shape)} for N={n}"
            )
        phi = phi.float()
        if self.max_dim is not None and phi.shape[1] > self.max_dim:
            proj = self._projection
            if proj is None or proj.shape[0] != phi.shape[1] or proj.device != phi.device:
                g = torch.Generator().manual_seed(self.seed)  # drawn on the CPU: the same matrix on every device
                proj = torch.randn(phi.shape[1], self.max_dim, generator=g) / self.max_dim**0.5
                self._projection = proj = proj.to(phi.device)
            phi = phi @ proj
        return phi

    def _fresh(self, n: int, d: int, device: torch.device | None = None) -> torch.Tensor:
        return torch.eye(d, device=device).div_(self.ridge).expand(n, d, d).clone()

    def _state(self, n: int, d: int, device: torch.device | None = None) -> torch.Tensor:
        # on the embedding's device: the estimator's (the learner's GPU, with device=cuda)
        if self._cov_inv is None:
            self._cov_inv = self._fresh(n, d, device)
            self._starts = torch.ones(n, dtype=torch.bool, device=device)
        elif self._cov_inv.shape != (n, d, d):
            raise ValueError(
                f"EpisodicNovelty holds the episodes of {self._cov_inv.shape[0]} envs with {self._cov_inv.shape[-1]}-d "
                f"embeddings and got {n} envs with {d}-d ones: use one transform per batched env or collector, or call "
                "reset_episodes() to start over"
            )
        return self._cov_inv

    def reset_episodes(self) -> None:
        """Forget every env's running episode (the next states start new ones)."""
        self._cov_inv, self._starts = None, None

    # -------------------------------------------------------------- env mode
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        shape = tensordict_reset.batch_size
        phi = self.embed(tensordict_reset.get(self.in_keys[0]), shape)
        n, d = phi.shape
        cov_inv = self._state(n, d, phi.device)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = torch.ones(n, dtype=torch.bool) if mask is None else mask.reshape(n, -1).any(-1)
        mask = mask.to(phi.device)
        cov_inv[mask] = self._fresh(int(mask.sum()), d, phi.device)
        b = elliptical_update(cov_inv, phi, mask) * mask
        tensordict_reset.set(self.out_keys[0], b.reshape(*shape, 1))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        shape = next_tensordict.batch_size
        phi = self.embed(next_tensordict.get(self.in_keys[0]), shape)
        b = elliptical_update(self._state(*phi.shape, phi.device), phi)
        next_tensordict.set(self.out_keys[0], b.reshape(*shape, 1))
        return next_tensordict

    # ------------------------------------------------------------ batch mode
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The bonus of ``("next", in_key)`` over a collected ``[*envs, T]`` batch,
        episodes carried on from the previous call (see the class docstring)."""
        if tensordict.ndim < 1:
            raise ValueError(
                "EpisodicNovelty.forward takes a [*envs, T] batch of trajectories, got a tensordict without batch dims"
            )
        key = _nested(self.in_keys[0])
        if ("next", *key) not in tensordict.keys(True) or ("next", "done") not in tensordict.keys(True):
            raise KeyError(
                f"EpisodicNovelty.forward needs ('next', {self.in_keys[0]!r}) and ('next', 'done') in the batch"
            )
        td = tensordict if tensordict.ndim >= 2 else tensordict.unsqueeze(0)
        *envs, steps = td.batch_size
        n = torch.Size(envs).numel()
        flat = td.reshape(n, steps)
        phi_next = self.embed(flat.get(("next", *key)), flat.batch_size).view(n, steps, -1)
        d, device = phi_next.shape[-1], phi_next.device
        cov_inv = self._state(n, d, device)
        done = flat.get(("next", "done")).reshape(n, steps).to(device)
        # s_t starts an episode where the previous step ended one (or the previous call's last step did)
        starts = torch.cat([self._starts.view(n, 1), done[:, :-1]], 1)
        where = starts.nonzero()
        phi_root = torch.zeros(n, steps, d, device=device)
        if where.numel():  # the reset states' embeddings, in one call
            root = flat.get(key)[where[:, 0], where[:, 1]]
            phi_root[where[:, 0], where[:, 1]] = self.embed(root, torch.Size([where.shape[0]]))
        out = torch.empty(n, steps, device=device)
        for t in range(steps):
            if starts[:, t].any():  # a fresh C with phi(s_t) folded in
                idx = starts[:, t].nonzero().squeeze(-1)
                fresh = self._fresh(idx.numel(), d, device)
                elliptical_update(fresh, phi_root[idx, t])
                cov_inv[idx] = fresh
            out[:, t] = elliptical_update(cov_inv, phi_next[:, t])
        self._starts = done[:, -1].clone()
        tensordict.set(("next", *_nested(self.out_keys[0])), out.reshape(*tensordict.batch_size, 1))
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        check_observation_keys("EpisodicNovelty", observation_spec, self.in_keys[0], self.out_keys[0])
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*observation_spec.shape, 1), dtype=torch.float32, device=observation_spec.device
        )
        return observation_spec

    def extra_repr(self) -> str:
        return f"in_keys={self.in_keys}, out_keys={self.out_keys}, ridge={self.ridge}, max_dim={self.max_dim}"


def combine_novelty(
    global_novelty: torch.Tensor,
    episodic: torch.Tensor,
    mode: Literal["product", "sum"],
    scales: tuple[float, float] = (1.0, 1.0),
) -> torch.Tensor:
    """Global x episodic (Henaff et al. 2023's best combination) or their sum,
    each term divided by its scale first.

    >>> combine_novelty(torch.tensor([2.0]), torch.tensor([0.5]), "product")
    tensor([1.])
    >>> combine_novelty(torch.tensor([2.0]), torch.tensor([0.5]), "sum", scales=(2.0, 0.25))
    tensor([3.])
    """
    g, e = global_novelty / scales[0], episodic / scales[1]
    if mode == "product":
        return g * e
    if mode == "sum":
        return g + e
    raise ValueError(f"mode must be 'product' or 'sum', got {mode!r}")


class CombinedNovelty(Transform):
    """The intrinsic signal of a global and an episodic bonus, on collected batches or in an env.

    ``product``: ``B(s) * b(s)`` (Henaff et al. 2023): the normalisers after it
    (Eq. 5's, RND's) are invariant to a constant scale, so no scale is kept.
    ``sum``: ``B(s) / mean(B) + b(s) / mean(b)``, each term over its running
    mean (buffers, all-time, updated by ``forward`` on collected batches; in an
    env, ``_step`` uses the current means and never updates them), so that
    neither term's units decide the mix.
    The product needs non-negative scores: every registered estimator's, and
    an ensemble's with ``standardize="scale"``; an ensemble's z-scores take ``sum``.

    Args:
        in_keys: ``[global_key, episodic_key]``. Default: ``["novelty", "episodic_novelty"]``.
        out_keys: ``[combined_key]``. Default: ``["combined_novelty"]``.

    Keyword Args:
        mode: ``"product"`` (default) or ``"sum"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> batch = TensorDict({"next": {"novelty": torch.tensor([[2.0], [4.0]]),
        ...                              "episodic_novelty": torch.tensor([[1.0], [0.5]])}}, [2])
        >>> CombinedNovelty()(batch)["next", "combined_novelty"].squeeze(-1)
        tensor([2., 2.])
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        *,
        mode: Literal["product", "sum"] = "product",
    ):
        in_keys = [K.NOVELTY, K.EPISODIC_NOVELTY] if in_keys is None else list(in_keys)
        out_keys = [K.COMBINED_NOVELTY] if out_keys is None else list(out_keys)
        if len(in_keys) != 2 or len(out_keys) != 1:
            raise ValueError(
                f"CombinedNovelty takes in_keys=[global, episodic] and one out_key, got {in_keys}, {out_keys}"
            )
        if mode not in ("product", "sum"):
            raise ValueError(f"mode must be 'product' or 'sum', got {mode!r}")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.mode = mode
        self.register_buffer("means", torch.zeros(2, dtype=torch.float64))
        self.register_buffer("variances", torch.zeros(2, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    def _scales(self) -> tuple[float, float]:
        return tuple(float(m.clamp_min(1e-8)) for m in self.means) if self.mode == "sum" else (1.0, 1.0)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # in an env: the current running means (sum), never updated, as the normalisers do in an env
        missing = [k for k in self.in_keys if k not in next_tensordict.keys(True)]
        if missing:
            raise KeyError(
                f"CombinedNovelty found no {missing} in the env step: put it after the transforms that write them"
            )
        g, e = (next_tensordict.get(k) for k in self.in_keys)
        next_tensordict.set(self.out_keys[0], combine_novelty(g, e, self.mode, self._scales()).to(torch.float32))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if all(k in tensordict_reset.keys(True) for k in self.in_keys):
            g, e = (tensordict_reset.get(k) for k in self.in_keys)
            tensordict_reset.set(self.out_keys[0], combine_novelty(g, e, self.mode, self._scales()).to(torch.float32))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        keys = list(observation_spec.keys(True, True))
        missing = [k for k in self.in_keys if k not in keys]
        if missing:
            raise KeyError(f"CombinedNovelty: the env has no {missing}; put it after the transforms that write them")
        check_observation_keys("CombinedNovelty", observation_spec, self.in_keys[0], self.out_keys[0])
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*observation_spec.shape, 1), dtype=torch.float32, device=observation_spec.device
        )
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        src = tensordict.get("next") if "next" in tensordict.keys() else tensordict
        missing = [k for k in self.in_keys if k not in src.keys(True)]
        if missing:
            raise KeyError(f"CombinedNovelty: {missing} missing from the batch (looked under 'next' when present)")
        g, e = (src.get(k) for k in self.in_keys)
        if self.mode == "product" and bool((g < 0).any()):
            raise ValueError(
                f"CombinedNovelty(mode='product') got negative global novelty ({self.in_keys[0]!r}, "
                f"min {float(g.min()):.3g}): "
                "the product needs non-negative scores; an ensemble's z-scores take mode='sum' "
                "(or build it with standardize='scale')"
            )
        scales = (1.0, 1.0)
        if self.mode == "sum":
            for i, v in enumerate((g, e)):  # both terms share one count: each folds from its value before the batch
                v = v.detach().double().reshape(-1)
                fold_moments(
                    self.means[i], self.variances[i], self.count.clone(), v.mean(), v.var(unbiased=False), v.numel()
                )
            self.count += g.numel()
            scales = self._scales()
        src.set(self.out_keys[0], combine_novelty(g, e, self.mode, scales).to(torch.float32))
        return tensordict

    def extra_repr(self) -> str:
        return f"in_keys={self.in_keys}, out_keys={self.out_keys}, mode={self.mode!r}"
