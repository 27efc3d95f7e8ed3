"""The noise schedulers (diffusers) and the reverse process the policy samples its chunks with."""

from __future__ import annotations

from collections.abc import Callable

import torch
from diffusers import DDIMScheduler, DDPMScheduler

from icadapt.policy.config import PolicyConfig

Scheduler = DDPMScheduler | DDIMScheduler
# One generator for a whole batch, or one per row (diffusers' convention, which its schedulers follow).
Generators = torch.Generator | list[torch.Generator]

# Bound on the samplers' intermediate x0 estimates, in normalized units (the fitted range is [-1, 1]).
# Diffusion Policy clips at 1, which caps every command at the training range. Near t = T-1 the
# squaredcos_cap_v2 schedule has alpha_bar ~ 2e-7, so x0 = (x_t - sqrt(1 - alpha_bar) eps) / sqrt(alpha_bar)
# multiplies the noise-prediction error by ~2000 and, unbounded, DDPM's first step throws some chunks
# far off. Five half-ranges from the centre stops that while leaving room for any command the
# dynamics could demand (an eps of 0.5 on actions in [-1, 1] needs 1.5, i.e. 1 in these units).
X0_CLIP = 5.0

def make_train_scheduler(config: PolicyConfig) -> DDPMScheduler:
    """DDPM, squaredcos_cap_v2, epsilon prediction, x0 estimates bounded only at ``X0_CLIP``."""
    return DDPMScheduler(
        num_train_timesteps=config.num_train_timesteps, beta_schedule="squaredcos_cap_v2",
        prediction_type="epsilon", clip_sample=True, clip_sample_range=X0_CLIP, variance_type="fixed_small",
    )


def make_sampler(config: PolicyConfig) -> Scheduler:
    """The inference scheduler: full DDPM, or DDIM (eta 0, "leading" spacing: steps T/n*(n-1), ..., 0).

    DDIM does not start at t = T-1 (see ``X0_CLIP``): an x0 estimate bounded at 5 there would
    still move x_t by 5 * sqrt(alpha_bar of the next step); starting at t = T - T/n, where
    alpha_bar is about 0.02, treats pure noise as that step.
    """
    if config.sampler == "ddpm":
        return make_train_scheduler(config)
    return DDIMScheduler(
        num_train_timesteps=config.num_train_timesteps, beta_schedule="squaredcos_cap_v2",
        prediction_type="epsilon", clip_sample=True, clip_sample_range=X0_CLIP, set_alpha_to_one=True,
        timestep_spacing="leading",
    )


def denoise(scheduler: Scheduler, eps_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
            noise: torch.Tensor, num_steps: int, generator: Generators | None = None,
            eta: float = 0.0) -> torch.Tensor:
    """Run the reverse process from ``noise``; ``eps_fn(x_t, t) -> predicted noise``; ``eta`` is DDIM's."""
    scheduler.set_timesteps(num_steps, device=noise.device)
    extra = {"eta": eta} if isinstance(scheduler, DDIMScheduler) else {}
    x = noise
    for t in scheduler.timesteps:
        x = scheduler.step(eps_fn(x, t), t, x, generator=generator, **extra).prev_sample
    return x
