"""How well does a policy read the dynamics from its context? Teacher-forced vs closed loop.

For the additive family a policy that has inferred ``eps`` commands the expert's
action plus ``eps``, so its *implied* eps at a step is

    eps_hat = commanded[d] - expert(o)[d]

on the perturbed dimension ``d``, with ``expert(o)`` the scripted expert's clean
action at the same observation. It needs nothing of the policy's internals.

* **Teacher-forced:** the context is a demonstration window re-expressed under a
  sampled eps (exactly what training sees); ``commanded`` is the first action of
  the predicted chunk and ``expert(o)`` the demonstration's own label.
* **Closed loop:** the policy acts in the simulator under a fixed eps; its
  history holds its own commands, and the expert is queried on the same
  observations.

Per step since episode start, across episodes with different eps, we report
the slope of eps_hat on eps, the bias mean(eps_hat - eps), and
R² = 1 - Σ(eps_hat - eps)² / Σ(eps - mean eps)², the share of the variance of
eps that eps_hat predicts (1 is perfect, 0 is no better than a constant, and it
can be negative). A model that reads eps from the causal evidence scores alike
in both modes; a model that learnt a shortcut through its past commands
scores well teacher-forced and badly in closed loop: the gap between the two is
the measure of self-delusion (docs/self-delusion.md).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np
import torch

from icadapt.config import ProbeConfig, probe_dim
from icadapt.data.windows import WindowDataset
from icadapt.device import resolve_device
from icadapt.dynamics import parse_sweep
from icadapt.envpool import Reply
from icadapt.envs import ScriptedExpert, Task, task_as_recorded
from icadapt.errors import InputError
from icadapt.fileio import atomic_path, write_text_atomic
from icadapt.records import EpisodeJob
from icadapt.rollout import rollout

# The gap (teacher-forced R² minus closed-loop R², averaged over the first steps) above which a
# policy is called self-deluded: it reads eps from demonstrations but not from its own history.
DELUSION_GAP = 0.3


class ProbedPolicy(Protocol):
    def reset(self, indices: Sequence[int] | None = None) -> None: ...
    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...
    def predict_chunk(self, context: dict[str, torch.Tensor]) -> torch.Tensor: ...


@dataclass(frozen=True)
class Readout:
    """Per-step statistics of implied vs true eps over ``episodes`` episodes (or windows) per step."""

    steps: tuple[int, ...]
    slope: tuple[float, ...]
    bias: tuple[float, ...]
    r2: tuple[float, ...]
    count: tuple[int, ...]

    def r2_within(self, steps: int) -> float:
        """Mean R² over the steps ``1 .. steps`` (step 0 has no history to read)."""
        values = [r for s, r in zip(self.steps, self.r2) if 1 <= s <= steps]
        return float(np.mean(values)) if values else float("nan")

    def r2_at(self, step: int) -> float:
        return dict(zip(self.steps, self.r2)).get(step, float("nan"))


def readout_stats(true: np.ndarray, implied: np.ndarray) -> tuple[float, float, float]:
    """``(slope, bias, r2)`` of ``implied`` as a prediction of ``true`` (see the module docstring)."""
    true = np.asarray(true, dtype=np.float64)
    implied = np.asarray(implied, dtype=np.float64)
    spread = np.sum((true - true.mean()) ** 2)
    if len(true) < 2 or spread == 0:
        raise InputError("readout statistics need at least two distinct true values")
    slope = float(np.sum((true - true.mean()) * (implied - implied.mean())) / spread)
    bias = float(np.mean(implied - true))
    r2 = float(1.0 - np.sum((implied - true) ** 2) / spread)
    return slope, bias, r2


def _readout(step: np.ndarray, true: np.ndarray, implied: np.ndarray, max_steps: int) -> Readout:
    rows = []
    for s in range(max_steps):
        sel = step == s
        if sel.sum() >= 2 and np.ptp(true[sel]) > 0:
            rows.append((s, *readout_stats(true[sel], implied[sel]), int(sel.sum())))
    if not rows:
        raise InputError("no step had enough samples to compute a read-out")
    return Readout(*(tuple(c) for c in zip(*rows)))


def _ridge(x: np.ndarray, y: np.ndarray, lam: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Ridge regression on standardized features, in its dual form (there are more features than samples)."""
    mean, scale = x.mean(0), x.std(0)
    scale[scale == 0] = 1.0
    xs = (x - mean) / scale
    alpha = np.linalg.solve(xs @ xs.T + lam * len(xs) * np.eye(len(xs)), y - y.mean())
    return mean, scale, xs.T @ alpha, float(y.mean())


