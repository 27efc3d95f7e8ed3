"""Configuration of the history-conditioned transformer diffusion policy."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from icadapt.errors import InputError

OBS_ENCODERS = ("state", "conv", "resnet18")
SAMPLERS = ("ddim", "ddpm")
HISTORY_ENCODINGS = ("actions", "transitions", "estimator")
COMPENSATIONS = ("learned", "inverse")
ESTIMATORS = ("deepsets", "least-squares")
COMMAND_UNITS = ("env", "model")
ESTIMATOR_MEMORIES = ("window", "episode")
ESTIMATOR_FITS = ("learned", "direct")
# Settings that change only how a trained policy samples and acts, never its weights.
INFERENCE_FIELDS = ("sampler", "num_inference_steps", "ddim_eta", "n_act", "n_act_warmup", "command_units",
                    "estimator_memory", "estimator_fit")


@dataclass(frozen=True)
class PolicyConfig:
    """Everything that fixes the policy's shape and its sampler.

    The context at step t is the observations o[t-K..t] and the commanded
    actions c[t-K..t-1] (K = ``history``); the policy predicts the chunk
    c[t..t+H-1] (H = ``horizon``) and executes its first ``n_act`` actions; while the context
    still holds fewer than K past actions (an episode's first K steps) it executes at most
    ``n_act_warmup`` of them (0: ``n_act``) and replans, so that an estimate of the dynamics made
    from a short history is revised within a few steps rather than trusted for a whole chunk.
    ``drop_past_obs`` keeps only o[t]; ``drop_past_actions`` keeps no action
    token (the paper's §5.2 ablations). ``sampler="ddpm"`` runs all
    ``num_train_timesteps`` steps; ``num_inference_steps`` and ``ddim_eta`` apply to DDIM only.
    ``ddim_eta=1`` adds the DDPM posterior noise on DDIM's coarse grid; ``0`` is deterministic DDIM,
    which cannot undo an early misstep (docs/design-notes.md#ddim-eta).
    ``action_scale`` s: the policy works in units of s x the env's action units
    (see ``icadapt.data.windows`` for the exact semantics). ``command_units`` says what the env
    receives: ``env`` divides each command by s back into the env's units; ``model`` sends it as
    the model made it, s x the demonstrated motion (the paper's §5.4 does not say which it ran, and
    the two readings disagree: docs/results/fig6-pick-place/).

    ``history_encoding`` says how the past reaches the denoiser (docs/self-delusion.md):
    ``actions`` is the paper's recipe, one token per past commanded action;
    ``transitions`` pairs each past command c[t-k] with the state change it
    produced, o[t-k+1] - o[t-k], in one token; ``estimator`` reads the
    transitions with a small permutation-invariant network that predicts the
    dynamics as a per-dimension affine map (trained by an auxiliary loss of
    weight ``theta_loss_weight``) and gives the denoiser only that estimate, so
    the denoiser never sees a raw past command it could copy.
    ``transition_steps`` m: each transition token also sees the next m - 1 state changes after the one
    its command produced, o[t-k+1] - o[t-k], ..., o[t-k+m] - o[t-k+m-1] (masked where not yet
    observed): a position-controlled arm follows its target with a lag, so a command's motion
    shows mostly one step later (docs/design-notes.md#transition-steps).
    ``transition_dims`` are the state entries a transition token shows (empty: all of them); the
    robot's own (``Task.proprio_dims``) are where a command's effect lies, while an object's change
    (a slip, a drop, a push) is evidence of contact, not of the dynamics, and in closed loop takes
    values no demonstration showed.
    ``image_steps`` are how many of the newest observation steps show their image (0: all of them); the
    older ones show the state alone, which is all the estimator reads of them, so that an image policy
    with a long history encodes two frames per sample, as Diffusion Policy does, rather than K + 1.
    ``state_dims`` are the state entries the observation token shows (empty: all of them); beside an
    image, the robot's own, since the pixels show the rest and a privileged object pose would let the
    denoiser ignore them.
    ``image_state_weight`` (image policies beside their state) weighs an auxiliary training loss that
    regresses each encoded frame's whole normalized state, object and goal positions included, from the
    image's features alone: the diffusion loss alone teaches a small encoder to find a few-pixel object
    too slowly (docs/results/fig3-pick-place-pixels/). The state is a target there, never an input: the
    policy still acts on its images and ``state_dims``.
    ``estimator`` (estimator encoding only) is how it reads them: ``deepsets`` pools learned
    per-transition features and maps the pool to the estimate with an MLP; ``least-squares`` reads
    each transition's executed action from its state changes alone (never its command, which the
    read-out could copy) and regresses it on the commands in closed form, a ridge fit of
    ``executed = k c + b`` per action dimension over the valid transitions, so that telling gain
    from bias, which needs the commands to vary, is done by algebra rather than learned.
    ``estimator_memory`` (least-squares only, set at run time) is what that fit reads: ``window``, the K
    transitions of the context, as in training; ``episode``, every transition since the episode began,
    the ones that have left the context kept as the fit's running sums, as online least squares does,
    weighed as K transitions' worth (the estimator's ridge and calibration were fitted at that much). A
    window forgets the motions that told gain from bias once the commands stop varying
    (docs/results/gains-below-one/); an episode's memory cannot follow dynamics that change within it.
    ``estimator_fit`` (least-squares with inverse compensation, set at run time) is how that fit becomes
    the estimate inverted: ``learned``, the ridge fit in normalized units with the ridge learned, through
    the learned map and the calibration trained with it; ``direct``, online least squares on the
    read-out itself, as the ``explicit`` adapter fits its own inverse-dynamics model: in action units,
    with a fixed prior at k = 1, b = 0 (``DIRECT_PRIOR``) and the transitions read at the action bound
    left out (there the simulator clipped the execution), over every transition the memory holds
    (with ``episode`` memory, unscaled). Which serves a run depends on its weights: on the policy's own
    motion one run's learned map misread the gain where its read-out did not, another's corrected a
    read-out that was off (docs/results/gains-below-one/#direct-fit, docs/design-notes.md#direct-fit).
    ``history_dropout`` hides each history token with that probability in training.
    ``compensation="inverse"`` (estimator only) makes the denoiser model the
    *nominal* chunk, the expert's own actions, which no theta disturbs, and
    turns it into commands by inverting the estimated dynamics,
    ``c = (a - b) / k``; ``learned`` has the denoiser output compensated
    commands, as in the paper.
    """

    history: int = 1
    horizon: int = 16
    n_act: int = 8
    n_act_warmup: int = 0
    width: int = 128
    layers: int = 4
    heads: int = 4
    dropout: float = 0.1
    cond_layers: int = 0
    obs_encoder: str = "state"
    pixels_with_state: bool = False
    crop_ratio: float = 0.9
    image_steps: int = 0
    image_state_weight: float = 0.0
    causal: bool = True
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    sampler: str = "ddim"
    ddim_eta: float = 1.0
    drop_past_actions: bool = False
    drop_past_obs: bool = False
    action_scale: float = 1.0
    history_encoding: str = "actions"
    theta_loss_weight: float = 1.0
    history_dropout: float = 0.0
    compensation: str = "learned"
    transition_steps: int = 1
    transition_dims: tuple[int, ...] = ()
    state_dims: tuple[int, ...] = ()
    estimator: str = "deepsets"
    command_units: str = "env"
    estimator_memory: str = "window"
    estimator_fit: str = "learned"

    def __post_init__(self) -> None:
        def need(ok: bool, field: str, expected: str) -> None:
            if not ok:
                raise InputError(f"PolicyConfig.{field} must be {expected}, got {getattr(self, field)!r}")

        need(isinstance(self.history, int) and self.history >= 0, "history", "an int >= 0")
        need(isinstance(self.horizon, int) and self.horizon >= 1, "horizon", "an int >= 1")
        need(isinstance(self.n_act, int) and 1 <= self.n_act <= self.horizon, "n_act",
             f"an int in [1, horizon={self.horizon}]")
        need(isinstance(self.n_act_warmup, int) and 0 <= self.n_act_warmup <= self.horizon, "n_act_warmup",
             f"an int in [0, horizon={self.horizon}] (0: n_act throughout)")
        need(isinstance(self.heads, int) and self.heads >= 1, "heads", "an int >= 1")
        need(isinstance(self.width, int) and self.width >= 1 and self.width % self.heads == 0, "width",
             f"a positive multiple of heads={self.heads}")
        need(isinstance(self.layers, int) and self.layers >= 1, "layers", "an int >= 1")
        need(isinstance(self.cond_layers, int) and self.cond_layers >= 0, "cond_layers", "an int >= 0")
        need(0.0 <= self.dropout < 1.0, "dropout", "in [0, 1)")
        need(self.obs_encoder in OBS_ENCODERS, "obs_encoder", f"one of {OBS_ENCODERS}")
        need(0.0 < self.crop_ratio <= 1.0, "crop_ratio", "in (0, 1]")
        need(isinstance(self.image_steps, int) and self.image_steps >= 0, "image_steps", "an int >= 0 (0: every step)")
        need(self.image_state_weight >= 0.0, "image_state_weight", ">= 0")
        if self.image_state_weight:
            need(self.uses_pixels and self.uses_state, "image_state_weight",
                 "0 unless the policy reads images beside its state (pixels_with_state: the state is the target)")
        need(isinstance(self.num_train_timesteps, int) and self.num_train_timesteps >= 2, "num_train_timesteps",
             "an int >= 2")
        need(
            isinstance(self.num_inference_steps, int) and 1 <= self.num_inference_steps <= self.num_train_timesteps,
            "num_inference_steps",
            f"an int in [1, num_train_timesteps={self.num_train_timesteps}]",
        )
        need(self.sampler in SAMPLERS, "sampler", f"one of {SAMPLERS}")
        need(0.0 <= self.ddim_eta <= 1.0, "ddim_eta", "in [0, 1]")
        need(self.action_scale > 0.0, "action_scale", "> 0")
        need(self.command_units in COMMAND_UNITS, "command_units", f"one of {COMMAND_UNITS}")
        need(self.history_encoding in HISTORY_ENCODINGS, "history_encoding", f"one of {HISTORY_ENCODINGS}")
        need(self.theta_loss_weight >= 0.0, "theta_loss_weight", ">= 0")
        need(0.0 <= self.history_dropout < 1.0, "history_dropout", "in [0, 1)")
        need(self.compensation in COMPENSATIONS, "compensation", f"one of {COMPENSATIONS}")
        need(isinstance(self.transition_steps, int) and self.transition_steps >= 1, "transition_steps", "an int >= 1")
        for dims in ("transition_dims", "state_dims"):
            object.__setattr__(self, dims, tuple(getattr(self, dims)))  # JSON gives a list
            value = getattr(self, dims)
            need(all(isinstance(d, int) and d >= 0 for d in value) and len(set(value)) == len(value), dims,
                 "distinct state indices >= 0")
        need(self.estimator in ESTIMATORS, "estimator", f"one of {ESTIMATORS}")
        if self.estimator != "deepsets":
            need(self.history_encoding == "estimator", "estimator", "'deepsets' unless history_encoding is 'estimator'")
        need(self.estimator_memory in ESTIMATOR_MEMORIES, "estimator_memory", f"one of {ESTIMATOR_MEMORIES}")
        if self.estimator_memory != "window":
            need(self.history_encoding == "estimator" and self.estimator == "least-squares", "estimator_memory",
                 "'window' unless the estimator is least-squares (only a closed-form fit has sums to carry)")
        need(self.estimator_fit in ESTIMATOR_FITS, "estimator_fit", f"one of {ESTIMATOR_FITS}")
        if self.estimator_fit != "learned":
            need(self.history_encoding == "estimator" and self.estimator == "least-squares"
                 and self.compensation == "inverse", "estimator_fit",
                 "'learned' unless the estimator is least-squares with inverse compensation (the direct fit "
                 "is inverted, never shown to the denoiser)")
        if self.compensation == "inverse":
            need(self.history_encoding == "estimator", "compensation", "'learned' unless history_encoding is 'estimator'")
        if self.history_encoding != "actions":
            need(self.history >= 1 and not self.drop_past_obs and not self.drop_past_actions, "history_encoding",
                 "'actions' when history is 0 or past observations/actions are dropped (a transition needs both)")
            need(self.uses_state, "history_encoding", "'actions' for pixel-only policies (transitions are state changes)")

    @property
    def obs_steps(self) -> int:
        """Observation tokens per context: K+1, or 1 with ``drop_past_obs``."""
        return 1 if self.drop_past_obs else self.history + 1

    @property
    def action_tokens(self) -> int:
        """Past commanded-action tokens per context: K, or 0 with ``drop_past_actions``."""
        return 0 if self.drop_past_actions else self.history

    @property
    def uses_pixels(self) -> bool:
        return self.obs_encoder != "state"

    @property
    def uses_state(self) -> bool:
        return self.obs_encoder == "state" or self.pixels_with_state

    @property
    def obs_keys(self) -> list[str]:
        """The observation keys the policy reads, in the order its batches hold them."""
        return (["state"] if self.uses_state else []) + (["pixels"] if self.uses_pixels else [])

    def replace(self, **changes: Any) -> PolicyConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "config") -> PolicyConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"{source}: unknown PolicyConfig keys {unknown}; expected a subset of {sorted(known)}")
        return cls(**data)


# paper: the shape of Diffusion Policy's transformer (DP-T) in the paper's image experiments, a history
# of 2 obs + 1 action.
# cpu: small enough to train in minutes on two cores. Its one self-attention layer over the context
# lets tokens compare an observation change with the action that caused it before the chunk reads
# them, which DP-T's per-token MLP (cond_layers=0) learns much more slowly (docs/design-notes.md#cpu-preset).
PRESETS: dict[str, PolicyConfig] = {
    "paper": PolicyConfig(
        history=1, horizon=16, n_act=8, width=256, layers=8, heads=4, dropout=0.3, obs_encoder="resnet18"
    ),
    "cpu": PolicyConfig(
        history=1, horizon=16, n_act=8, width=128, layers=4, heads=4, dropout=0.1, cond_layers=1,
        obs_encoder="conv",
    ),
}
