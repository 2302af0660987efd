"""GAN discriminator novelty (GAEX, Hong et al. 2019, generative adversarial exploration)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

from .base import NoveltyEstimator, register_estimator
from .networks import ConvDecoder, conv_out_dim, conv_trunk, lrelu, mlp

__all__ = ["GAEXNovelty"]


class GAEXNovelty(NoveltyEstimator):
    """A GAN on visited states whose discriminator scores novelty.

    As in GAEX (Hong et al. 2019), D is trained to call visited states real and
    G's samples fake (the non-saturating GAN loss, ``loss_discriminator`` and
    ``loss_generator``), and a state D finds unlikely to be real is novel::

        B(s) = -log D(s) = softplus(-logit_D(s))

    **Reference fakes** (``loss_reference``; in the paper G's samples are the
    only fakes): D also calls fake visited states perturbed by Gaussian noise,
    ``s + u * std(batch) * eps``, with a log-uniform scale ``u`` per state in
    ``reference_noise``. Without them G collapses to a blob, D learns "far from
    the blob = real" and scores far-off states *less* novel than visited ones;
    with fakes spread around the data, D's optimum ``p / (p + p_G + p_ref)``
    falls off the data wherever the reference has mass. They cost one more D
    pass per D step; scoring is unchanged.

    Unlike the other estimators, the input is **not** normalised by default: on
    per-pixel normalised frames (clipped to +-5) D extrapolates on pixels the
    visited states never change, and scored other frames *less* novel than
    familiar ones. The ablations behind both choices: the design page,
    "GAEXNovelty".

    Spectral norm on every D layer keeps the logits bounded, so the score does
    not blow up once D wins.

    Args:
        observation_shape: ``(D,)`` or ``(C, H, W)``.

    Keyword Args:
        latent_dim: size of G's noise. Default: 64.
        hidden: MLP width and D head width. Default: 256.
        channels: conv widths. Default: (32, 64, 64).
        reference_noise: ``(low, high)`` range of the reference noise scale, in
            units of the batch's std; ``None``: G's samples are the only fakes.
            Default: (1.0, 4.0).
        normalize_obs: per-element input normalisation. Default: False (see above).

    Examples:
        >>> est = GAEXNovelty((31,))
        >>> bool((est.score(torch.randn(4, 31)) > 0).all())
        True
        >>> sorted(est.loss(torch.randn(8, 31)).keys())
        ['loss_discriminator', 'loss_generator', 'loss_reference']
    """

    loss_keys = ("loss_discriminator", "loss_reference", "loss_generator")
    default_lr = {"discriminator": 2e-4, "generator": 2e-4}

    def __init__(
        self,
        observation_shape: Sequence[int],
        *,
        latent_dim: int = 64,
        hidden: int = 256,
        channels: Sequence[int] = (32, 64, 64),
        reference_noise: tuple[float, float] | None = (1.0, 4.0),
        normalize_obs: bool = False,
    ):
        super().__init__(observation_shape, normalize_obs=normalize_obs)
        if reference_noise is not None:
            low, high = (float(v) for v in reference_noise)
            if not 0.0 < low <= high < math.inf:
                raise ValueError(f"reference_noise must be (low, high) with 0 < low <= high, got {reference_noise!r}")
            reference_noise = (low, high)
        else:
            self.loss_keys = ("loss_discriminator", "loss_generator")
        self.reference_noise = reference_noise
        self.latent_dim = int(latent_dim)
        shape = self.observation_shape
        if self.is_image:
            feat = conv_out_dim(shape, channels)
            self.discriminator = nn.Sequential(
                conv_trunk(shape[0], channels, hw=shape[1:], wrap=spectral_norm, act=lrelu),
                spectral_norm(nn.Linear(feat, hidden)),
                lrelu(),
                spectral_norm(nn.Linear(hidden, 1)),
            )
            self.generator = ConvDecoder(latent_dim, shape, channels)
        else:
            (dim,) = shape
            self.discriminator = mlp([dim, hidden, hidden, 1], wrap=spectral_norm, act=lrelu)
            self.generator = mlp([latent_dim, hidden, hidden, dim])
        self.use_channels_last()

    def _logit(self, x: torch.Tensor) -> torch.Tensor:
        return self.discriminator(x).squeeze(-1)

    def _score(self, x: torch.Tensor) -> torch.Tensor:
        return F.softplus(-self._logit(x))

    def reference_states(self, x: torch.Tensor) -> torch.Tensor:
        """``x + u * std(x) * eps``: one log-uniform ``u`` in ``reference_noise``
        per state, ``std`` a scalar over the whole batch, ``eps ~ N(0, I)``."""
        low, high = self.reference_noise
        u = torch.empty(x.shape[0], *([1] * (x.ndim - 1)), device=x.device)
        u.uniform_(math.log(low), math.log(high), generator=self._rng).exp_()
        return x + u * x.std(unbiased=False) * self.randn_like(x)

    def _loss(self, x: torch.Tensor, terms: set[str]) -> TensorDict:
        out = {}
        if "loss_reference" in terms:
            out["loss_reference"] = F.softplus(self._logit(self.reference_states(x))).mean()
        if terms & {"loss_discriminator", "loss_generator"}:
            fake = self.generator(torch.randn(x.shape[0], self.latent_dim, device=x.device, generator=self._rng))
            d_fake = self._logit(fake)
            if "loss_discriminator" in terms:
                out["loss_discriminator"] = F.softplus(-self._logit(x)).mean() + F.softplus(d_fake).mean()
            if "loss_generator" in terms:
                out["loss_generator"] = F.softplus(-d_fake).mean()
        return TensorDict(out, batch_size=[])

    def param_groups(self):
        d_terms = tuple(k for k in self.loss_keys if k != "loss_generator")
        return {
            "discriminator": (list(self.discriminator.parameters()), d_terms),
            "generator": (list(self.generator.parameters()), ("loss_generator",)),
        }


register_estimator("gaex", GAEXNovelty)
