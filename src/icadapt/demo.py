"""``make demo``: a policy adapting in context where a reactive one fails, end to end on Meta-World.

Stages, each reused when rerun (``fresh=True`` starts over):

1. collect scripted pick-place demonstrations, executed with action noise (DART-style, labels clean);
2. train the in-context policy and the reactive baseline (K = 0) under the same randomization;
3. sweep both over fixed additive x biases;
4. write ``report.md``: the paper-style plot, a table per policy, RED, and rollout videos.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from icadapt.data.collect import CollectConfig, collect
from icadapt.dynamics import parse_dynamics
from icadapt.envs import make_task
from icadapt.evaluate import PolicySpec, record_videos
from icadapt.plots import Curve, plot_success_curves
from icadapt.sweep import LocalExecutor, SweepResult, SweepSpec, run_sweep
from icadapt.train import TrainConfig, train

TASK = "metaworld/pick-place-v3"
TRAIN_DYNAMICS = "additive:x:U(-0.5,0.5)"


@dataclass(frozen=True)
class DemoProfile:
    episodes: int
    steps: int
    grid: str
    eval_episodes: int
    video_eps: float | None


PROFILES = {
    "default": DemoProfile(episodes=60, steps=2000, grid="additive:x:-1.0..1.0:9", eval_episodes=10, video_eps=0.4),
    # CI: the same code path on a budget of seconds; its numbers mean nothing.
    "smoke": DemoProfile(episodes=4, steps=20, grid="additive:x:-0.5..0.5:3", eval_episodes=1, video_eps=None),
}


@dataclass(frozen=True)
class DemoConfig:
    out: Path = field(default=Path("demo_output"), metadata={"help": "output directory"})
    profile: str = field(default="default", metadata={"help": f"budget, one of {sorted(PROFILES)}"})
    fresh: bool = field(default=False, metadata={"help": "start over instead of reusing finished stages"})
    progress: bool = field(default=True, metadata={"help": "show progress bars"})

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"--profile must be one of {sorted(PROFILES)}, got {self.profile!r}")


def _policies(out: Path, data: Path, steps: int) -> dict[str, TrainConfig]:
    common = TrainConfig(data=str(data), out=str(out / "runs"), preset="cpu", train_dynamics=TRAIN_DYNAMICS, steps=steps,
                         obs_encoder="state", checkpoint_every=max(steps // 4, 1), log_every=max(steps // 50, 1))
    return {
        "in-context (K=8, estimator + inverse)": replace(common, out=str(out / "runs" / "in-context"), history=8,
                                                         history_encoding="estimator", compensation="inverse"),
        "reactive (K=0)": replace(common, out=str(out / "runs" / "reactive"), history=0),
    }


def _train_or_reuse(cfg: TrainConfig) -> Path:
    from icadapt.checkpoint import latest_checkpoint

    run = Path(cfg.out)
    last = latest_checkpoint(run) if run.exists() else None
    if last is not None and last.name == f"step_{cfg.steps:08d}":
        return run
    return train(replace(cfg, resume=run.exists()))


def _markdown_table(result: SweepResult) -> list[str]:
    lines = ["| eps | success | 95% CI |", "| --- | --- | --- |"]
    for cell in result.cells:
        rate = cell.success
        lo, hi = rate.interval
        lines.append(f"| {cell.value:+.2f} | {rate.successes}/{rate.episodes} ({100 * rate.rate:.0f}%) "
                     f"| [{100 * lo:.0f}, {100 * hi:.0f}] |")
    return lines


def run_demo(cfg: DemoConfig) -> Path:
    profile = PROFILES[cfg.profile]
    out = Path(cfg.out)
    if cfg.fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()

    data = out / "demos.hdf5"
    if not data.exists():
        print(collect(CollectConfig(task=TASK, out=data, episodes=profile.episodes, noise=0.3, seed=1000,
                                    drop_noops=False, progress=cfg.progress)))

    task = make_task(TASK)
    results: dict[str, SweepResult] = {}
    for label, train_cfg in _policies(out, data, profile.steps).items():
        run = _train_or_reuse(train_cfg)
        spec = SweepSpec(task=task, policy=PolicySpec(str(run)), grid=profile.grid, episodes=profile.eval_episodes)
        results[label] = run_sweep(spec, out / "sweeps" / run.name, executor=LocalExecutor(workers=0, slots=4),
                                   progress=cfg.progress, print_results=False)

    delta = parse_dynamics(TRAIN_DYNAMICS).high
    curves = [Curve(label, tuple(c.value for c in r.cells), tuple(c.success.successes for c in r.cells),
                    tuple(c.success.episodes for c in r.cells), delta) for label, r in results.items()]
    plot = plot_success_curves(curves, out / "success_curve.png", title=f"{TASK}: in-context vs reactive",
                               shade_delta=delta)

    videos: list[Path] = []
    if profile.video_eps is not None:
        bias = parse_dynamics(f"additive:x:={profile.video_eps}")
        for label, r in results.items():
            videos += record_videos(task, r.spec.policy, bias, 1, out / "videos" / Path(r.spec.policy.source).name,
                                    workers=0)

    lines = [f"# icadapt demo: {TASK}", "",
             f"Profile `{cfg.profile}`: {profile.episodes} noisy-execution demonstrations, {profile.steps} training "
             f"steps per policy, training dynamics `{TRAIN_DYNAMICS}`, {profile.eval_episodes} episodes per cell "
             f"(episode k uses seed k in every cell). Wall time {time.perf_counter() - start:.0f} s.", "",
             f"![success vs eps]({plot.name})", ""]
    for label, r in results.items():
        red = "n/a" if r.red is None else (f"{100 * r.red.negative.red:.0f}% / {100 * r.red.positive.red:.0f}% "
                                           f"(in-distribution mean {100 * r.red.s_in:.0f}%)")
        lines += [f"## {label}", "", f"RED (negative / positive side): {red}", "", *_markdown_table(r), ""]
    if videos:
        lines += ["## Videos at eps = %+.1f" % profile.video_eps, ""] + [f"- [{v.parent.name}]({v.relative_to(out)})" for v in videos]
    report = out / "report.md"
    tmp = report.with_name(".report.md.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(report)

    print(f"\nsummary ({TASK}, {profile.eval_episodes} episodes per cell):")
    widths = [len(label) + 4 for label in results]
    print("eps".rjust(7) + "".join(label.rjust(w) for label, w in zip(results, widths)))
    for i, cell in enumerate(next(iter(results.values())).cells):
        row = f"{cell.value:+7.2f}"
        for r, w in zip(results.values(), widths):
            rate = r.cells[i].success
            row += f"{rate.successes}/{rate.episodes} ({100 * rate.rate:.0f}%)".rjust(w)
        print(row)
    print(f"report: {report}")
    return report
