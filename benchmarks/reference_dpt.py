"""The field's reference for bench_policy.py: a denoiser in the shape of Diffusion Policy's transformer (DP-T).

Written for this benchmark from torch.nn layers, not taken from Diffusion Policy's code: 8
pre-norm ``nn.TransformerDecoder`` layers of width 256 with 4 heads, GELU and a 4x feed-forward;
H = 16 action tokens (a Linear of the noisy chunk plus a learned position embedding), causal
among themselves; as cross-attention memory, a sinusoidal diffusion-step token and one token
per observation step (To = 2, a Linear of the state), with a learned position embedding, through
a small MLP. Dropout (0.3, as in the ``paper`` preset) is in the decoder layers only. All of it
runs at every denoising step, as DP-T's ``forward(sample, timestep, cond)`` does, though only
the step token changes. It is trained and sampled as Diffusion Policy is: epsilon prediction
with diffusers' DDPM (squaredcos_cap_v2, 100 steps), plain MSE, all 100 steps at inference.
"""

from __future__ import annotations

import math

import torch
from diffusers import DDPMScheduler
from torch import nn


class StepEmbedding(nn.Module):
    """Sinusoidal embedding of the diffusion step: ``(B,) -> (B, dim)``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        freqs = torch.exp(-math.log(10000.0) * torch.arange(dim // 2) / (dim // 2 - 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        args = t.float()[:, None] * self.freqs[None]
        return torch.cat([args.sin(), args.cos()], dim=-1)


class ReferenceDenoiser(nn.Module):
    """``forward(noisy (B, H, A), step (B,), obs (B, To, D)) -> predicted noise (B, H, A)``."""

    def __init__(self, obs_dim: int, action_dim: int, obs_steps: int = 2, horizon: int = 16, width: int = 256,
                 layers: int = 8, heads: int = 4, dropout: float = 0.3) -> None:
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        self.step_emb = StepEmbedding(width)
        self.obs_emb = nn.Linear(obs_dim, width)
        self.cond_pos_emb = nn.Parameter(torch.zeros(1, 1 + obs_steps, width))
        self.cond_mlp = nn.Sequential(nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width))
        self.in_emb = nn.Linear(action_dim, width)
        self.pos_emb = nn.Parameter(torch.zeros(1, horizon, width))
        layer = nn.TransformerDecoderLayer(width, heads, 4 * width, dropout, activation="gelu", batch_first=True,
                                           norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, layers)
        self.ln_out = nn.LayerNorm(width)
        self.head = nn.Linear(width, action_dim)
        self.register_buffer("causal_mask", nn.Transformer.generate_square_subsequent_mask(horizon), persistent=False)
        nn.init.normal_(self.cond_pos_emb, 0.0, 0.02)
        nn.init.normal_(self.pos_emb, 0.0, 0.02)

    def forward(self, noisy: torch.Tensor, step: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        cond = torch.cat([self.step_emb(step)[:, None], self.obs_emb(obs)], dim=1) + self.cond_pos_emb
        memory = self.cond_mlp(cond)
        x = self.in_emb(noisy) + self.pos_emb
        x = self.decoder(x, memory, tgt_mask=self.causal_mask, tgt_is_causal=True)
        return self.head(self.ln_out(x))


class ReferencePolicy(nn.Module):
    """The reference denoiser with Diffusion Policy's training loss and DDPM sampler, on batches in
    ``icadapt.data.windows`` layout (``state`` (B, To, D), ``actions`` (B, H, A)); states and actions are
    mapped from their fitted ``(min, max)`` to [-1, 1], as Diffusion Policy's limits normalizer does."""

    def __init__(self, denoiser: ReferenceDenoiser, state_range: tuple[torch.Tensor, torch.Tensor],
                 action_range: tuple[torch.Tensor, torch.Tensor]) -> None:
        super().__init__()
        self.denoiser = denoiser
        for key, (lo, hi) in (("state", state_range), ("action", action_range)):
            self.register_buffer(f"{key}_centre", (hi + lo) / 2)
            self.register_buffer(f"{key}_half", ((hi - lo) / 2).clamp(min=1e-4))
        self.scheduler = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                                       prediction_type="epsilon", variance_type="fixed_small")

    def normalize_obs(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The batch's ``state`` in [-1, 1] units, on the policy's device."""
        return (batch["state"].to(self.state_centre.device) - self.state_centre) / self.state_half

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The epsilon-prediction MSE of one batch."""
        target = (batch["actions"].to(self.action_centre.device) - self.action_centre) / self.action_half
        noise = torch.randn_like(target)
        steps = torch.randint(0, self.scheduler.config.num_train_timesteps, (target.shape[0],), device=target.device)
        noisy = self.scheduler.add_noise(target, noise, steps)
        return nn.functional.mse_loss(self.denoiser(noisy, steps, self.normalize_obs(batch)), noise)

    @torch.no_grad()
    def predict_chunk(self, batch: dict[str, torch.Tensor], generator: torch.Generator) -> torch.Tensor:
        """A chunk ``(B, H, A)`` sampled with all 100 DDPM steps."""
        obs = self.normalize_obs(batch)
        b = obs.shape[0]
        x = torch.randn((b, self.denoiser.horizon, self.denoiser.action_dim), generator=generator, device=obs.device)
        self.scheduler.set_timesteps(self.scheduler.config.num_train_timesteps, device=obs.device)
        for t in self.scheduler.timesteps:
            x = self.scheduler.step(self.denoiser(x, t.expand(b), obs), t, x, generator=generator).prev_sample
        return x * self.action_half + self.action_centre
