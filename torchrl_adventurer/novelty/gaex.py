"""GAN discriminator novelty (GAEX, Hong et al. 2019, generative adversarial exploration)."""

from __future__ import annotations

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

    D is trained to call visited states real and G's samples fake (the
    non-saturating GAN loss); a state D finds unlikely to be real is novel::

        B(s) = -log D(s) = softplus(-logit_D(s))

    Spectral norm on every D layer keeps the logits bounded, so the score does
    not blow up once D wins. Unlike the other estimators, the input is **not**
    normalised by default: on per-pixel normalised frames (clipped to +-5) D
    extrapolated on pixels the visited states never change and scored
    mirrored Montezuma frames and another game *less* novel than held-out
    Montezuma frames (AUROC 0.0 after 200 updates); on [0, 1] frames it
    reached 0.97 / 1.0 after 200 / 300 updates (``tests/test_baselines.py``).

    Args:
        observation_shape: ``(D,)`` or ``(C, H, W)``.

    Keyword Args:
        latent_dim: size of G's noise. Default: 64.
        hidden: MLP width and D head width. Default: 256.
        channels: conv widths. Default: (32, 64, 64).
        normalize_obs: per-element input normalisation. Default: False (see above).

    Examples:
        >>> est = GAEXNovelty((31,))
        >>> bool((est.score(torch.randn(4, 31)) > 0).all())
        True
    """

    loss_keys = ("loss_discriminator", "loss_generator")
    default_lr = {"discriminator": 2e-4, "generator": 2e-4}

    def __init__(
        self,
        observation_shape: Sequence[int],
        *,
        latent_dim: int = 64,
        hidden: int = 256,
        channels: Sequence[int] = (32, 64, 64),
        normalize_obs: bool = False,
    ):
        super().__init__(observation_shape, normalize_obs=normalize_obs)
        self.latent_dim = int(latent_dim)
        shape = self.observation_shape
        if self.is_image:
            feat = conv_out_dim(shape, channels)
            self.discriminator = nn.Sequential(conv_trunk(shape[0], channels, hw=shape[1:], wrap=spectral_norm, act=lrelu), spectral_norm(nn.Linear(feat, hidden)), lrelu(), spectral_norm(nn.Linear(hidden, 1)))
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

    def _loss(self, x: torch.Tensor, terms: set[str]) -> TensorDict:
        fake = self.generator(torch.randn(x.shape[0], self.latent_dim, device=x.device))
        d_fake = self._logit(fake)
        out = {}
        if "loss_discriminator" in terms:
            d_real = self._logit(x)
            out["loss_discriminator"] = F.softplus(-d_real).mean() + F.softplus(d_fake).mean()
        if "loss_generator" in terms:
            out["loss_generator"] = F.softplus(-d_fake).mean()
        return TensorDict(out, batch_size=[])

    def param_groups(self):
        return {
            "discriminator": (list(self.discriminator.parameters()), ("loss_discriminator",)),
            "generator": (list(self.generator.parameters()), ("loss_generator",)),
        }


register_estimator("gaex", GAEXNovelty)
