"""Observation encoders: one feature vector per observation step.

``state``: an MLP of the normalized state. ``conv``: a small GroupNorm conv net
for CPU-scale image work. ``resnet18``: torchvision's ResNet-18 trained from
scratch with GroupNorm in place of BatchNorm (BatchNorm's batch statistics
break under EMA and small eval batches, as Diffusion Policy notes). Both image
encoders end in a spatial softmax (expected keypoint coordinates), which keeps
where things are, the signal a history model needs to see motion.
"""

from __future__ import annotations

import torch
import torchvision
from torch import nn

from icadapt.errors import InputError
from icadapt.policy.config import PolicyConfig


def _group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, channels // 16), channels)


class SpatialSoftmax(nn.Module):
    """``(N, C, H, W)`` feature maps -> ``(N, 2K)`` expected (x, y) of K learned keypoints in [-1, 1]."""

    def __init__(self, channels: int, keypoints: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(channels, keypoints, kernel_size=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.proj(x)
        n, k, h, w = x.shape
        attn = torch.softmax(x.flatten(2), dim=-1).view(n, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=attn.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=attn.dtype)
        ex = (attn.sum(2) * xs).sum(-1)
        ey = (attn.sum(3) * ys).sum(-1)
        return torch.cat([ex, ey], dim=-1)


def _small_conv() -> tuple[nn.Module, int]:
    layers: list[nn.Module] = []
    c_in = 3
    for c_out, stride in ((32, 2), (64, 2), (64, 1)):
        layers += [nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1), _group_norm(c_out), nn.ReLU()]
        c_in = c_out
    return nn.Sequential(*layers), c_in


def _resnet18_trunk() -> tuple[nn.Module, int]:
    net = torchvision.models.resnet18(weights=None, norm_layer=_group_norm)
    # Everything up to the last residual stage; the pooling and classifier are replaced by a spatial softmax.
    return nn.Sequential(*list(net.children())[:-2]), 512


class ImageEncoder(nn.Module):
    """``(B, T, H, W, 3)`` uint8 frames -> ``(B, T, F)``, with random-crop augmentation in training.

    All T frames of one sample share one crop: independent crops would move the
    scene between frames and fake the very motion the history is there to read.
    At evaluation the crop is centred.
    """

    def __init__(self, kind: str, image_shape: tuple[int, int, int], crop_ratio: float, keypoints: int = 32) -> None:
        super().__init__()
        h, w, c = image_shape
        if c != 3:
            raise InputError(f"image encoder expects (H, W, 3) frames, got {image_shape}")
        self.crop = (max(8, round(h * crop_ratio)), max(8, round(w * crop_ratio)))
        if self.crop[0] > h or self.crop[1] > w:
            raise InputError(f"images of {h}x{w} are too small for the encoder (need at least 8x8)")
        trunk, channels = _small_conv() if kind == "conv" else _resnet18_trunk()
        self.trunk = trunk
        self.pool = SpatialSoftmax(channels, keypoints)
        self.out_dim = 2 * keypoints

    def _crop(self, x: torch.Tensor) -> torch.Tensor:
        b, t, c, h, w = x.shape
        ch, cw = self.crop
        if self.training:
            oy = torch.randint(0, h - ch + 1, (b,), device=x.device)
            ox = torch.randint(0, w - cw + 1, (b,), device=x.device)
        else:
            oy = torch.full((b,), (h - ch) // 2, device=x.device)
            ox = torch.full((b,), (w - cw) // 2, device=x.device)
        rows = oy[:, None] + torch.arange(ch, device=x.device)
        cols = ox[:, None] + torch.arange(cw, device=x.device)
        flat = x.reshape(b, t * c, h, w)
        # Advanced indices split by a slice land first: (B, ch, cw, T*C).
        cropped = flat[torch.arange(b, device=x.device)[:, None, None], :, rows[:, :, None], cols[:, None, :]]
        return cropped.permute(0, 3, 1, 2).reshape(b, t, c, ch, cw)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        b, t = pixels.shape[:2]
        x = pixels.permute(0, 1, 4, 2, 3).float() / 127.5 - 1.0
        x = self._crop(x).flatten(0, 1)
        return self.pool(self.trunk(x)).view(b, t, -1)


class ObsEncoder(nn.Module):
    """The observation token of each step: ``{"state": (B,T,D), "pixels": (B,T,H,W,3)} -> (B, T, width)``.

    ``state`` is expected already normalized; the token shows its ``config.state_dims`` entries (all if none).
    Only the newest ``config.image_steps`` steps (all if 0) are encoded from their image; an older step shows
    a learned stand-in for it beside its state.
    """

    def __init__(self, config: PolicyConfig, state_dim: int | None, image_shape: tuple[int, int, int] | None) -> None:
        super().__init__()
        self.uses_state = config.uses_state
        self.state_dims = list(config.state_dims)
        self.image = None
        self.image_state: nn.Linear | None = None
        features = 0
        if config.uses_pixels:
            if image_shape is None:
                raise InputError(f"obs_encoder={config.obs_encoder!r} needs image observations ('pixels')")
            self.image = ImageEncoder(config.obs_encoder, image_shape, config.crop_ratio)
            features += self.image.out_dim
            self.image_steps = config.image_steps
            if self.image_steps:
                self.no_image = nn.Parameter(torch.zeros(self.image.out_dim))
            if config.image_state_weight:
                self.image_state = nn.Linear(self.image.out_dim, state_dim)
        if self.uses_state:
            if not state_dim:
                raise InputError(f"obs_encoder={config.obs_encoder!r} needs state observations ('state')")
            if any(d >= state_dim for d in self.state_dims):
                raise InputError(f"state_dims {config.state_dims} (set by --obs-state proprio) index past the "
                                 f"state's {state_dim} entries; pass --obs-state all")
            features += len(self.state_dims) or state_dim
        self.mlp = nn.Sequential(nn.Linear(features, config.width), nn.GELU(), nn.Linear(config.width, config.width))

    def forward(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The tokens ``(B, T, width)``, and with ``image_state_weight`` the state read from each encoded
        image ``(B, T', D)``, T' the newest steps that show theirs (else None)."""
        parts = []
        image_state = None
        if self.image is not None:
            pixels = obs["pixels"]
            older = pixels.shape[1] - self.image_steps if self.image_steps else 0
            features = self.image(pixels[:, older:] if older > 0 else pixels)
            if self.image_state is not None:
                image_state = self.image_state(features)
            if older > 0:
                stand_in = self.no_image.to(features.dtype).expand(pixels.shape[0], older, -1)
                features = torch.cat([stand_in, features], dim=1)
            parts.append(features)
        if self.uses_state:
            parts.append(obs["state"][..., self.state_dims] if self.state_dims else obs["state"])
        return self.mlp(torch.cat(parts, dim=-1)), image_state
