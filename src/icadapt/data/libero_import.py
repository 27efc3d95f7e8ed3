"""Import LIBERO's official demonstrations with OpenVLA's processing.

Each demo is replayed from its first recorded simulator state (``states[0]``)
after the env's 10 settle steps, without its no-op steps (`remove_noops`:
motion below 1e-4 and the gripper command unchanged since the last kept
step). Only demos whose replay succeeds are kept, and each ends at its first
success, as an episode of `LiberoEnv` does. Observations are re-rendered at the
chosen resolution, upright, and written with `EpisodeWriter` together with the
simulator states the replay passed through.
"""

from __future__ import annotations

import dataclasses
import re
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from icadapt.config import ImportConfig
from icadapt.data.episodes import Episode, EpisodeFile, EpisodeWriter, episode_from_steps, read_episodes
from icadapt.data.filtering import remove_noops
from icadapt.envs import make_task
from icadapt.envs.libero import LiberoEnv, LiberoFiles, LiberoTask, task_files
from icadapt.errors import ExistsError, InputError, StateError
from icadapt.progress import progress_bar


@dataclass(frozen=True)
class ImportReport:
    path: Path
    source: Path
    demos: int
    kept: int
    failed: tuple[str, ...]  # demos whose replay did not succeed
    noops_removed: int  # from the kept demos
    mean_length: float
    seconds: float

    def __str__(self) -> str:
        failed = f" (replay failed: {', '.join(self.failed)})" if self.failed else ""
        return (
            f"kept {self.kept}/{self.demos} demos{failed}, removed {self.noops_removed} no-op steps, "
            f"mean length {self.mean_length:.1f}, {self.seconds:.1f} s -> {self.path}"
        )


def _check_source(source: EpisodeFile, names: list[str], task: LiberoTask, files: LiberoFiles) -> None:
    """Refuse demos of another task, or whose states do not fit this task's simulator."""
    bddl = source.attrs.get("bddl_file_name")
    if isinstance(bddl, str) and Path(bddl).name != Path(files.bddl_file).name:
        raise InputError(
            f"{source.path}: demos are of {Path(bddl).name!r}, but task {task.name} is {Path(files.bddl_file).name!r}"
        )
    if not source.episodes:
        raise InputError(f"{source.path}: holds no demos (expected data/demo_<i> groups)")
    state_dim = files.init_states.shape[1]
    for name, episode in zip(names, source.episodes):
        if episode.states is None:
            raise InputError(f"{source.path}: {name}: has no 'states' dataset; a replay starts from states[0]")
        if episode.states.shape[1] != state_dim:
            raise InputError(
                f"{source.path}: {name}: states have {episode.states.shape[1]} columns, "
                f"but {task.name}'s simulator state has {state_dim}"
            )
        if episode.actions.shape[1] != 7:
            raise InputError(f"{source.path}: {name}: actions have {episode.actions.shape[1]} dims, expected 7")


def _demo_names(path: Path) -> list[str]:
    """The file's demo group names in the order `read_episodes` returns them (numeric, demo_10 after demo_9)."""
    with h5py.File(path, "r") as handle:
        numbered = [(int(m.group(1)), k) for k in handle["data"] if (m := re.fullmatch(r"demo_(\d+)", k))]
    return [name for _, name in sorted(numbered)]


