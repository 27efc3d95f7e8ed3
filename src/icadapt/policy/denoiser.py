"""The transformer denoiser: a noisy action chunk attends to the context tokens.

Conditioning tokens (the decoder's memory), in order:
  * one diffusion-step token: sinusoidal embedding + MLP;
  * one token per observation step o[t-k] (``ObsEncoder``);
  * one token per past commanded action c[t-k], through its own projector
    (the paper's "dedicated projector").
Each context token also gets a learned embedding of its kind (step / obs /
action) and of how many steps back it lies, added before the per-token MLP (as
in DP-T with ``n_cond_layers=0``) so that the MLP can give o[t] and o[t-1]
different signs and let attention read a difference. ``cond_layers > 0``
replaces that MLP by a self-attention encoder over the context tokens.

The H action tokens (a Linear of the noisy chunk + a learned position
embedding) go through an ``nn.TransformerDecoder`` (pre-norm, GELU, FF 4x),
optionally causal among themselves. Every context token lies at or before the
chunk's first step, so no memory mask is needed: DP-T's memory mask only hides
future observations, and there are none here. History slots before the
episode began are hidden with a key-padding mask; the step token never is, so
no row of attention is ever empty.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn

from icadapt.errors import InputError
from icadapt.policy.config import PolicyConfig
from icadapt.policy.encoders import ObsEncoder

KIND_STEP, KIND_OBS, KIND_ACTION = 0, 1, 2


class Context(NamedTuple):
    """The encoded context: tokens ``(B, S, W)``, padding mask ``(B, S)`` (True = hidden), and, for the
    ``estimator`` history encoding, the predicted dynamics ``(B, 2A)`` as ``[k - 1, b]`` (else None); for
    the least-squares estimator also the executed action it read from each transition ``(B, K, A)``, in
    normalized action units; with ``image_state_weight``, the normalized state read from the image of each of
    the newest steps that show theirs ``(B, T', D)``."""

    tokens: torch.Tensor
    pad: torch.Tensor
    estimate: torch.Tensor | None = None
    executed: torch.Tensor | None = None
    image_state: torch.Tensor | None = None


def transition_mask(batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """``(B, K)``: which past-action slots hold a transition, a real past command with both observations
    around it (``past_action_mask``, ``obs_mask``)."""
    obs_mask = batch["obs_mask"].bool()
    return batch["past_action_mask"].bool() & obs_mask[:, 1:] & obs_mask[:, :-1]


# The batch key of a context's fit memory: the least-squares estimator's sums over the transitions that have
# left the context since the episode began (`DiffusionPolicy` keeps it where ``estimator_memory`` is
# ``episode``), ``(B, 5, A)`` as ``affine_fit_sums`` gives them.
FIT_MEMORY = "fit_memory"


def affine_fit_sums(command: torch.Tensor, executed: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The sufficient statistics of ``ridge_affine_fit`` over the valid transitions, ``(B, 5, A)``: the count,
    the sums of the command, of its square, of the residual ``executed - command`` and of command x residual.
    ``valid`` is ``(B, K)``, or ``(B, K, A)`` to leave a transition out of some dimensions' fits only.
    Sums of disjoint sets of transitions add."""
    v = (valid[..., None] if valid.dim() == 2 else valid).to(command.dtype)
    c, r = command * v, (executed - command) * v  # regress the residual over k = 1 on the command
    count = v.sum(1).expand(c.shape[0], c.shape[2])
    return torch.stack([count, c.sum(1), (c * c).sum(1), r.sum(1), (c * r).sum(1)], dim=1)


def ridge_affine_fit(command: torch.Tensor, executed: torch.Tensor, valid: torch.Tensor,
                     ridge: torch.Tensor, memory: torch.Tensor | None = None,
                     evidence: float | None = None) -> torch.Tensor:
    """Per dimension, the ``(k - 1, b)`` minimizing ``sum_i (executed_i - k c_i - b)^2 + ridge ((k - 1)^2 + b^2)``
    over the valid transitions: ``command``, ``executed`` ``(B, K, A)``, ``valid`` as `affine_fit_sums`, ``ridge`` ``(A,)``
    > 0, and over those ``memory`` (``affine_fit_sums`` of earlier transitions) sums up. ``evidence`` scales
    the sums down to at most that many transitions' worth: the fit keeps their spread of commands, and the
    ridge weighs as much against them as it did against a window of that length. Returns ``(B, 2A)`` as
    ``[k - 1, b]``; with no transition at all, the prior ``[0, 0]``."""
    sums = affine_fit_sums(command, executed, valid)
    if memory is not None:
        sums = sums + memory.to(sums.dtype)
    if evidence is not None:
        sums = sums * (evidence / sums[:, :1].clamp(min=evidence))
    return solve_affine_fit(sums, ridge)


def solve_affine_fit(sums: torch.Tensor, ridge: torch.Tensor) -> torch.Tensor:
    """``ridge_affine_fit`` from its sums ``(B, 5, A)`` (`affine_fit_sums`): ``(B, 2A)`` as ``[k - 1, b]``."""
    n, sc, scc, sr, scr = sums.unbind(1)
    # det >= ridge^2 > 0 (Cauchy-Schwarz: n * scc >= sc^2), so the 2x2 solve is always defined.
    det = (scc + ridge) * (n + ridge) - sc * sc
    gain = ((n + ridge) * scr - sc * sr) / det
    bias = ((scc + ridge) * sr - sc * scr) / det
    return torch.cat([gain, bias], dim=-1)


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        exponent = torch.arange(half, device=t.device, dtype=torch.float32) / max(half - 1, 1)
        freqs = torch.exp(-math.log(10000.0) * exponent)
        args = t.float()[:, None] * freqs[None]
        return torch.cat([args.sin(), args.cos()], dim=-1)


def _mlp(d_in: int, width: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.GELU(), nn.Linear(hidden, width))


class Denoiser(nn.Module):
    """``forward(noisy (B,H,A), step (B,), context) -> predicted noise (B,H,A)``; ``encode(batch) -> context``."""

    def __init__(self, config: PolicyConfig, action_dim: int, state_dim: int | None,
                 image_shape: tuple[int, int, int] | None) -> None:
        super().__init__()
        self.config = config
        w = config.width
        self.obs_encoder = ObsEncoder(config, state_dim, image_shape)
        self.step_emb = nn.Sequential(SinusoidalEmbedding(w), _mlp(w, w, 4 * w))
        enc = config.history_encoding
        if enc == "actions":
            self.action_proj = _mlp(action_dim, w, w)
        else:
            if any(d >= state_dim for d in config.transition_dims):
                raise InputError(f"transition_dims {config.transition_dims} index past the state's {state_dim} entries")
            m, shown = config.transition_steps, len(config.transition_dims) or state_dim
            transition_dim = action_dim + m * shown + (m - 1)  # command, m state changes, m - 1 "seen" flags
        if enc == "transitions":
            self.transition_proj = _mlp(transition_dim, w, w)
        elif enc == "estimator" and config.estimator == "least-squares":
            # Each transition's executed action, read from its state changes and flags alone, then
            # `ridge_affine_fit` on the commands (learned ridge per dimension); a linear map from the fit's
            # normalized units to the estimate's, identity at start.
            self.estimator_in = _mlp(transition_dim - action_dim, w, w)
            self.estimator_readout = nn.Linear(w, action_dim)
            self.estimator_ridge = nn.Parameter(torch.zeros(action_dim))
            self.estimator_units = nn.Linear(2 * action_dim, 2 * action_dim)
            if config.compensation == "learned":
                self.estimate_proj = _mlp(2 * action_dim + 1, w, w)
        elif enc == "estimator":
            # DeepSets over transitions: per-transition features, their weighted mean (learned weights,
            # so a transition that says little about the dynamics, such as a blocked or motionless step,
            # can count less; a learned prior when there is no transition yet), then a head to the
            # per-dimension affine map, told how much of the history backed it. The denoiser sees only
            # that estimate.
            self.estimator_in = _mlp(transition_dim, w, w)
            self.estimator_weight = nn.Linear(w, 1)
            self.estimator_prior = nn.Parameter(torch.zeros(w))
            self.estimator_head = _mlp(w + 1, 2 * action_dim, w)
            if config.compensation == "learned":
                self.estimate_proj = _mlp(2 * action_dim + 1, w, w)
        self.kind_emb = nn.Embedding(3, w)
        self.offset_emb = nn.Embedding(config.history + 1, w)
        if config.cond_layers == 0:
            self.cond_mlp = _mlp(w, w, 4 * w)
            self.cond_encoder = None
        else:
            self.cond_mlp = None
            enc_layer = nn.TransformerEncoderLayer(
                w, config.heads, 4 * w, config.dropout, activation="gelu", batch_first=True, norm_first=True
            )
            self.cond_encoder = nn.TransformerEncoder(enc_layer, config.cond_layers, enable_nested_tensor=False)
        self.in_proj = nn.Linear(action_dim, w)
        self.pos_emb = nn.Parameter(torch.zeros(1, config.horizon, w))
        dec_layer = nn.TransformerDecoderLayer(
            w, config.heads, 4 * w, config.dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.decoder = nn.TransformerDecoder(dec_layer, config.layers)
        self.ln_out = nn.LayerNorm(w)
        self.head = nn.Linear(w, action_dim)
        if config.causal:
            mask = nn.Transformer.generate_square_subsequent_mask(config.horizon)
            self.register_buffer("causal_mask", mask, persistent=False)
        else:
            self.causal_mask = None
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, (nn.Linear, nn.Embedding)):
                nn.init.normal_(m.weight, 0.0, 0.02)
                if isinstance(m, nn.Linear) and m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.MultiheadAttention):
                nn.init.normal_(m.in_proj_weight, 0.0, 0.02)
                nn.init.zeros_(m.in_proj_bias)
        nn.init.normal_(self.pos_emb, 0.0, 0.02)
        if hasattr(self, "estimator_units"):
            nn.init.eye_(self.estimator_units.weight)
            nn.init.zeros_(self.estimator_units.bias)

    def _tag(self, tokens: torch.Tensor, kind: int, offsets: torch.Tensor) -> torch.Tensor:
        kinds = torch.full_like(offsets, kind)
        return tokens + self.kind_emb(kinds) + self.offset_emb(offsets)

    def encode(self, batch: dict[str, torch.Tensor]) -> Context:
        """Context tokens ``(B, S, W)`` and their padding mask ``(B, S)`` (True = hidden), step token excluded.

        ``batch`` holds normalized ``state`` and/or ``pixels`` (B, obs_steps, ...), ``obs_mask``
        (B, obs_steps) and normalized ``past_actions`` (B, action_tokens, A) with ``past_action_mask``;
        for the ``transitions`` and ``estimator`` encodings also ``state_delta`` (B, K, D), the
        normalized change o[t-K+j+1] - o[t-K+j] that past action j produced. Masks are True where a
        slot holds real data. Computed once per chunk and reused at every denoising step.
        """
        cfg = self.config
        obs_tok, image_state = self.obs_encoder(batch)
        n_obs = obs_tok.shape[1]
        if n_obs != cfg.obs_steps:
            raise InputError(f"context has {n_obs} observation steps, the policy expects {cfg.obs_steps}")
        dev = obs_tok.device
        # Obs slot j of n_obs lies n_obs-1-j steps back; past action slot j of K lies K-j steps back.
        obs_off = torch.arange(n_obs - 1, -1, -1, device=dev).expand(obs_tok.shape[0], -1)
        tokens = [self._tag(obs_tok, KIND_OBS, obs_off)]
        masks = [batch["obs_mask"]]
        n_act = cfg.action_tokens
        estimate = executed = None
        if n_act:
            past = batch["past_actions"]
            if past.shape[1] != n_act:
                raise InputError(f"context has {past.shape[1]} past actions, the policy expects {n_act}")
            act_off = torch.arange(n_act, 0, -1, device=dev).expand(past.shape[0], -1)
            if cfg.history_encoding == "actions":
                tokens.append(self._tag(self.action_proj(past), KIND_ACTION, act_off))
                masks.append(batch["past_action_mask"])
            else:
                pairs, valid = self._transitions(batch)
                if cfg.history_encoding == "transitions":
                    tokens.append(self._tag(self.transition_proj(pairs), KIND_ACTION, act_off))
                    masks.append(valid)
                else:
                    estimate, support, executed = self._estimate(pairs, valid, batch.get(FIT_MEMORY))
                    if cfg.compensation == "learned":
                        # Detached: the denoiser's loss must not turn the estimate into a channel for raw commands.
                        tok = self.estimate_proj(torch.cat([estimate.detach(), support], dim=-1))[:, None]
                        tokens.append(self._tag(tok, KIND_ACTION, torch.ones_like(act_off[:, :1])))
                        masks.append(torch.ones_like(valid[:, :1]))
        tokens = torch.cat(tokens, dim=1)
        pad = ~torch.cat(masks, dim=1).bool()
        if self.cond_mlp is not None:
            tokens = self.cond_mlp(tokens)
        return Context(tokens, pad, estimate, executed, image_state)

    def estimator_parameters(self) -> list[nn.Parameter]:
        """The in-context estimator's own parameters, which only its auxiliary loss trains (the denoiser
        sees a detached estimate); empty unless ``history_encoding='estimator'``."""
        return [p for name, p in self.named_parameters() if name.startswith("estimator_")]

    def estimate(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The ``estimator`` encoding's read-out ``(B, 2A)`` alone, from ``past_actions``, ``past_action_mask``,
        ``obs_mask``, ``state_delta`` and any ``FIT_MEMORY``: no observation is encoded (no image, however
        large the batch)."""
        return self._estimate(*self._transitions(batch), batch.get(FIT_MEMORY))[0]

    def oldest_transition_sums(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """``(B, 5, A)``: the least-squares estimator's ``affine_fit_sums`` of the oldest transition of each
        context (zero where that slot holds none), the one the next step's context no longer holds."""
        return affine_fit_sums(*self.read_transitions(batch, oldest=True))

    def read_transitions(self, batch: dict[str, torch.Tensor], oldest: bool = False,
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The least-squares estimator's evidence: each transition's command and the executed action its read-out
        finds, ``(B, K, A)`` in normalized action units, and which slots hold a transition ``(B, K)``; with
        ``oldest``, the oldest transition's alone (K = 1)."""
        pairs, valid = self._transitions(batch)
        if oldest:
            pairs, valid = pairs[:, :1], valid[:, :1]
        return pairs[..., : self.estimator_readout.out_features].float(), self.read_executed(pairs), valid

    def read_executed(self, pairs: torch.Tensor) -> torch.Tensor:
        """The least-squares estimator's read-out of each transition's executed action ``(B, K, A)``, from its
        state changes and flags alone (never its command)."""
        return self.estimator_readout(self.estimator_in(pairs[..., self.estimator_readout.out_features:])).float()

    def fit_ridge(self) -> torch.Tensor:
        """The least-squares fit's learned ridge per action dimension ``(A,)``, > 0."""
        return nn.functional.softplus(self.estimator_ridge.float()) + 1e-3

    def _estimate(self, pairs: torch.Tensor, valid: torch.Tensor, memory: torch.Tensor | None = None,
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(read-out ``(B, 2A)``, share of the K slots holding a real transition ``(B, 1)``, and for the
        least-squares estimator each transition's executed action as it read it ``(B, K, A)``, else None).
        ``memory``: the least-squares fit's sums over transitions older than the context (`FIT_MEMORY`), read
        as K transitions' worth of evidence, as much as a window held in training: the read-out's units and
        its calibration were fitted to the shrinkage of the ridge at that much (docs/results/gains-below-one/)."""
        support = valid.float().sum(1, keepdim=True) / valid.shape[1]
        if self.config.estimator == "least-squares":
            a = self.estimator_readout.out_features
            executed = self.read_executed(pairs)
            evidence = None if memory is None else float(self.config.history)
            fit = ridge_affine_fit(pairs[..., :a].float(), executed, valid, self.fit_ridge(), memory, evidence)
            return self.estimator_units(fit), support, executed
        feats = self.estimator_in(pairs)
        logits = self.estimator_weight(feats).squeeze(-1).float().masked_fill(~valid, float("-inf"))
        count = valid.float().sum(1, keepdim=True)
        weight = torch.softmax(torch.where(count > 0, logits, torch.zeros_like(logits)), dim=1)
        # The learned prior stands in only when there is no transition, so it does not
        # shrink an estimate that has evidence behind it.
        pooled = torch.where(count > 0, (feats * weight[..., None].to(feats.dtype)).sum(1),
                             self.estimator_prior.expand(count.shape[0], -1))
        return self.estimator_head(torch.cat([pooled, support], dim=-1)), support, None

    def _transitions(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, K, A + m*D + m-1)`` transitions and their mask ``(B, K)`` (a real past command with both
        observations around it): past command j, the change it produced in the shown state entries, the
        next m - 1 changes (zero where not observed yet, which the flags say): ``PolicyConfig.transition_steps``
        / ``_dims``."""
        valid = transition_mask(batch)
        past, delta = batch["past_actions"], batch["state_delta"]
        if self.config.transition_dims:
            delta = delta[..., list(self.config.transition_dims)]
        parts, flags = [past, delta], []
        for s in range(1, self.config.transition_steps):
            later = torch.zeros_like(delta)
            seen = torch.zeros_like(valid)
            later[:, :-s], seen[:, :-s] = delta[:, s:], valid[:, :-s] & valid[:, s:]
            parts.append(later * seen[..., None])
            flags.append(seen[..., None].to(delta.dtype))
        return torch.cat(parts + flags, dim=-1), valid

    def memory(self, step: torch.Tensor, context: Context) -> tuple[torch.Tensor, torch.Tensor]:
        """What the action tokens attend to at diffusion step ``step``: ``(B, 1 + S, W)`` and its padding mask."""
        tokens, pad = context.tokens, context.pad
        b = tokens.shape[0]
        step_tok = self.step_emb(step.expand(b) if step.dim() == 0 else step)[:, None]
        step_tok = self._tag(step_tok, KIND_STEP, torch.zeros(b, 1, dtype=torch.long, device=tokens.device))
        pad = torch.cat([torch.zeros(b, 1, dtype=torch.bool, device=pad.device), pad], dim=1)
        if self.cond_mlp is not None:
            return torch.cat([self.cond_mlp(step_tok), tokens], dim=1), pad
        return self.cond_encoder(torch.cat([step_tok, tokens], dim=1), src_key_padding_mask=pad), pad

    def forward(self, noisy: torch.Tensor, step: torch.Tensor,
                context: Context) -> torch.Tensor:
        memory, pad = self.memory(step, context)
        x = self.in_proj(noisy) + self.pos_emb[:, : noisy.shape[1]]
        x = self.decoder(
            x, memory, tgt_mask=self.causal_mask, tgt_is_causal=self.causal_mask is not None,
            memory_key_padding_mask=pad,
        )
        return self.head(self.ln_out(x))
