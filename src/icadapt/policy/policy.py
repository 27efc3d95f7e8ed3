"""The history-conditioned diffusion policy: training loss, chunk sampling and the runtime API.

Units: everything inside the policy (training targets, past actions, chunks)
is a *model-space* commanded action, i.e. ``action_scale`` x env units (see
``icadapt.data.windows``). ``select_action`` alone converts, returning
``chunk / action_scale`` for the env; its history buffer keeps the model-space
value of what it commanded, which is what the history tokens were trained on.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from diffusers.utils.torch_utils import randn_tensor
from torch import nn

from icadapt.errors import InputError, MissingKeyError, StateError
from icadapt.policy.config import INFERENCE_FIELDS, PolicyConfig
from icadapt.policy.context import ContextBuffer
from icadapt.policy.denoiser import FIT_MEMORY, Denoiser, affine_fit_sums, solve_affine_fit, transition_mask
from icadapt.policy.normalizer import Normalizer
from icadapt.policy.sampling import Generators, denoise, make_sampler, make_train_scheduler

# Smallest estimated gain k the inverse compensation divides by: a near-zero estimate early in an
# episode must not turn into an enormous command.
MIN_GAIN = 0.2
# The action box of every simulator icadapt drives, [-1, 1] per dimension, in env units: an execution read
# there may have been clipped, which no affine map explains.
ACTION_BOUND = 1.0
# The ``direct`` fit's prior weight at k = 1, b = 0 (``PolicyConfig.estimator_fit``), the explicit adapter's.
DIRECT_PRIOR = 1.0


class DiffusionPolicy(nn.Module):
    """History-conditioned transformer diffusion policy with a lerobot-style runtime API.

    Batches and contexts are dicts of tensors (``icadapt.data.windows`` layout):
    ``state`` (B, obs_steps, D) and/or ``pixels`` (B, obs_steps, H, W, 3) uint8, ``obs_mask``
    (B, obs_steps), ``past_actions`` (B, action_tokens, A), ``past_action_mask``, and for
    training ``actions`` (B, H, A) with ``action_mask`` (B, H). Masks are True on real data.
    """

    def __init__(self, config: PolicyConfig, normalizer: Normalizer, action_dim: int,
                 state_dim: int | None = None, image_shape: tuple[int, int, int] | None = None) -> None:
        super().__init__()
        if normalizer.stats["action"] != (action_dim,):
            raise InputError(
                f"normalizer has action shape {normalizer.stats['action']}, policy action_dim is {action_dim}"
            )
        if config.uses_state and normalizer.stats.get("state") != (state_dim,):
            raise InputError(
                f"normalizer has state shape {normalizer.stats.get('state')}, policy state_dim is {state_dim}"
            )
        if config.history_encoding != "actions" and normalizer.stats.get("delta") != (state_dim,):
            raise InputError(
                f"history_encoding {config.history_encoding!r} needs state-change statistics of shape ({state_dim},) "
                f"in the normalizer, got {normalizer.stats.get('delta')}"
            )
        self._config = config
        self.action_dim = action_dim
        self.state_dim = state_dim
        self.image_shape = None if image_shape is None else tuple(image_shape)
        self.normalizer = normalizer
        self.denoiser = Denoiser(config, action_dim, state_dim, self.image_shape)
        self.train_scheduler = make_train_scheduler(config)
        self.sampler = make_sampler(config)
        self._buffer: ContextBuffer | None = None
        self._episode_noise: dict[int, torch.Generator] = {}  # env slot -> its episode's generator (seed_episode)
        if config.history_encoding == "estimator":
            # How the estimator's read-out is used at run time (`calibrate_estimator`); identity until calibrated.
            self.register_buffer("estimate_gain", torch.ones(2 * action_dim))
            self.register_buffer("estimate_offset", torch.zeros(2 * action_dim))
            self.register_buffer("estimate_bound", torch.full((2 * action_dim,), float("inf")))

    @property
    def config(self) -> PolicyConfig:
        return self._config

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def set_inference(self, **changes: object) -> None:
        """Change how the policy samples and acts (``INFERENCE_FIELDS``: ``sampler``, ``num_inference_steps``,
        ``ddim_eta``, ``n_act``, ...); the context of every env slot is forgotten."""
        bad = sorted(set(changes) - set(INFERENCE_FIELDS))
        if bad:
            raise InputError(f"set_inference can change only {INFERENCE_FIELDS}, got {bad}")
        self._config = self._config.replace(**changes)
        self.sampler = make_sampler(self._config)
        self._buffer = None

    def prepare_context(self, batch: dict[str, torch.Tensor], pixels: bool = True) -> dict[str, torch.Tensor]:
        """The denoiser's inputs: normalized state and past actions, masks and (unless ``pixels`` is False, for
        the estimator alone) pixels, on the policy's device."""
        cfg = self.config
        dev = self.device
        inputs = {"obs_mask": batch["obs_mask"].to(dev)}
        if cfg.uses_state:
            inputs["state"] = self.normalizer.normalize("state", batch["state"].to(dev, torch.float32))
        if cfg.uses_pixels and pixels:
            inputs["pixels"] = batch["pixels"].to(dev)
        if cfg.action_tokens:
            inputs["past_actions"] = self.normalizer.normalize("action", batch["past_actions"].to(dev, torch.float32))
            inputs["past_action_mask"] = batch["past_action_mask"].to(dev)
        if FIT_MEMORY in batch:
            inputs[FIT_MEMORY] = batch[FIT_MEMORY].to(dev)
        if cfg.history_encoding != "actions":
            state = batch["state"].to(dev, torch.float32)
            inputs["state_delta"] = self.normalizer.normalize("delta", state[:, 1:] - state[:, :-1])
        return inputs

    def forward(self, batch: dict[str, torch.Tensor],
                generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Masked epsilon-prediction MSE over the valid steps of the target chunk (detached copy in the dict)."""
        dev = self.device
        chunk = batch["nominal"] if self.config.compensation == "inverse" else batch["actions"]
        target = self.normalizer.normalize("action", chunk.to(dev, torch.float32))
        mask = batch["action_mask"].to(dev, torch.float32)
        if target.shape[1] != self.config.horizon:
            raise InputError(f"target chunk has {target.shape[1]} steps, the policy's horizon is {self.config.horizon}")
        b = target.shape[0]
        gdev = generator.device if generator is not None else dev
        noise = torch.randn(target.shape, generator=generator, device=gdev).to(dev)
        steps = torch.randint(0, self.config.num_train_timesteps, (b,), generator=generator, device=gdev).to(dev)
        noisy = self.train_scheduler.add_noise(target, noise, steps)
        inputs = self.prepare_context(batch)
        if self.training and self.config.history_dropout > 0 and self.config.action_tokens:
            keep = torch.rand(inputs["past_action_mask"].shape, generator=generator, device=gdev).to(dev)
            inputs["past_action_mask"] = inputs["past_action_mask"] & (keep >= self.config.history_dropout)
        context = self.denoiser.encode(inputs)
        pred = self.denoiser(noisy, steps, context)
        err = ((pred.float() - noise) ** 2).mean(-1)
        diffusion = (err * mask).sum() / mask.sum().clamp(min=1.0)
        loss, parts = diffusion, {}
        if context.image_state is not None:
            seen = context.image_state.shape[1]
            valid = inputs["obs_mask"][:, -seen:].float()[..., None]
            miss = ((context.image_state.float() - inputs["state"][:, -seen:]) ** 2) * valid
            image_state_loss = miss.sum() / (valid.sum().clamp(min=1.0) * miss.shape[-1])
            loss = loss + self.config.image_state_weight * image_state_loss
            parts = {"diffusion_loss": diffusion.detach(), "image_state_loss": image_state_loss.detach()}
        if context.estimate is None:
            return loss, {"loss": loss.detach(), **parts}
        coef = batch["coefficients"].to(dev, torch.float32)
        target_coef = torch.cat([coef[:, : self.action_dim] - 1.0, coef[:, self.action_dim :]], dim=-1)
        theta_loss = ((context.estimate.float() - target_coef) ** 2).mean()
        parts = {**parts, "diffusion_loss": diffusion.detach(), "theta_loss": theta_loss.detach()}
        if context.executed is not None:
            # The least-squares estimator's read-out is an inverse-dynamics model: supervised by the executed
            # actions the window's dynamics imply, k * c + b, on its real transitions.
            past = batch["past_actions"].to(dev, torch.float32)
            executed = self.normalizer.normalize("action", coef[:, None, : self.action_dim] * past
                                                 + coef[:, None, self.action_dim :])
            valid = transition_mask(inputs).float()[..., None]
            readout_loss = (((context.executed.float() - executed) ** 2) * valid).sum() / (
                valid.sum().clamp(min=1.0) * self.action_dim)
            theta_loss = theta_loss + readout_loss
            parts["readout_loss"] = readout_loss.detach()
        loss = loss + self.config.theta_loss_weight * theta_loss
        return loss, {"loss": loss.detach(), **parts}

    @torch.no_grad()
    def calibrate_estimator(self, batch: dict[str, torch.Tensor], extrapolation: float = 2.0) -> None:
        """Fit how the estimator's read-out is turned into the estimate used at run time, on windows ``batch``.

        Trained by squared error, the estimator predicts the posterior mean of theta, which is pulled
        toward the middle of the training range, most at its edges; certainty-equivalent compensation
        then leaves a residual bias that pick-place does not tolerate
        (docs/design-notes.md#estimator-calibration). Per dimension, the read-out is regressed on the truth and the fit inverted,
        so that E[estimate | theta] = theta on these windows, and the estimate is bounded (zero on a
        dimension training never perturbed), so that a transition unlike any in training (a dropped
        object, a collision) cannot turn into an enormous command: a bias at ``extrapolation`` times the
        largest seen in training, a gain within the trained range (the largest |k - 1| seen). Commands
        are divided by the gain, so a gain read too low (a gripper closed on an object shows no motion)
        gives commands unlike any in training, which then throw the other dimensions' estimates off
        (docs/design-notes.md#estimator-bound).
        """
        if self.config.history_encoding != "estimator":
            raise InputError("calibrate_estimator needs history_encoding='estimator'")
        raw = self.denoiser.estimate(self.prepare_context(batch, pixels=False)).double()
        coef = batch["coefficients"].to(raw.device, torch.float64)
        a = self.action_dim
        truth = torch.cat([coef[:, :a] - 1.0, coef[:, a:]], dim=-1)
        centred = truth - truth.mean(0)
        spread = (centred ** 2).mean(0)
        slope = (centred * (raw - raw.mean(0))).mean(0) / spread.clamp(min=1e-12)
        # A read-out that barely follows theta is not amplified more than 2x: that would be noise.
        gain = torch.where(spread > 1e-8, slope.clamp(min=0.5), torch.ones_like(slope))
        offset = raw.mean(0) - gain * truth.mean(0)
        self.estimate_gain.copy_(gain.float())
        self.estimate_offset.copy_(offset.float())
        scale = torch.full_like(spread, extrapolation)
        scale[:a] = 1.0  # the gains' entries, k - 1
        self.estimate_bound.copy_((scale * truth.abs().amax(0)).float())

    def _runtime_estimate(self, raw: torch.Tensor) -> torch.Tensor:
        """The calibrated, bounded estimate ``[k - 1, b]`` that compensation uses (see `calibrate_estimator`)."""
        return self._bounded((raw - self.estimate_offset) / self.estimate_gain)

    def _bounded(self, estimate: torch.Tensor) -> torch.Tensor:
        """``estimate`` held within the run's trained range (``estimate_bound``, `calibrate_estimator`)."""
        return torch.maximum(torch.minimum(estimate, self.estimate_bound), -self.estimate_bound)

    def _acted_context(self, caller: str) -> dict[str, torch.Tensor]:
        """The context the last ``select_action`` acted on: observations up to o[t] with the commands up to
        c[t-1]. After that call the buffer already holds c[t], which no observation has followed yet."""
        if self._buffer is None or self._buffer.acted is None:
            raise StateError(f"{caller} needs a context: call select_action first (after any reset)")
        return self._buffer.acted

    @torch.no_grad()
    def current_estimate(self) -> np.ndarray:
        """``(N, 2A)``: the estimator's run-time estimate of each env slot's dynamics, the one its last
        ``select_action`` acted on (a chunk sampled then would have been compensated with it)."""
        return self.estimate_dynamics(self._acted_context("current_estimate")).cpu().numpy()

    @torch.no_grad()
    def context_embedding(self) -> np.ndarray:
        """``(N, (1 + S) * W)``: each env slot's context as the denoiser's action tokens saw it at the last
        ``select_action`` (the memory at the last denoising step, hidden slots zeroed), flattened, for a
        linear probe of what it holds."""
        encoded = self.denoiser.encode(self.prepare_context(self._acted_context("context_embedding")))
        memory, pad = self.denoiser.memory(torch.zeros((), dtype=torch.long, device=self.device), encoded)
        return memory.masked_fill(pad[..., None], 0.0).flatten(1).float().cpu().numpy()

    @torch.no_grad()
    def estimate_dynamics(self, context: dict[str, torch.Tensor]) -> torch.Tensor:
        """The ``estimator`` encoding's run-time estimate of the dynamics, ``(B, 2A)`` as ``[k - 1, b]`` in model
        units (calibrated and bounded, `calibrate_estimator`)."""
        if self.config.history_encoding != "estimator":
            raise InputError(f"estimate_dynamics needs history_encoding='estimator', not {self.config.history_encoding!r}")
        inputs = self.prepare_context(context, pixels=False)
        if self.config.estimator_fit == "direct":
            return self._direct_estimate(inputs, inputs.pop(FIT_MEMORY, None))
        return self._runtime_estimate(self.denoiser.estimate(inputs))

    def _direct_sums(self, inputs: dict[str, torch.Tensor], oldest: bool = False) -> torch.Tensor:
        """``(B, 5, A)``: the direct fit's `affine_fit_sums` over the transitions of ``inputs`` (the oldest one
        only, for the episode memory): commands and read-out in model units, each dimension leaving out the
        transitions whose execution it reads at the action bound."""
        command, executed, valid = self.denoiser.read_transitions(inputs, oldest=oldest)
        command, executed = (self.normalizer.unnormalize("action", x) for x in (command, executed))
        usable = valid[..., None] & (executed.abs() < ACTION_BOUND * self.config.action_scale)
        return affine_fit_sums(command, executed, usable)

    def _direct_estimate(self, inputs: dict[str, torch.Tensor], memory: torch.Tensor | None) -> torch.Tensor:
        """The ``direct`` fit's estimate ``[k - 1, b]`` in model units, bounded as the calibrated one is."""
        sums = self._direct_sums(inputs)
        if memory is not None:
            sums = sums + memory.to(sums.dtype)
        return self._bounded(solve_affine_fit(sums, torch.full((self.action_dim,), DIRECT_PRIOR, device=sums.device)))

    @torch.no_grad()
    def predict_chunk(self, context: dict[str, torch.Tensor], generator: Generators | None = None) -> torch.Tensor:
        """Sample a chunk ``(B, H, A)`` of model-space commanded actions for a batch of contexts. The noise
        comes from ``generator``: one for the whole batch, a list of one per row, or torch's global one."""
        inputs = self.prepare_context(context)
        direct = self.config.estimator_fit == "direct"
        # The direct fit's memory is in model units: the denoiser's own fit must not read it.
        memory = inputs.pop(FIT_MEMORY, None) if direct else None
        b = inputs["obs_mask"].shape[0]
        ctx = self.denoiser.encode(inputs)
        noise = randn_tensor((b, self.config.horizon, self.action_dim), generator=generator, device=self.device)
        steps = self.config.num_train_timesteps if self.config.sampler == "ddpm" else self.config.num_inference_steps
        x = denoise(self.sampler, lambda x_t, t: self.denoiser(x_t, t.to(self.device), ctx), noise, steps,
                    generator, self.config.ddim_eta)
        chunk = self.normalizer.unnormalize("action", x.float())
        if self.config.compensation == "learned":
            return chunk
        # Certainty equivalence: the command whose estimated execution is the nominal action.
        estimate = self._direct_estimate(inputs, memory) if direct else self._runtime_estimate(ctx.estimate)
        k = 1.0 + estimate[:, None, : self.action_dim]
        b = estimate[:, None, self.action_dim :]
        return (chunk - b) / k.clamp(min=MIN_GAIN)

    @torch.inference_mode()  # the context buffer holds inference tensors (select_action), changed only in this mode
    def reset(self, indices: Sequence[int] | None = None) -> None:
        """Forget the context, the queued actions and the episode seed of all env slots, or of ``indices`` only."""
        if indices is None:
            self._buffer = None
            self._episode_noise.clear()
            return
        for i in indices:
            self._episode_noise.pop(int(i), None)
        if self._buffer is None:
            return
        idx = torch.as_tensor(list(indices), dtype=torch.long)
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= self._buffer.n):
            raise IndexError(f"reset indices {list(indices)} out of range for {self._buffer.n} env slots")
        self._buffer.clear(idx.to(self._buffer.obs_mask.device))

    def seed_episode(self, slot: int, seed: int) -> None:
        """Draw the sampling noise of the episode starting on ``slot`` from its own generator, seeded with
        ``seed``: its chunks then depend on that seed alone, not on the episodes that ran before it or
        beside it (a sweep's other cells, or where a resumed sweep restarted). Cleared by ``reset``."""
        self._episode_noise[slot] = torch.Generator().manual_seed(seed)

    def _obs_tensors(self, obs_batch: dict[str, np.ndarray | torch.Tensor]) -> dict[str, torch.Tensor]:
        keys = self.config.obs_keys
        missing = [k for k in keys if k not in obs_batch]
        if missing:
            raise MissingKeyError(f"observation batch lacks {missing}; it has {sorted(obs_batch)}")
        out = {k: obs_batch[k] if torch.is_tensor(obs_batch[k]) else torch.as_tensor(np.asarray(obs_batch[k]))
               for k in keys}
        n = out[keys[0]].shape[0]
        if "state" in out:
            if out["state"].shape != (n, self.state_dim):
                raise InputError(f"obs 'state' must have shape (N, {self.state_dim}), got {tuple(out['state'].shape)}")
            out["state"] = out["state"].float()
        if "pixels" in out and tuple(out["pixels"].shape) != (n, *self.image_shape):
            raise InputError(f"obs 'pixels' must have shape (N, {self.image_shape}), got {tuple(out['pixels'].shape)}")
        return {k: v.to(self.device) for k, v in out.items()}

    def _row_generators(self, rows: torch.Tensor) -> list[torch.Generator] | None:
        gens = [self._episode_noise.get(int(i)) for i in rows]
        if all(g is None for g in gens):
            return None
        return [torch.default_generator if g is None else g for g in gens]

    def _chunk_length(self, past_action_mask: torch.Tensor) -> torch.Tensor:
        """How many actions of a new chunk to execute: ``n_act``, or ``n_act_warmup`` while the context
        holds fewer than K past actions. Measured on Meta-World pick-place at eps = -0.5 (20 episodes): the
        K = 8 estimator policy given the true dynamics from step 0 succeeded 19 times, given them only
        from its second chunk 10 times; the first chunk, sampled before any transition is seen, ran
        8 steps uncompensated."""
        cfg = self.config
        full = past_action_mask.all(1)
        short = min(cfg.n_act, cfg.n_act_warmup) if cfg.n_act_warmup else cfg.n_act
        return torch.where(full, cfg.n_act, short)

    @torch.inference_mode()  # not no_grad: skipping autograd's version counters saves ~10% of a chunk on a CPU
    def select_action(self, obs_batch: dict[str, np.ndarray | torch.Tensor],
                      generator: torch.Generator | None = None) -> np.ndarray:
        """One env step for N envs: ``{"state": (N, D), ["pixels": (N, H, W, 3)]} -> (N, A)`` commanded actions.

        Env units (the model-space action divided by ``action_scale``), or the model-space action itself
        where ``command_units`` is ``model``. A new chunk is sampled,
        batched, only for the slots whose queue of ``n_act`` actions has run out, with noise from
        ``generator`` if given, else from each slot's episode generator (``seed_episode``), else from
        torch's global one.
        """
        cfg = self.config
        obs = self._obs_tensors(obs_batch)
        n = next(iter(obs.values())).shape[0]
        if self._buffer is None:
            self._buffer = ContextBuffer(n, obs, cfg.obs_steps, cfg.action_tokens, self.action_dim, cfg.n_act,
                                          fit_memory=cfg.estimator_memory == "episode")
        elif self._buffer.n != n:
            raise InputError(f"got {n} observations for {self._buffer.n} env slots; call reset() to change the number")
        buf = self._buffer
        buf.push_obs(obs)
        buf.acted = buf.view()
        need = torch.nonzero(buf.queue_left == 0).flatten()
        if need.numel():
            chunk = self.predict_chunk(buf.context(need), generator if generator is not None else self._row_generators(need))
            buf.queue[need] = chunk[:, : cfg.n_act]
            buf.queue_left[need] = self._chunk_length(buf.action_mask[need])
            buf.queue_pos[need] = 0
        rows = torch.arange(n, device=buf.queue.device)
        action = buf.queue[rows, buf.queue_pos]
        buf.queue_pos += 1
        buf.queue_left -= 1
        if buf.fit_memory is not None:
            # The oldest transition leaves the context with this push: its sums carry on in the fit.
            # Out of place, so that `acted` keeps the memory this step acted with.
            oldest = self.prepare_context(buf.oldest(cfg.transition_steps), pixels=False)
            buf.fit_memory = buf.fit_memory + (self._direct_sums(oldest, oldest=True) if cfg.estimator_fit == "direct"
                                               else self.denoiser.oldest_transition_sums(oldest))
        buf.push_action(action)
        if cfg.command_units == "env":
            action = action / cfg.action_scale
        return action.cpu().numpy().astype(np.float32)