def _replay(env: LiberoEnv, task: LiberoTask, demo: Episode, name: str) -> Episode | None:
    """The demo re-simulated without its no-op steps, or None if the replay does not succeed."""
    keep = remove_noops(demo.actions, task.motion_dims, task.gripper_dims)
    obs, info = env.reset_to_state(demo.states[0])
    matches = np.flatnonzero(np.all(np.isclose(env.init_states, demo.states[0], rtol=0, atol=1e-9), axis=1))
    frames: dict[str, list[np.ndarray]] = {k: [] for k in obs if k != "privileged"}
    actions, rewards, states = [], [], []
    success = False
    for t in keep:
        for key in frames:
            frames[key].append(obs[key])
        states.append(info["sim_state"])
        actions.append(demo.actions[t])
        obs, reward, success, _, info = env.step(demo.actions[t])
        rewards.append(reward)
        if success:
            break
    if not success:
        return None
    episode = episode_from_steps(
        actions, frames, rewards, states=states,
        attrs={
            "source_demo": name,
            # The state before the settle steps, as LIBERO's own demos keep it: replaying starts here.
            "init_state": demo.states[0].tolist(),
            "init_state_index": int(matches[0]) if len(matches) else -1,
            "noops_removed": t + 1 - len(actions),
            "steps_after_success": len(demo) - (t + 1),
            "success": True,
        },
    )
    return episode


def import_libero(
    src: str | Path,
    out: str | Path,
    task: LiberoTask | str,
    image_size: int = 128,
    obs_mode: str = "pixels",
    wrist_camera: bool = True,
    overwrite: bool = False,
    progress: bool = True,
) -> ImportReport:
    """Replay the demos of LIBERO file ``src`` and write the successful ones to ``out``.

    ``task`` is the LIBERO task the demos belong to (a `LiberoTask` or its
    name, e.g. ``libero/libero_90/60``); the file's ``bddl_file_name`` must
    match it. ``obs_mode="state"`` skips rendering; in ``pixels`` mode the
    agentview camera (and with ``wrist_camera`` the eye-in-hand one) is
    rendered at ``image_size``.
    """
    start = time.perf_counter()
    src, out = Path(src), Path(out)
    if out.exists() and not overwrite:
        # Checked before the replay env is built (seconds) and replayed into (minutes).
        raise ExistsError(f"{out} exists; pass overwrite=True to replace it")
    base = make_task(task) if isinstance(task, str) else task
    if not isinstance(base, LiberoTask):
        raise InputError(f"import_libero needs a LIBERO task (libero/<suite>/<index>), got {base.name!r}")
    replay_task = dataclasses.replace(base, obs_mode=obs_mode, image_size=image_size, wrist_camera=wrist_camera)
    source = read_episodes(src, obs_keys=())
    names = _demo_names(src)
    _check_source(source, names, replay_task, task_files(replay_task))
    env = replay_task.make_env()
    lengths: list[int] = []
    failed: list[str] = []
    removed = 0
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        attrs = {"source": str(src), "source_num_demos": len(source.episodes), "processing": "openvla-noops-replay"}
        settings = replay_task.settings()
        with EpisodeWriter(out, task=replay_task.name, settings=settings, attrs=attrs, overwrite=overwrite) as writer:
            demos = zip(names, source.episodes)
            bar = progress_bar(demos, total=len(names), desc=f"import {src.name}", unit="demo", disable=not progress)
            for name, demo in bar:
                episode = _replay(env, replay_task, demo, name)
                if episode is None:
                    failed.append(name)
                    continue
                writer.add(episode)
                removed += episode.attrs["noops_removed"]
                lengths.append(len(episode))
                bar.set_postfix(kept=len(lengths))
            if not lengths:
                raise StateError(
                    f"{src}: none of its {len(names)} demos succeeded when replayed in {replay_task.name}"
                )
    finally:
        env.close()
    return ImportReport(
        path=out,
        source=src,
        demos=len(source.episodes),
        kept=len(lengths),
        failed=tuple(failed),
        noops_removed=removed,
        mean_length=float(np.mean(lengths)),
        seconds=time.perf_counter() - start,
    )


__all__ = ["ImportReport", "import_libero"]


def run_import(cfg: ImportConfig) -> ImportReport:
    return import_libero(cfg.src, cfg.out, cfg.task, image_size=cfg.image_size, obs_mode=cfg.obs_mode,
                         wrist_camera=cfg.wrist_camera, overwrite=cfg.overwrite, progress=cfg.progress)
