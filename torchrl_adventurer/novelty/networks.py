"""Small network blocks shared by the estimators: a conv trunk for ``C x H x W``
frames (Nature-DQN shaped, sized from the input), its transposed mirror, and MLPs."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

Wrap = Callable[[nn.Module], nn.Module]


def _identity(m: nn.Module) -> nn.Module:
    return m


def lrelu() -> nn.Module:
    """LeakyReLU(0.2), the activation of the encoders and discriminators."""
    return nn.LeakyReLU(0.2)


# (kernel, stride) of the three conv layers: Mnih et al. 2015 / RND for frames of
# at least 36 x 36 (84 x 84 Atari), a smaller-kernel stack for 16-35 px (CIFAR's 32 x 32).
_CONV_LARGE = ((8, 4), (4, 2), (3, 1))
_CONV_SMALL = ((4, 2), (4, 2), (3, 1))


def conv_layers(hw: Sequence[int]) -> tuple[tuple[int, int], ...]:
    if min(hw) >= 36:
        return _CONV_LARGE
    if min(hw) >= 16:
        return _CONV_SMALL
    raise ValueError(f"images of size {tuple(hw)} are too small for the conv trunk (need at least 16 x 16)")


def conv_shapes(hw: Sequence[int]) -> list[tuple[int, int]]:
    """Spatial sizes after each conv layer of :func:`conv_trunk`."""
    sizes = [tuple(hw)]
    for k, s in conv_layers(hw):
        h, w = sizes[-1]
        sizes.append(((h - k) // s + 1, (w - k) // s + 1))
    return sizes


def conv_trunk(in_ch: int, channels: Sequence[int], *, wrap: Wrap = _identity, act: Callable[[], nn.Module], hw: Sequence[int] = (84, 84)) -> nn.Sequential:
    layers: list[nn.Module] = []
    c = in_ch
    for out, (k, s) in zip(channels, conv_layers(hw)):
        layers += [wrap(nn.Conv2d(c, out, k, s)), act()]
        c = out
    layers.append(nn.Flatten())
    return nn.Sequential(*layers)


class ConvDecoder(nn.Module):
    """Maps a latent vector to a ``C x H x W`` image: the transpose of :func:`conv_trunk`."""

    def __init__(self, latent_dim: int, out_shape: Sequence[int], channels: Sequence[int], *, hidden: int = 0):
        super().__init__()
        c_out, h, w = out_shape
        sizes = conv_shapes((h, w))
        self._start = (channels[-1], *sizes[-1])
        n_start = channels[-1] * sizes[-1][0] * sizes[-1][1]
        fc: list[nn.Module] = []
        if hidden:
            fc += [nn.Linear(latent_dim, hidden), nn.ReLU()]
            latent_dim = hidden
        fc += [nn.Linear(latent_dim, n_start), nn.ReLU()]
        self.fc = nn.Sequential(*fc)
        ups: list[nn.Module] = []
        chans = list(channels[::-1]) + [c_out]
        conv = conv_layers((h, w))
        for i, (k, s) in enumerate(reversed(conv)):
            src, dst = sizes[-1 - i], sizes[-2 - i]
            pad = (dst[0] - ((src[0] - 1) * s + k), dst[1] - ((src[1] - 1) * s + k))
            ups.append(nn.ConvTranspose2d(chans[i], chans[i + 1], k, s, output_padding=pad))
            if i < len(conv) - 1:
                ups.append(nn.ReLU())
        self.deconv = nn.Sequential(*ups)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.deconv(self.fc(z).view(-1, *self._start))


def mlp(sizes: Sequence[int], *, wrap: Wrap = _identity, act: Callable[[], nn.Module] = nn.ReLU, last_act: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(wrap(nn.Linear(sizes[i], sizes[i + 1])))
        if i < len(sizes) - 2 or last_act:
            layers.append(act())
    return nn.Sequential(*layers)


def conv_out_dim(shape: Sequence[int], channels: Sequence[int]) -> int:
    h, w = conv_shapes(tuple(shape[1:]))[-1]
    return channels[-1] * h * w
