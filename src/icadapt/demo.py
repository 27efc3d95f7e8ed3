"""``make demo``: a policy adapting in context where a reactive one fails, end to end on Meta-World.

Stages, each reused when rerun (``fresh=True`` starts over):

1. collect scripted pick-place demonstrations, executed with action noise (DART-style, labels clean);
2. train the in-context policy and the reactive baseline (K = 0) under the same randomization, side by
   side in two processes that split the cores between them;
3. sweep both over fixed additive x biases, each as soon as its training ends, on the cores then free;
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
from icadapt.envpool import exit_with_parent
from icadapt.envs import make_task
from icadapt.evaluate import record_videos
from icadapt.executors import LocalExecutor
from icadapt.policies import PolicySpec
from icadapt.policy import PolicyConfig
from icadapt.progress import progress_bar
from icadapt.report import ReportConfig, write_report
from icadapt.results import SweepResult
from icadapt.resume import LOG_FILE
from icadapt.sweep import SweepSpec, run_sweep
from icadapt.training import TrainConfig, resolve_policy_config, train_or_reuse

TASK = "metaworld/pick-place-v3"
TRAIN_DYNAMICS = "additive:x:U(-0.5,0.5)"
SLOTS = 4  # envs per sweep process, stepped in it: the policy's inference is batched over them


def _policies(out: Path, data: Path, profile: DemoProfile) -> dict[str, TrainConfig]:
    """The two runs by name, which also names their run and sweep directories and the report's rows."""
    steps = profile.steps
    common = TrainConfig(data=str(data), out=str(out / "runs"), preset="cpu", model=dict(profile.model),
                         train_dynamics=TRAIN_DYNAMICS, steps=steps, batch_size=profile.batch_size, lr=profile.lr,
                         obs_encoder="state", estimator_lr_scale=profile.estimator_lr_scale,
                         checkpoint_every=max(steps // 4, 1), log_every=max(steps // 50, 1), progress=False)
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


def _sweep_one(spec: SweepSpec, out: Path) -> SweepResult:
    """Sweep ``out``'s cells (reusing those finished) with ``SLOTS`` envs in this process."""
    torch.set_num_threads(1)
    return run_sweep(spec, out, executor=LocalExecutor(workers=0, slots=SLOTS), progress=False,
                     print_results=False)


def _logged_step(run: Path) -> int:
    """The last step ``run``'s log.jsonl records (0 before its first line)."""
    try:
        lines = (run / LOG_FILE).read_text().splitlines()
    except FileNotFoundError:
        return 0
    return json.loads(lines[-1])["step"] if lines else 0


def _train_and_sweep(runs: dict[str, tuple[TrainConfig, PolicyConfig]], sweeps: dict[str, tuple[SweepSpec, Path]],
                     progress: bool) -> dict[str, SweepResult]:
    """Train (or reuse) every run at once, one process each, the cores split between them; sweep each as it ends.

    The small transformer's steps are too small to keep two threads busy: on 2 cores, one thread
    each, the demo's two runs side by side took 9.1-11.3 min, one after the other 14.6. A run whose
    training ends while another still trains is swept on the core it freed; the last one to end is
    swept on every core, in lanes (`icadapt.lanes`: inference is most of a sweep's time).
    One bar follows the trainings through their logs. A run that fails stops the others at once
    (leaving the last checkpoint each wrote, and the cells each sweep wrote; a rerun resumes from them)
    and raises its error.
    """
    cores = len(os.sched_getaffinity(0))
    threads = max(1, cores // len(runs))
    training_left = dict.fromkeys(runs)
    # A Pool, not a ProcessPoolExecutor: leaving its block on an error terminates the workers still running.
    # Each worker exits with this process, however it ends (a killed demo would leave its trainings running).
    with multiprocessing.get_context("spawn").Pool(len(runs), exit_with_parent, (os.getpid(),)) as pool:
        training = {name: pool.apply_async(_train_one, (c, p, threads)) for name, (c, p) in runs.items()}
        sweeping: dict[str, multiprocessing.pool.AsyncResult] = {}
        with progress_bar(total=sum(c.steps for c, _ in runs.values()), desc=f"train {' + '.join(runs)}",
                          disable=not progress) as bar:
            while len(training_left) > 1 or not training[next(iter(training_left))].ready():
                for name, r in [*training.items(), *sweeping.items()]:
                    if r.ready() and not r.successful():
                        print(f"{'sweep' if name in sweeping else 'train'} {name}: failed, stopping the others")
                        r.get()  # raises the run's own error, its traceback attached
                for name in [n for n in training_left if training[n].ready()]:
                    if len(training_left) == 1:
                        break  # the last run is swept here, on every free core
                    print(f"train {name}: {training[name].get()} -> {runs[name][0].out}")
                    del training_left[name]
                    sweeping[name] = pool.apply_async(_sweep_one, sweeps[name])  # on the core it freed
                time.sleep(2)
                bar.update(sum(_logged_step(Path(c.out)) for c, _ in runs.values()) - bar.n)
            bar.update(bar.total - bar.n)
        last = next(iter(training_left))
        print(f"train {last}: {training[last].get()} -> {runs[last][0].out}")
        spec, out = sweeps[last]
        # Every core, even one a sweep still running beside it holds: they share it until that sweep ends,
        # and then this one has them all (given only the cores free now, one would idle from then on).
        lanes = max(1, min(cores, len(spec.cells) * spec.episodes))
        results = {last: run_sweep(spec, out, executor=LocalExecutor(workers=0, slots=SLOTS, lanes=lanes),
                                   progress=progress, print_results=False)}
        for name, r in sweeping.items():
            r.get()
            results[name] = _sweep_one(*sweeps[name])  # every cell is finished: read back, nothing runs
        # Let the workers exit by themselves: terminated (as leaving the block does), one still shutting down
        # skips its exit handlers, and the semaphore tqdm made in it leaks (resource_tracker warns at exit).
        pool.close()
        pool.join()
    return {name: results[name] for name in runs}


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
    sweeps = {name: (SweepSpec(task=task, policy=PolicySpec.of_run(c.out, resolved[name]), grid=profile.grid,
                               episodes=profile.eval_episodes), out / "sweeps" / name) for name, c in policies.items()}
    results = _train_and_sweep({name: (c, resolved[name]) for name, c in policies.items()}, sweeps, cfg.progress)

    sections: list[str] = []
    if profile.video_eps is not None:
        bias = parse_dynamics(f"additive:x:={profile.video_eps}")
        videos = [video for name, r in results.items()
                  for video in record_videos(task, r.spec.policy, bias, 1, out / "videos" / name, workers=0)]
        sections.append(f"## Videos at eps = {profile.video_eps:+.1f}\n\n"
                        + "\n".join(f"- [{v.parent.name}]({v.relative_to(out)})" for v in videos))

    budget = (f"Profile `{cfg.profile}`: {profile.episodes} noisy-execution demonstrations, {profile.steps} training "
              f"steps at batch {profile.batch_size} and learning rate {profile.lr:g} per policy, training dynamics "
              f"`{TRAIN_DYNAMICS}`, {profile.eval_episodes} episodes per cell. "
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
