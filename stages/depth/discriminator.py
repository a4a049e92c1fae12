"""RNW's disparity prior: a PatchGAN discriminator on position-augmented disparity maps, the
LSGAN loss, and the pool of past fakes.

The discriminator sees 3 channels ``[row map, column map, disp / mean(disp)]``: the position
maps let it judge *where* in the image a disparity is plausible (road near the bottom, sky at
the top), and the mean normalisation removes the scale ambiguity of monocular depth. Real
samples are the frozen day network's disparities on day frames, fakes are the night network's.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from stages.depth.resnet import scaled

# Smallest H, W for which every InstanceNorm sees more than one pixel and the output is >= 1x1.
MIN_DISCRIMINATOR_SIZE = 24


def position_disparity_input(disp: torch.Tensor) -> torch.Tensor:
    """Build the discriminator input from a disparity map.

    Args:
        disp: (B, 1, H, W) disparity (> 0), e.g. the depth net's sigmoid output at scale 0.

    Returns:
        (B, 3, H, W): row index / (H - 1) in [0, 1], column index / (W - 1) in [0, 1], and
        ``disp / mean(disp)`` (per image; gradients flow through it).
    """
    if disp.dim() != 4 or disp.shape[1] != 1:
        raise ValueError(f"disp must be (B, 1, H, W), got {tuple(disp.shape)}")
    b, _, h, w = disp.shape
    rows = torch.linspace(0, 1, h, device=disp.device, dtype=disp.dtype).view(1, 1, h, 1).expand(b, 1, h, w)
    cols = torch.linspace(0, 1, w, device=disp.device, dtype=disp.dtype).view(1, 1, 1, w).expand(b, 1, h, w)
    norm = disp / disp.mean(dim=(2, 3), keepdim=True)
    return torch.cat([rows, cols, norm], dim=1)


class PatchDiscriminator(nn.Module):
    """PatchGAN (pix2pix / CycleGAN "n_layers=3"), as in RNW.

    conv4x4/2 (64) LReLU, [conv4x4/2 IN LReLU] (128, 256), conv4x4/1 IN LReLU (512),
    conv4x4/1 -> 1 channel, no sigmoid (LSGAN). LeakyReLU slope 0.2; InstanceNorm affine.

    Args:
        in_channels: 3 for :func:`position_disparity_input`.
        width: channel multiplier on 64-128-256-512.

    Forward:
        x: (B, in_channels, H, W), H, W >= 24.
        returns (B, 1, H // 8 - 2, W // 8 - 2) unbounded realness scores per patch.

    Example:
        >>> d = PatchDiscriminator(width=0.25)
        >>> scores = d(position_disparity_input(torch.rand(2, 1, 64, 96) + 0.1))
        >>> tuple(scores.shape), float(lsgan_loss(torch.ones(1, 1, 2, 2), True))
        ((2, 1, 6, 10), 0.0)
    """

    def __init__(self, in_channels: int = 3, width: float = 1.0):
        super().__init__()
        if not width > 0:
            raise ValueError(f"width must be > 0, got {width!r}")
        c = [scaled(n, width) for n in (64, 128, 256, 512)]
        self.in_channels = in_channels
        self.model = nn.Sequential(
            nn.Conv2d(in_channels, c[0], 4, 2, 1),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(c[0], c[1], 4, 2, 1, bias=False),
            nn.InstanceNorm2d(c[1], affine=True),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(c[1], c[2], 4, 2, 1, bias=False),
            nn.InstanceNorm2d(c[2], affine=True),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(c[2], c[3], 4, 1, 1, bias=False),
            nn.InstanceNorm2d(c[3], affine=True),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(c[3], 1, 4, 1, 1),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"PatchDiscriminator expects (B, {self.in_channels}, H, W), got {tuple(x.shape)}")
        h, w = x.shape[-2:]
        if h < MIN_DISCRIMINATOR_SIZE or w < MIN_DISCRIMINATOR_SIZE:
            raise ValueError(
                f"PatchDiscriminator needs H, W >= {MIN_DISCRIMINATOR_SIZE}, got {h}x{w}"
            )
        return self.model(x)


def lsgan_loss(pred: torch.Tensor, target_is_real: bool) -> torch.Tensor:
    """Least-squares GAN loss: mean((pred - 1)^2) for a real target, mean(pred^2) for fake.

    Args:
        pred: discriminator scores (B, 1, h, w), unbounded.
        target_is_real: True for real (day) samples and for the generator's objective on
            fakes; False for fakes in the discriminator's objective.

    Returns:
        scalar loss >= 0.
    """
    return F.mse_loss(pred, torch.full_like(pred, 1.0 if target_is_real else 0.0))


class ImagePool:
    """Buffer of past fakes for the discriminator (Shrivastava et al.; CycleGAN's pool).

    While fewer than ``size`` items are stored, each queried item is stored and returned.
    Afterwards each item, with probability 1/2, is swapped with a random stored one (the
    stored one is returned), otherwise returned as is. Randomness comes from a private
    seeded generator, and :meth:`state_dict` / :meth:`load_state_dict` capture the stored
    items and the generator state, so a resumed run draws exactly what the uninterrupted run
    would have.

    Args:
        size: capacity (50 in the release); 0 disables the pool (query returns its input).
        seed: seed of the private generator.
    """

    def __init__(self, size: int = 50, seed: int = 0):
        if size < 0:
            raise ValueError(f"ImagePool: size must be >= 0, got {size!r}")
        self.size = size
        self.images: list[torch.Tensor] = []
        self._gen = torch.Generator().manual_seed(seed)

    def __len__(self) -> int:
        return len(self.images)

    @torch.no_grad()
    def query(self, images: torch.Tensor) -> torch.Tensor:
        """Return a batch of the same shape mixing ``images`` (detached) and past fakes.

        Args:
            images: (B, ...) a batch of fakes.
        """
        images = images.detach()
        if self.size == 0:
            return images
        out = []
        for image in images:
            if len(self.images) < self.size:
                self.images.append(image.clone())
                out.append(image)
                continue
            if float(torch.rand((), generator=self._gen)) > 0.5:
                idx = int(torch.randint(self.size, (), generator=self._gen))
                out.append(self.images[idx].to(image.device))
                self.images[idx] = image.clone()
            else:
                out.append(image)
        return torch.stack(out)

    def state_dict(self) -> dict:
        """Plain tensors only (loads with ``torch.load(..., weights_only=True)``)."""
        return {
            "size": torch.tensor(self.size),
            "images": torch.stack([im.cpu() for im in self.images]) if self.images else torch.empty(0),
            "rng": self._gen.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        size = int(state["size"])
        if size != self.size:
            raise ValueError(f"ImagePool: state has size {size}, this pool has size {self.size}")
        images = state["images"]
        if images.numel() and images.shape[0] > self.size:
            raise ValueError(f"ImagePool: state holds {images.shape[0]} images, more than size {self.size}")
        self.images = [im.clone() for im in images] if images.numel() else []
        self._gen.set_state(state["rng"])
