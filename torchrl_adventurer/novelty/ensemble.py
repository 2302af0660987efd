"""Bonus ensembles: several novelty estimators trained on the same states, one standardised score.

Liu & Liu close on combining "various exploration techniques coherently, much
like in ensemble learning": ``make_estimator("bigan+rnd", shape)`` builds one
:class:`EnsembleNovelty` that plugs in wherever an estimator does.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal

import torch
from tensordict import TensorDict

from ..stats import fold_moments
from .base import NoveltyEstimator

__all__ = ["EnsembleNovelty"]


class EnsembleNovelty(NoveltyEstimator):
    """Members' scores standardised by their running statistics, then combined.

    ``score(s) = combine_m (B_m(s) - mu_m) / sigma_m`` (``standardize="zscore"``)
    or ``combine_m B_m(s) / sigma_m`` (``standardize="scale"``), with
    ``combine`` the mean or the max over members ``m``, and ``mu_m``,
    ``sigma_m`` the running mean and std of member ``m``'s scores on the
    states fed to :meth:`update_normalizer` (every collected batch the trainer
    fits, and the warm-up's random states): without them the member whose
    scores have the largest units would decide alone. Before any update the
    raw scores combine.

    With ``combine="mean"`` the two rank states alike; they differ in sign. A z-score
    is negative below a member's running mean, and while novelty falls (as it
    does while the members learn) most states score below it: under RND's
    normaliser, which divides without centring, most steps then get a negative
    intrinsic reward, a cost per step. ``scale`` keeps every member's
    non-negative score non-negative, the sign of a single estimator's, so
    E3B's product (``episodic=product``) takes it.

    Each member keeps its own input normaliser, loss terms and optimisers: the
    loss terms are the members' prefixed with their names
    (``loss_rnd_prediction``), the parameter groups too (``rnd.predictor``),
    so :class:`~torchrl_adventurer.novelty.NoveltyTrainer` steps every member
    on the same minibatch. :meth:`embed` concatenates the members' embeddings.

    Args:
        members: ``{name: estimator}``, at least two, of one observation shape.

    Keyword Args:
        combine: ``"mean"`` (default) or ``"max"``.
        standardize: ``"zscore"`` (default: what the grids' ``ensemble`` arm
            ran) or ``"scale"`` (no centring; non-negative).

    Examples:
        >>> from torchrl_adventurer.novelty import NoveltyTrainer, make_estimator
        >>> est = make_estimator("bigan+rnd", (8,))
        >>> sorted(NoveltyTrainer(est).step(torch.randn(16, 8)))[:2]
        ['grad_norm_bigan.discriminator', 'grad_norm_bigan.generator']
        >>> est.score(torch.randn(3, 8)).shape
        torch.Size([3])
    """

    def __init__(
        self,
        members: Mapping[str, NoveltyEstimator],
        *,
        combine: Literal["mean", "max"] = "mean",
        standardize: Literal["zscore", "scale"] = "zscore",
    ):
        members = dict(members)
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least two members, got {list(members)}")
        shapes = {name: m.observation_shape for name, m in members.items()}
        if len(set(shapes.values())) != 1:
            raise ValueError(f"ensemble members must share one observation shape, got {shapes}")
        bad = [
            name for name, m in members.items() if not isinstance(m, NoveltyEstimator) or isinstance(m, EnsembleNovelty)
        ]
        if bad:
            raise TypeError(f"ensemble members must be non-ensemble NoveltyEstimators: {bad}")
        if combine not in ("mean", "max"):
            raise ValueError(f"combine must be 'mean' or 'max', got {combine!r}")
        if standardize not in ("zscore", "scale"):
            raise ValueError(f"standardize must be 'zscore' or 'scale', got {standardize!r}")
        super().__init__(next(iter(shapes.values())), normalize_obs=False)
        self.members = torch.nn.ModuleDict(members)
        self.combine = combine
        self.standardize = standardize
        n = len(members)
        self.register_buffer("score_mean", torch.zeros(n, dtype=torch.float64))
        self.register_buffer("score_var", torch.ones(n, dtype=torch.float64))
        self.register_buffer("score_count", torch.zeros(n, dtype=torch.float64))
        self.loss_keys = tuple(f"loss_{name}_{k[len('loss_') :]}" for name, m in members.items() for k in m.loss_keys)
        self.default_lr = {f"{name}.{g}": lr for name, m in members.items() for g, lr in m.default_lr.items()}
        self._channels_last = any(getattr(m, "_channels_last", False) for m in members.values())

    @property
    def normalizes_inputs(self) -> bool:
        return True  # the members' normalisers, and the score statistics

    def _member_input(self, member: NoveltyEstimator, x: torch.Tensor) -> torch.Tensor:
        return member.obs_norm(x) if member.obs_norm is not None else x

    def raw_scores(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, members]``: each member's score of preprocessed ``x`` (its own input normaliser applied)."""
        cols = []
        for m in self.members.values():
            with m.scoring():
                cols.append(m._score(self._member_input(m, x)))
        return torch.stack(cols, -1)

    @torch.no_grad()
    def update_normalizer(self, obs: torch.Tensor) -> None:
        """Fold ``obs`` into every member's input normaliser, then the members'
        scores of it into the score statistics."""
        x = self.preprocess(obs, normalize=False)
        for m in self.members.values():
            if m.obs_norm is not None:
                m.obs_norm.update(x)
        s = self.raw_scores(x).double()
        for i in range(s.shape[1]):
            fold_moments(
                self.score_mean[i],
                self.score_var[i],
                self.score_count[i],
                s[:, i].mean(),
                s[:, i].var(unbiased=False),
                s.shape[0],
            )

    def standardized(self, x: torch.Tensor) -> torch.Tensor:
        """``[N, members]``: each member's score less its running mean (``zscore`` only), over its running std."""
        s = self.raw_scores(x)
        seen = self.score_count > 0
        std = torch.where(seen, self.score_var.sqrt().clamp_min(1e-8), 1.0).to(s.dtype)
        if self.standardize == "scale":
            return s / std
        mean = torch.where(seen, self.score_mean, 0.0).to(s.dtype)
        return (s - mean) / std

    def _score(self, x: torch.Tensor) -> torch.Tensor:
        z = self.standardized(x)
        return z.mean(-1) if self.combine == "mean" else z.amax(-1)

    def _embed(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([m._embed(self._member_input(m, x)) for m in self.members.values()], -1)

    def _loss(self, x: torch.Tensor, terms: set[str]) -> TensorDict:
        out = {}
        for name, m in self.members.items():
            prefix = f"loss_{name}_"
            wanted = {f"loss_{k[len(prefix) :]}" for k in terms if k.startswith(prefix)}
            if wanted:
                for k, v in m._loss(self._member_input(m, x), wanted).items():
                    out[f"{prefix}{k[len('loss_') :]}"] = v
        return TensorDict(out, batch_size=[])

    def param_groups(self):
        groups = {}
        for name, m in self.members.items():
            for g, (params, keys) in m.param_groups().items():
                groups[f"{name}.{g}"] = (params, tuple(f"loss_{name}_{k[len('loss_') :]}" for k in keys))
        return groups

    def on_train_step(self) -> None:
        for m in self.members.values():
            m.on_train_step()

    @torch.no_grad()
    def diagnostics(self, obs: torch.Tensor) -> dict[str, float]:
        logs = {}
        for name, m in self.members.items():
            logs.update({f"{name}_{k}": v for k, v in m.diagnostics(obs).items()})
        return logs

    def extra_repr(self) -> str:
        return f"observation_shape={self.observation_shape}, combine={self.combine!r}, standardize={self.standardize!r}"


def make_ensemble(
    names: Sequence[str],
    observation_shape: Sequence[int],
    *,
    combine: Literal["mean", "max"] = "mean",
    standardize: Literal["zscore", "scale"] = "zscore",
    members_kwargs: Mapping[str, dict] | None = None,
    **shared,
) -> EnsembleNovelty:
    """``names`` built by :func:`~torchrl_adventurer.novelty.make_estimator`, each with
    ``members_kwargs[name]``; ``shared`` keywords go to the members that take them
    (``alpha`` to the BiGAN)."""
    from .base import make_estimator

    members_kwargs = dict(members_kwargs or {})
    unknown = set(members_kwargs) - set(names)
    if unknown:
        raise ValueError(f"members_kwargs names {sorted(unknown)}, which are not members of {'+'.join(names)}")
    if len(set(names)) != len(names):
        raise ValueError(f"an ensemble's members must differ, got {'+'.join(names)}")
    members = {}
    for name in names:
        kwargs = dict(members_kwargs.get(name, {}))
        if "alpha" in shared and name.startswith("bigan"):
            kwargs.setdefault("alpha", shared["alpha"])
        members[name] = make_estimator(name, observation_shape, **kwargs)
    extra = set(shared) - {"alpha"}
    if extra:
        raise ValueError(
            f"unknown ensemble keywords {sorted(extra)}: give member settings as members_kwargs={{name: {{...}}}}"
        )
    return EnsembleNovelty(members, combine=combine, standardize=standardize)