def linear_probe(features: np.ndarray, true: np.ndarray, step: np.ndarray, fit: np.ndarray,
                 max_steps: int) -> Readout:
    """How linearly readable eps is from a representation, per step since episode start.

    One ridge map from ``features`` (N, F) to ``true`` (N,) is fitted on the rows where ``fit`` is
    True (whole episodes, all steps pooled; its penalty chosen on a held-out half of those
    episodes' rows) and scored on the other rows only, so the R² is out of sample.
    """
    train, test = np.flatnonzero(fit), np.flatnonzero(~fit)
    if len(train) < 4 or len(test) < 2:
        raise InputError("a linear probe needs fitting and held-out episodes")
    inner_fit, inner_val = train[::2], train[1::2]

    def predict(rows: np.ndarray, on: np.ndarray, lam: float) -> np.ndarray:
        mean, scale, w, bias = _ridge(features[rows], true[rows], lam)
        return ((features[on] - mean) / scale) @ w + bias

    lams = (1e-3, 1e-2, 1e-1, 1.0, 10.0)
    lam = min(lams, key=lambda l: float(np.mean((predict(inner_fit, inner_val, l) - true[inner_val]) ** 2)))
    return _readout(step[test], true[test], predict(train, test, lam), max_steps)


@dataclass(frozen=True)
class TeacherForced:
    """Read-outs of eps on demonstration windows: implied by the commands, and the estimator's own
    (``estimate_dynamics``: -b on the perturbed dimension) for policies that have one."""

    implied: Readout
    estimator: Readout | None = None


def teacher_forced(policy: ProbedPolicy, dataset: WindowDataset, windows_per_step: int, max_steps: int,
                   seed: int = 0) -> TeacherForced:
    """Read-outs on demonstration windows under eps drawn from the dataset's (additive) dynamics."""
    (dim,) = dataset.dynamics.dims
    rng = np.random.default_rng(seed)
    steps_of = dataset.window_steps
    index = np.concatenate([
        rng.choice(np.flatnonzero(steps_of == s), size=windows_per_step) for s in range(max_steps)
        if np.any(steps_of == s)
    ])
    theta = dataset.dynamics.sample(rng, size=len(index))
    batch = dataset.windows(index, theta)
    torch.manual_seed(seed)  # the sampler's noise, so that a rerun repeats the read-out
    with torch.no_grad():
        chunk = policy.predict_chunk(batch)
    eps = theta[:, 0]
    step = batch["step"].numpy()
    label = batch["actions"][:, 0, dim].numpy() - eps  # the target is label + eps
    implied = _readout(step, eps, chunk[:, 0, dim].cpu().numpy() - label, max_steps)
    config = getattr(policy, "config", None)
    if getattr(config, "history_encoding", None) != "estimator":
        return TeacherForced(implied)
    with torch.no_grad():
        own = -policy.estimate_dynamics(batch)[:, chunk.shape[-1] + dim].cpu().numpy() / config.action_scale
    return TeacherForced(implied, _readout(step, eps, own, max_steps))


@dataclass(frozen=True)
class ClosedLoop:
    """Closed-loop read-outs of eps: implied by the commands, the estimator's own (``current_estimate``:
    -b on the perturbed dimension), and a linear probe of the context embedding (``context_embedding``);
    the last two only for policies that have them."""

    implied: Readout
    estimator: Readout | None = None
    embedding: Readout | None = None


