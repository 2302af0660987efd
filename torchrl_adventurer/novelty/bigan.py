"""BiGAN novelty (Adventurer, Liu & Liu, arXiv 2503.18612, Eqs. 3-4)."""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

from .base import NoveltyEstimator, register_estimator
from .networks import ConvDecoder, conv_out_dim, conv_trunk, lrelu, mlp

__all__ = ["BiGANNovelty"]

_RECON_LOSSES = {
    "l1": lambda e: e.abs().mean(),
    "l2": lambda e: e.square().mean(),
    "l1+l2": lambda e: e.abs().mean() + e.square().mean(),
}


class BiGANNovelty(NoveltyEstimator):
    """BiGAN novelty estimator: encoder E, generator G and a joint discriminator D(s, z).

    Adventurer's estimator (Liu & Liu, arXiv 2503.18612, Eq. 3 and Eq. 4): a BiGAN
    (Donahue et al. 2017) fitted to visited states, with an ALICE cycle-consistency
    term (Li et al. 2017) in the E/G loss and Eq. 4, the EGBAD anomaly score
    (Zenati et al. 2018), as the novelty. Why each choice below, with the
    measurements: the design page, "The BiGAN estimator: how it was made to work".

    Score (Eq. 4)::

        B(s) = alpha * L_G(s) + (1 - alpha) * L_D(s)
        L_G(s) = || s - G(E(s)) ||_1
        L_D(s) = || f_D(s, E(s)) - f_D(G(E(s)), E(s)) ||_1

    where f_D is D's last hidden layer. The L1 norms are means over elements,
    taken on the normalised input (per-pixel running mean / std, clipped to
    +-5), and E, G and f_D are an EMA copy of the live networks, updated by
    :meth:`on_train_step` (as the EGBAD code scores).

    Loss (Eq. 3, the BiGAN minimax game, with the non-saturating generator loss)::

        min_{E,G} max_D  E_s[log D(s, E(s))] + E_z[log(1 - D(G(z), z))]

    :meth:`loss` returns ``loss_discriminator`` (D's side), ``loss_generator``
    (E/G's side) and ``loss_reconstruction``, the cycle term
    ``recon_weight * recon_loss(s - G(E(s)))`` that E/G minimise as well.
    :meth:`param_groups` gives D and E/G separate optimisers (``default_lr``:
    2e-5 for D, 1.5e-3 for E/G); every D layer is spectrally normalised.

    Args:
        observation_shape (Sequence[int]): ``(D,)`` selects the MLP variant,
            ``(C, H, W)`` the conv variant (84 x 84 Atari frames in particular).

    Keyword Args:
        alpha (float): weight of L_G in Eq. 4. Default: 0.9 (the paper). ``1`` is
            the ``bigan_lg`` ablation, ``0`` is ``bigan_ld``.
        latent_dim (int): size of z. Default: 64.
        channels (Sequence[int]): conv widths of E, G and D (conv variant).
            Default: (16, 32, 32), half RND's, so the three nets score faster than RND's two.
        hidden (int): MLP width (vector variant) and D's joint width. Default: 256.
        recon_weight (float): weight of the cycle term, large so that the
            reconstruction leads the adversarial gradient; ``0`` gives the pure
            Eq. 3. Default: 300.
        ema_decay (float): decay of the EMA copy that scores, so one adversarial
            step does not swing the scores; ``0`` scores with the live networks. Default: 0.9.
        recon_loss (str): per-element error of the cycle term: ``"l1"``, ``"l2"``
            (squared) or ``"l1+l2"`` (their sum, so large errors of new states
            lead; the score keeps Eq. 4's L1). Default: ``"l1+l2"``.
        normalize_obs (bool): keep a per-element running input normaliser. Default: True.

    Examples:
        >>> import torch
        >>> est = BiGANNovelty((1, 84, 84))
        >>> est.score(torch.randint(0, 256, (2, 3, 1, 84, 84), dtype=torch.uint8)).shape
        torch.Size([2, 3])
        >>> l_g, l_d = est.components(torch.rand(4, 1, 84, 84))
        >>> l_g.shape, l_d.shape
        (torch.Size([4]), torch.Size([4]))
        >>> sorted(est.loss(torch.rand(4, 1, 84, 84)).keys())
        ['loss_discriminator', 'loss_generator', 'loss_reconstruction']
    """

    loss_keys = ("loss_discriminator", "loss_generator", "loss_reconstruction")
    _SCORED = ("encoder", "generator", "d_x", "d_z", "d_joint")
    default_lr = {"discriminator": 2e-5, "generator": 1.5e-3}

    def __init__(
        self,
        observation_shape: Sequence[int],
        *,
        alpha: float = 0.9,
        latent_dim: int = 64,
        channels: Sequence[int] = (16, 32, 32),
        hidden: int = 256,
        recon_weight: float = 300.0,
        ema_decay: float = 0.9,
        recon_loss: str = "l1+l2",
        normalize_obs: bool = True,
    ):
        super().__init__(observation_shape, normalize_obs=normalize_obs)
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
        if latent_dim <= 0 or hidden <= 0:
            raise ValueError(f"latent_dim and hidden must be positive, got {latent_dim}, {hidden}")
        if recon_weight < 0:
            raise ValueError(f"recon_weight must be >= 0, got {recon_weight}")
        if not 0.0 <= ema_decay < 1.0:
            raise ValueError(f"ema_decay must lie in [0, 1), got {ema_decay}")
        if recon_loss not in _RECON_LOSSES:
            raise ValueError(f"recon_loss must be one of {sorted(_RECON_LOSSES)}, got {recon_loss!r}")
        self.recon_loss = recon_loss
        self.alpha = float(alpha)
        self.latent_dim = int(latent_dim)
        self.recon_weight = float(recon_weight)
        self.ema_decay = float(ema_decay)
        sn = spectral_norm
        shape = self.observation_shape
        if self.is_image:
            feat = conv_out_dim(shape, channels)
            self.encoder = nn.Sequential(
                conv_trunk(shape[0], channels, hw=shape[1:], act=lrelu), nn.Linear(feat, latent_dim)
            )
            self.generator = ConvDecoder(latent_dim, shape, channels)
            self.d_x = nn.Sequential(
                conv_trunk(shape[0], channels, hw=shape[1:], wrap=sn, act=lrelu), sn(nn.Linear(feat, hidden)), lrelu()
            )
        else:
            (dim,) = shape
            self.encoder = mlp([dim, hidden, hidden, latent_dim], act=lrelu)
            self.generator = mlp([latent_dim, hidden, hidden, dim])
            self.d_x = mlp([dim, hidden, hidden], wrap=sn, act=lrelu, last_act=True)
        self.d_z = mlp([latent_dim, hidden], wrap=sn, act=lrelu, last_act=True)
        self.d_joint = mlp([2 * hidden, hidden], wrap=sn, act=lrelu, last_act=True)  # f_D
        self.d_out = sn(nn.Linear(hidden, 1))
        self.use_channels_last()
        # The scoring copy: an exponential moving average of the networks Eq. 4
        # reads (d_out is not among them), updated by on_train_step. Sub-modules,
        # so state_dict(), .to() and share_memory() carry it.
        self.ema: nn.ModuleDict | None = None
        if self.ema_decay > 0:
            self.ema = copy.deepcopy(nn.ModuleDict({k: getattr(self, k) for k in self._SCORED})).requires_grad_(False)
            self.register_buffer("ema_steps", torch.zeros((), dtype=torch.long))
            self._register_load_state_dict_pre_hook(self._fill_missing_ema)

    # ----------------------------------------------------------- networks
    def features(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """f_D(x, z): the discriminator's last hidden layer."""
        return self.d_joint(torch.cat([self.d_x(x), self.d_z(z)], dim=-1))

    def discriminate(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Logit of D(x, z) being a real (s, E(s)) pair."""
        return self.d_out(self.features(x, z)).squeeze(-1)

    def _scoring_nets(self) -> nn.Module:
        """The networks Eq. 4 is evaluated with: the EMA copy, or the live ones
        when ``ema_decay=0``."""
        return self if self.ema is None else self.ema

    def _components(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # Eq. 4's two terms, with the scoring networks
        net = self._scoring_nets()
        z = net.encoder(x)
        rec = net.generator(z)
        l_g = (x - rec).abs().flatten(1).mean(1)
        # f_D(s, z) and f_D(G(z), z) in one pass of D's image branch
        h_z = net.d_z(z)
        f_real, f_rec = net.d_joint(torch.cat([net.d_x(torch.cat([x, rec])), torch.cat([h_z, h_z])], dim=-1)).chunk(2)
        l_d = (f_real - f_rec).abs().mean(1)
        return l_g, l_d

    @torch.no_grad()
    def components(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample ``(L_G, L_D)`` of Eq. 4, each of the batch shape of ``obs``."""
        batch_shape = obs.shape[: obs.ndim - len(self.observation_shape)]
        x = self.preprocess(obs)
        with self.scoring():
            l_g, l_d = self._components(x)
        return l_g.reshape(batch_shape), l_d.reshape(batch_shape)

    def diagnostics(self, obs: torch.Tensor) -> dict[str, float]:
        """The means of Eq. 4's two terms, ``L_G_mean`` and ``L_D_mean``."""
        l_g, l_d = self.components(obs)
        return {"L_G_mean": float(l_g.mean()), "L_D_mean": float(l_d.mean())}

    def _embed(self, x: torch.Tensor) -> torch.Tensor:
        # E(s) of the scoring networks: the latent code Eq. 4 reconstructs from
        return self._scoring_nets().encoder(x)

    def _score(self, x: torch.Tensor) -> torch.Tensor:
        # Eq. 4; skip the term whose weight is 0 (the ablations)
        if self.alpha == 1.0:
            net = self._scoring_nets()
            return (x - net.generator(net.encoder(x))).abs().flatten(1).mean(1)
        l_g, l_d = self._components(x)
        return self.alpha * l_g + (1.0 - self.alpha) * l_d

    # ------------------------------------------------------------- losses
    def _loss(self, x: torch.Tensor, terms: set[str]) -> TensorDict:
        out: dict[str, torch.Tensor] = {}
        z_real = self.encoder(x)
        z_fake = torch.randn(x.shape[0], self.latent_dim, device=x.device, generator=self._rng)
        x_fake = self.generator(z_fake)
        d_real = self.discriminate(x, z_real)
        d_fake = self.discriminate(x_fake, z_fake)
        ones, zeros = torch.ones_like(d_real), torch.zeros_like(d_real)
        if "loss_discriminator" in terms:
            out["loss_discriminator"] = F.binary_cross_entropy_with_logits(
                d_real, ones
            ) + F.binary_cross_entropy_with_logits(d_fake, zeros)
        if "loss_generator" in terms:
            out["loss_generator"] = F.binary_cross_entropy_with_logits(
                d_real, zeros
            ) + F.binary_cross_entropy_with_logits(d_fake, ones)
        if "loss_reconstruction" in terms:
            rec = self.generator(z_real)
            out["loss_reconstruction"] = self.recon_weight * _RECON_LOSSES[self.recon_loss](x - rec)
        return TensorDict(out, batch_size=[])

    # ----------------------------------------------------------------- EMA
    @torch.no_grad()
    def on_train_step(self) -> None:
        """Fold the live weights into the scoring copy: ``w_ema += (1 - d) (w - w_ema)``
        with ``d = min(ema_decay, n / (n + 1))`` after ``n`` earlier steps (a plain
        mean of all weights so far until ``1 / (1 - ema_decay)`` steps exist, so
        a fresh estimator does not score with its initial weights). Spectral-norm
        power-iteration vectors are copied from the live networks."""
        if self.ema is None:
            return
        n = int(self.ema_steps)
        w = 1.0 - min(self.ema_decay, n / (n + 1))
        for name, avg in self.ema.items():
            live = getattr(self, name)
            for a, b in zip(avg.parameters(), live.parameters()):
                a.lerp_(b, w)
            for a, b in zip(avg.buffers(), live.buffers()):
                a.copy_(b)
        self.ema_steps += 1

    def _fill_missing_ema(self, state_dict, prefix, *args) -> None:
        # a state_dict saved without the scoring copy (before it existed):
        # start the copy from the live weights
        for key in self.ema.state_dict():
            full = f"{prefix}ema.{key}"
            if full not in state_dict and f"{prefix}{key}" in state_dict:
                state_dict[full] = state_dict[f"{prefix}{key}"]
        state_dict.setdefault(f"{prefix}ema_steps", torch.zeros((), dtype=torch.long))

    def param_groups(self):
        d_params = [
            *self.d_x.parameters(),
            *self.d_z.parameters(),
            *self.d_joint.parameters(),
            *self.d_out.parameters(),
        ]
        eg_params = [*self.encoder.parameters(), *self.generator.parameters()]
        groups = {"discriminator": (d_params, ("loss_discriminator",)), "generator": (eg_params, ("loss_generator",))}
        if self.recon_weight > 0:
            groups["generator"] = (eg_params, ("loss_generator", "loss_reconstruction"))
        return groups

    def extra_repr(self) -> str:
        return (
            f"observation_shape={self.observation_shape}, alpha={self.alpha}, latent_dim={self.latent_dim}, "
            f"ema_decay={self.ema_decay}"
        )


register_estimator("bigan", BiGANNovelty)
register_estimator("bigan_lg", lambda shape, **kw: BiGANNovelty(shape, **{"alpha": 1.0, **kw}))
register_estimator("bigan_ld", lambda shape, **kw: BiGANNovelty(shape, **{"alpha": 0.0, **kw}))
