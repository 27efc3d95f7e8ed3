"""``make demo``: a policy adapting in context where a reactive one fails, end to end on Meta-World.

Stages, each reused when rerun (``fresh=True`` starts over):

1. collect scripted pick-place demonstrations, executed with action noise (DART-style, labels clean);
2. train the in-context policy and the reactive baseline (K = 0) under the same randomization, side by
   side in two processes that split the cores between them;
3. sweep both over fixed additive x biases;
4. write ``report.md`` with `icadapt.report` over the sweeps (the paper-style plot, every cell with its
   interval, RED), headed by the demo's budget and followed by rollout videos.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import time
from dataclasses import replace
from pathlib import Path

import torch

from icadapt.config import PROFILES, DemoConfig, DemoProfile
from icadapt.data.collect import CollectConfig, collect
from icadapt.dynamics import parse_dynamics
from icadapt.envs import make_task
from icadapt.evaluate import PolicySpec, record_videos
from icadapt.progress import progress_bar
from icadapt.report import ReportConfig, write_report
from icadapt.sweep import LocalExecutor, SweepResult, SweepSpec, run_sweep
from icadapt.policy import PolicyConfig
from icadapt.training import LOG_FILE, TrainConfig, resolve_policy_config, train_or_reuse

TASK = "metaworld/pick-place-v3"
TRAIN_DYNAMICS = "additive:x:U(-0.5,0.5)"


def _policies(out: Path, data: Path, profile: DemoProfile) -> dict[str, TrainConfig]:
    """The two runs by name, which also names their run and sweep directories and the report's rows."""
    steps = profile.steps
    common = TrainConfig(data=str(data), out=str(out / "runs"), preset="cpu", train_dynamics=TRAIN_DYNAMICS,
                         steps=steps, batch_size=profile.batch_size, obs_encoder="state",
                         estimator_lr_scale=profile.estimator_lr_scale, checkpoint_every=max(steps // 4, 1),
                         log_every=max(steps // 50, 1), progress=False)
    return {
        "in-context": replace(common, out=str(out / "runs" / "in-context")),  # TrainConfig's defaults: icadapt's design
        "reactive": replace(common, out=str(out / "runs" / "reactive"), history=0),
    }


def _design(cfg: TrainConfig) -> str:
    """``K=8, estimator + inverse``: what sets a run's policy apart (with K = 0 there is no history to encode)."""
    return f"K={cfg.history}, {cfg.history_encoding} + {cfg.compensation}" if cfg.history else "K=0"


def _train_one(cfg: TrainConfig, policy_cfg: PolicyConfig, threads: int) -> str:
    torch.set_num_threads(threads)
    return train_or_reuse(cfg, policy_cfg)


def _logged_step(run: Path) -> int:
    """The last step ``run``'s log.jsonl records (0 before its first line)."""
    try:
        lines = (run / LOG_FILE).read_text().splitlines()
    except FileNotFoundError:
        return 0
    return json.loads(lines[-1])["step"] if lines else 0


def _train_side_by_side(runs: dict[str, tuple[TrainConfig, PolicyConfig]], progress: bool) -> None:
    """Train (or reuse) every run at once, one process each, the cores split between them.

    The small transformer's steps are too small to keep two threads busy: on 2 cores, one thread
    each, the demo's two 3000-step runs side by side took 9.1-11.3 min, one after the other 14.6.
    One bar follows both through their logs. A run that fails stops the others at once (leaving
    the last checkpoint each wrote; a rerun resumes from it) and raises its error.
    """
    threads = max(1, len(os.sched_getaffinity(0)) // len(runs))
    # A Pool, not a ProcessPoolExecutor: leaving its block on an error terminates the workers still training.
    with multiprocessing.get_context("spawn").Pool(len(runs)) as pool:
        pending = {name: pool.apply_async(_train_one, (c, p, threads)) for name, (c, p) in runs.items()}
        with progress_bar(total=sum(c.steps for c, _ in runs.values()), desc=f"train {' + '.join(runs)}",
                  disable=not progress) as bar:
            while not all(r.ready() for r in pending.values()):
                for name, r in pending.items():
                    if r.ready() and not r.successful():
                        print(f"train {name}: failed, stopping the others")
                        r.get()  # raises the run's own error, its traceback attached
                time.sleep(2)
                bar.update(sum(_logged_step(Path(c.out)) for c, _ in runs.values()) - bar.n)
            bar.update(bar.total - bar.n)
        for name, r in pending.items():
            print(f"train {name}: {r.get()} -> {runs[name][0].out}")
        # Let the workers exit by themselves: terminated (as leaving the block does), one still shutting down
        # skips its exit handlers, and the semaphore tqdm made in it leaks (resource_tracker warns at exit).
        pool.close()
        pool.join()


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
    policies = _policies(out, data, profile)
    resolved = {name: resolve_policy_config(c, False, proprio_dims=task.proprio_dims) for name, c in policies.items()}
    _train_side_by_side({name: (c, resolved[name]) for name, c in policies.items()}, cfg.progress)
    results: dict[str, SweepResult] = {}
    for name, train_cfg in policies.items():
        spec = SweepSpec(task=task, policy=PolicySpec.of_run(train_cfg.out, resolved[name]), grid=profile.grid,
                         episodes=profile.eval_episodes)
        results[name] = run_sweep(spec, out / "sweeps" / name, executor=LocalExecutor(workers=0, slots=4),
                                  progress=cfg.progress, print_results=False)

    sections: list[str] = []
    if profile.video_eps is not None:
        bias = parse_dynamics(f"additive:x:={profile.video_eps}")
        videos = [video for name, r in results.items()
                  for video in record_videos(task, r.spec.policy, bias, 1, out / "videos" / name, workers=0)]
        sections.append(f"## Videos at eps = {profile.video_eps:+.1f}\n\n"
                        + "\n".join(f"- [{v.parent.name}]({v.relative_to(out)})" for v in videos))

    budget = (f"Profile `{cfg.profile}`: {profile.episodes} noisy-execution demonstrations, {profile.steps} training "
              f"steps at batch {profile.batch_size} per policy, training dynamics `{TRAIN_DYNAMICS}`, "
              f"{profile.eval_episodes} episodes per cell. "
              f"Wall time {time.perf_counter() - start:.0f} s.")
    designs = "\n".join(f"- `{name}`: {_design(c)}" for name, c in policies.items())
    report = write_report(ReportConfig(dir=out / "sweeps", title=f"icadapt demo: {TASK}, in-context vs reactive",
                                       out=out / "report.md", preamble=(budget, designs), sections=tuple(sections)))

    print(f"\nsummary ({TASK}, {profile.eval_episodes} episodes per cell):")
    labels = [f"{name} ({_design(policies[name])})" for name in results]
    widths = [len(label) + 4 for label in labels]
    print("eps".rjust(7) + "".join(label.rjust(w) for label, w in zip(labels, widths)))
    for i, cell in enumerate(next(iter(results.values())).cells):
        row = f"{cell.value:+7.2f}"
        for r, w in zip(results.values(), widths):
            rate = r.cells[i].success
            row += f"{rate.successes}/{rate.episodes} ({100 * rate.rate:.0f}%)".rjust(w)
        print(row)
    print(f"report: {report}")
    return report
