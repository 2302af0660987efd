"""VAE reconstruction-error novelty (the paper's VAE baseline)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict
from torch import nn

from .base import NoveltyEstimator, register_estimator
from .networks import ConvDecoder, conv_out_dim, conv_trunk, mlp

__all__ = ["VAENovelty"]


class VAENovelty(NoveltyEstimator):
    """A VAE trained on visited states; novelty is the error of the mean decoding.

    Training minimises the negative ELBO with a unit-variance Gaussian decoder,
    divided by the number of input elements::

        loss_reconstruction = 0.5 * mean_i (s_i - Dec(z)_i)^2,   z ~ q(z | s)
        loss_kl             = kl_weight * KL(q(z | s) || N(0, I)) / n_elements

    Novelty is **not** the ELBO but the squared error of decoding the posterior
    mean, ``B(s) = mean_i (s_i - Dec(mu(s))_i)^2``: deterministic, and the term of
    the ELBO that measures how well the state is modelled.

    Args:
        observation_shape: ``(D,)`` or ``(C, H, W)``.

    Keyword Args:
        latent_dim: size of z. Default: 64.
        hidden: MLP width. Default: 256.
        channels: conv widths. Default: (32, 64, 64).
        kl_weight: weight of the KL term (1: the ELBO). Default: 1.0.
        normalize_obs: per-element input normalisation. Default: True.

    Examples:
        >>> est = VAENovelty((31,))
        >>> est.score(torch.randn(4, 31)).shape
        torch.Size([4])
    """

    loss_keys = ("loss_reconstruction", "loss_kl")
    default_lr = {"vae": 1e-3}

    def __init__(
        self,
        observation_shape: Sequence[int],
        *,
        latent_dim: int = 64,
        hidden: int = 256,
        channels: Sequence[int] = (32, 64, 64),
        kl_weight: float = 1.0,
        normalize_obs: bool = True,
    ):
        super().__init__(observation_shape, normalize_obs=normalize_obs)
        if kl_weight < 0:
            raise ValueError(f"kl_weight must be >= 0, got {kl_weight}")
        self.kl_weight = float(kl_weight)
        self.latent_dim = int(latent_dim)
        shape = self.observation_shape
        self._n = 1
        for s in shape:
            self._n *= s
        if self.is_image:
            feat = conv_out_dim(shape, channels)
            self.encoder = nn.Sequential(
                conv_trunk(shape[0], channels, hw=shape[1:], act=nn.ReLU), nn.Linear(feat, 2 * latent_dim)
            )
            self.decoder = ConvDecoder(latent_dim, shape, channels)
        else:
            (dim,) = shape
            self.encoder = mlp([dim, hidden, hidden, 2 * latent_dim])
            self.decoder = mlp([latent_dim, hidden, hidden, dim])
        self.use_channels_last()

    def _posterior(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, logvar = self.encoder(x).chunk(2, dim=-1)
        return mu, logvar.clamp(-10.0, 10.0)

    def _score(self, x: torch.Tensor) -> torch.Tensor:
        mu, _ = self._posterior(x)
        return (x - self.decoder(mu)).pow(2).flatten(1).mean(1)

    def _loss(self, x: torch.Tensor, terms: set[str]) -> TensorDict:
        mu, logvar = self._posterior(x)
        z = mu + self.randn_like(mu) * (0.5 * logvar).exp()
        rec = 0.5 * (x - self.decoder(z)).pow(2).mean()
        kl = 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(-1).mean()
        return TensorDict({"loss_reconstruction": rec, "loss_kl": self.kl_weight * kl / self._n}, batch_size=[])

    def param_groups(self):
        return {"vae": (list(self.parameters()), self.loss_keys)}


register_estimator("vae", VAENovelty)
