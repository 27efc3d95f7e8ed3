"""LeRobot datasets in and out: an episode file as a LeRobotDataset v3.0 directory, and back.

``export_lerobot(EPISODES.hdf5, DIR)`` (``icadapt export-lerobot``) writes LeRobot's v3.0 layout::

    DIR/meta/info.json        codebase_version "v3.0", fps, robot_type, features (dtype, shape, names),
                              total_episodes / total_frames / total_tasks, chunks_size, file size limits,
                              splits, data_path and video_path (null: no videos) templates
    DIR/meta/stats.json       per feature: min, max, mean, std, count, q01, q10, q50, q90, q99
    DIR/meta/tasks.parquet    task_index and task (the task is the pandas index, as LeRobot reads it)
    DIR/meta/episodes/chunk-000/file-000.parquet
                              one row per episode: episode_index, tasks, length, data/chunk_index,
                              data/file_index, dataset_from_index, dataset_to_index, stats/<feature>/<stat>,
                              meta/episodes/chunk_index, meta/episodes/file_index
    DIR/meta/icadapt.json     what LeRobot's layout has no place for (below)
    DIR/data/chunk-XXX/file-XXX.parquet
                              one row per frame, one row group per episode, episodes whole in one file

Frame columns (the default five are LeRobot's own):

    observation.state          obs ``state`` (its entries named ``proprio_<i>`` where the task's
                               ``proprio_dims`` say they are the robot's own, ``env_<i>`` elsewhere)
    observation.images.<key>   a uint8 (H, W, C) obs such as ``pixels`` or ``wrist_pixels``: dtype "image",
                               one PNG per frame in a struct<bytes, path> column (lossless, no video codec)
    observation.<key>          any other obs, e.g. ``proprio``
    action                     the executed ``actions``
    expert_action              DART's clean expert ``labels`` (only when the episodes have them); neither
                               ``observation.*`` nor ``action*``, so that a LeRobot policy neither reads it
                               as an input nor predicts it as an output
    next.reward, next.done     ``rewards``, ``dones`` (LeRobot's names)
    sim_state                  LIBERO's flattened simulator ``states`` (only when the episodes have them)
    timestamp, frame_index, episode_index, index, task_index

``meta/icadapt.json`` holds the episode file's task name, settings and attributes, each episode's
attributes, the task's ``proprio_dims``, and which column each episode array went to (with its exact
per-step shape and dtype), so that ``read_lerobot(DIR)`` returns what ``read_episodes(EPISODES.hdf5)``
did, array for array. Without it (a dataset LeRobot wrote) the columns above are read by their names and
the task is the one in ``meta/tasks.parquet``.

The export is built in a hidden directory beside DIR and renamed onto DIR once complete: a failed or
killed export never leaves a partial dataset under DIR.
"""

from __future__ import annotations

from icadapt.config import ExportConfig
from icadapt.data.lerobot.layout import (
    CODEBASE_VERSION,
    EPISODES_PATH,
    LABEL,
    QUANTILES,
    SIM_STATE,
    STAT_KEYS,
    is_lerobot_dataset,
)
from icadapt.data.lerobot.read import read_lerobot
from icadapt.data.lerobot.write import ExportReport, export_lerobot, run_export

__all__ = [
    "CODEBASE_VERSION",
    "EPISODES_PATH",
    "LABEL",
    "QUANTILES",
    "SIM_STATE",
    "STAT_KEYS",
    "ExportConfig",
    "ExportReport",
    "export_lerobot",
    "is_lerobot_dataset",
    "read_lerobot",
    "run_export",
]