class _ClosedLoopRecorder:
    """The probed policy as the rollout's policy (it passes neither `EpisodeSeeded` nor `DynamicsAware` on,
    so that the sampler draws from torch's generator, seeded once, as it did before the probe ran on the
    rollout engine), keeping each call's read-outs, and the rollout's `Recorder`, keeping each stepped
    slot's row of them."""

    def __init__(self, policy: ProbedPolicy, expert: ScriptedExpert, dim: int) -> None:
        self.policy, self.expert, self.dim = policy, expert, dim
        config = getattr(policy, "config", None)
        self.has_estimator = (hasattr(policy, "current_estimate")
                              and getattr(config, "history_encoding", "estimator") == "estimator")
        self.has_embedding = hasattr(policy, "context_embedding") and getattr(config, "history", 0) > 0
        self.scale = getattr(config, "action_scale", 1.0)
        self._call: dict[str, np.ndarray] = {}
        self._eps: dict[int, float] = {}
        self._t: dict[int, int] = {}
        self.rows: dict[str, list[Any]] = {k: [] for k in ("job", "step", "true", "implied", "internal", "embedded")}

    def reset(self, indices: Sequence[int] | None = None) -> None:
        self.policy.reset(indices)

    def select_action(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        commanded = self.policy.select_action(obs)
        reference = self.expert.clean_action(obs)
        self._call = {"implied": commanded[:, self.dim] - reference[:, self.dim]}
        if self.has_estimator:
            self._call["internal"] = -self.policy.current_estimate()[:, commanded.shape[1] + self.dim] / self.scale
        if self.has_embedding:
            self._call["embedded"] = self.policy.context_embedding()
        return commanded

    def on_reset(self, slot: int, job: EpisodeJob, reply: Reply) -> None:
        self._eps[job.index] = reply.theta[0] if reply.theta else float("nan")
        self._t[job.index] = 0

    def on_step(self, slot: int, job: EpisodeJob, action: np.ndarray, reply: Reply) -> None:
        self.rows["job"].append(job.index)
        self.rows["step"].append(self._t[job.index])
        self.rows["true"].append(self._eps[job.index])
        self._t[job.index] += 1
        for key, values in self._call.items():
            self.rows[key].append(values[slot])


def closed_loop(task: Task, policy: ProbedPolicy, expert: ScriptedExpert, grid: str, episodes: int,
                max_steps: int, seed: int = 0) -> ClosedLoop:
    """Read-outs on the policy's own rollouts: ``episodes`` per eps of ``grid`` (fixed additive values).

    All episodes run at once in this process (`icadapt.rollout.rollout`, a slot each) for their first
    ``max_steps`` steps (the read-out concerns the start of an episode); episode k of every cell uses env
    seed ``seed + k``. The linear probe is fitted on the even-numbered episodes of every cell and scored
    on the odd ones.
    """
    cells = parse_sweep(grid)
    dim = probe_dim(cells[0].spec)
    jobs = [EpisodeJob(index=c * episodes + k, seed=seed + k, dynamics=cell, cell=c)
            for c, cell in enumerate(cells) for k in range(episodes)]
    recorder = _ClosedLoopRecorder(policy, expert, dim)
    rollout(task, recorder, jobs, slots=len(jobs), workers=0, recorder=recorder, max_steps=max_steps)
    rows = {k: np.asarray(v) for k, v in recorder.rows.items() if v}
    steps, true = rows["step"], rows["true"]
    estimator = _readout(steps, true, rows["internal"], max_steps) if "internal" in rows else None
    embedding = None
    if "embedded" in rows and episodes >= 2:
        embedding = linear_probe(rows["embedded"], true, steps, rows["job"] % episodes % 2 == 0, max_steps)
    return ClosedLoop(_readout(steps, true, rows["implied"], max_steps), estimator, embedding)


@dataclass(frozen=True)
class ProbeReport:
    """The read-outs of a probe. ``estimator``/``estimator_teacher_forced`` are an estimator policy's own,
    ``embedding`` the linear probe of the context; the gap is taken on the read-out the policy acts on:
    the estimator's own when it has one (its commands also carry the nominal policy's departures from the
    expert, which the action-implied read-out cannot tell from eps), else the one its commands imply."""

    teacher_forced: Readout
    closed_loop: Readout
    estimator: Readout | None = None
    embedding: Readout | None = None
    estimator_teacher_forced: Readout | None = None
    horizon: int = 10

    @property
    def acted_on(self) -> tuple[Readout, Readout]:
        """(teacher-forced, closed-loop) read-outs of the estimate the policy acts on."""
        if self.estimator is not None and self.estimator_teacher_forced is not None:
            return self.estimator_teacher_forced, self.estimator
        return self.teacher_forced, self.closed_loop

    @property
    def gap(self) -> float:
        """Teacher-forced minus closed-loop R² of `acted_on`, averaged over the first ``horizon`` steps."""
        tf, cl = self.acted_on
        return tf.r2_within(self.horizon) - cl.r2_within(self.horizon)

    @property
    def self_deluded(self) -> bool:
        return self.gap > DELUSION_GAP

    def summary(self) -> str:
        tf, cl = self.teacher_forced.r2_within(self.horizon), self.closed_loop.r2_within(self.horizon)
        verdict = "SELF-DELUDED" if self.self_deluded else "consistent"
        at = self.closed_loop.r2_at(self.horizon)
        internal = "" if self.estimator is None else (
            f"; estimator's own read-out in closed loop {self.estimator.r2_within(self.horizon):.2f} "
            f"(step {self.horizon}: {self.estimator.r2_at(self.horizon):.2f})")
        if self.estimator_teacher_forced is not None:
            internal += f", teacher-forced {self.estimator_teacher_forced.r2_within(self.horizon):.2f}"
        if self.embedding is not None:
            internal += f"; linear probe of the context, closed loop {self.embedding.r2_within(self.horizon):.2f}"
        return (f"eps read-out R² over steps 1-{self.horizon}: teacher-forced {tf:.2f}, closed loop {cl:.2f} "
                f"(step {self.horizon}: {at:.2f}), gap {self.gap:.2f} -> {verdict} (threshold {DELUSION_GAP})"
                + internal)

    def to_dict(self) -> dict[str, Any]:
        return {"teacher_forced": asdict(self.teacher_forced), "closed_loop": asdict(self.closed_loop),
                "estimator": None if self.estimator is None else asdict(self.estimator),
                "embedding": None if self.embedding is None else asdict(self.embedding),
                "estimator_teacher_forced": (None if self.estimator_teacher_forced is None
                                             else asdict(self.estimator_teacher_forced)),
                "horizon": self.horizon, "gap": self.gap, "self_deluded": self.self_deluded,
                "closed_loop_r2_at_horizon": self.closed_loop.r2_at(self.horizon)}


def plot_probe(report: ProbeReport, out_png: Path, title: str = "") -> Path:
    """R² and slope of the eps read-out against steps since episode start, both modes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 3.6), dpi=110)
    FigureCanvasAgg(fig)
    for ax, key, label in ((fig.add_subplot(1, 2, 1), "r2", "R² of eps read-out"),
                           (fig.add_subplot(1, 2, 2), "slope", "slope of implied on true eps")):
        curves = [(report.teacher_forced, "teacher-forced", "--"), (report.closed_loop, "closed loop", "-")]
        if report.estimator_teacher_forced is not None:
            curves.append((report.estimator_teacher_forced, "estimator, teacher-forced", (0, (1, 3))))
        if report.estimator is not None:
            curves.append((report.estimator, "estimator, closed loop", ":"))
        if report.embedding is not None:
            curves.append((report.embedding, "linear probe of context, closed loop", "-."))
        for readout, name, style in curves:
            ax.plot(readout.steps, getattr(readout, key), linestyle=style, marker="o", ms=3, label=name)
        ax.axhline(1.0 if key == "slope" else 0.8, color="grey", lw=0.8, ls=":")
        ax.set_xlabel("steps since episode start")
        ax.set_ylabel(label)
        lowest = min(min(getattr(r, key)) for r, _, _ in curves)
        ax.set_ylim(max(-3.0, min(-1.0, lowest - 0.1)), 1.2)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title or report.summary(), fontsize=9)
    fig.tight_layout()
    with atomic_path(out_png, durable=False) as tmp:  # regenerated from probe.json
        fig.savefig(tmp, format="png")
    return out_png


def run_probe(cfg: ProbeConfig) -> ProbeReport:
    from icadapt.data.episodes import read_episodes
    from icadapt.pretrained import open_source

    source = open_source(cfg.run)
    run_cfg = source.config
    data = cfg.data or Path(run_cfg.require("data", "pass --data, the demonstrations to probe on"))
    run_cfg.require("train_dynamics", "the probe reads the dynamics the run was trained under")
    dynamics = run_cfg.train_dynamics
    # As icadapt eval does: the task as the run's data was recorded (a pixel policy, its camera).
    task = task_as_recorded(cfg.task, cfg.obs_mode, run_cfg.shapes.task_settings, cfg.task_options)
    policy = source.load(device=resolve_device(cfg.device))
    probe_dim(dynamics.spec)
    pc = policy.config
    dataset = WindowDataset(read_episodes(data, obs_keys=pc.obs_keys), dynamics, pc.history, pc.horizon,
                            pc.obs_keys, pc.drop_past_actions, pc.drop_past_obs, pc.action_scale)
    tf = teacher_forced(policy, dataset, cfg.windows, cfg.steps, cfg.seed)
    cl = closed_loop(task, policy, task.make_expert(), cfg.grid, cfg.episodes, cfg.steps, cfg.seed)
    report = ProbeReport(tf.implied, cl.implied, cl.estimator, cl.embedding, tf.estimator)
    out = Path(cfg.out) if cfg.out is not None else Path(cfg.run) / "probe"
    out.mkdir(parents=True, exist_ok=True)
    record = {**report.to_dict(), "run": str(cfg.run), "task": cfg.task, "task_settings": task.settings(),
              "grid": cfg.grid, "episodes": cfg.episodes, "windows": cfg.windows, "seed": cfg.seed}
    write_text_atomic(out / "probe.json", json.dumps(record, indent=2))
    plot_probe(report, out / "probe.png", title=f"{Path(cfg.run).name}: {report.summary()}")
    return report
