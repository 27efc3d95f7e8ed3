"""HDF5 episode store in the robomimic / LIBERO layout.

One file holds one task's demonstrations::

    data                 attrs: task, settings (JSON), format_version, num_demos, total,
                                env_args (JSON, robomimic-style), plus the file's own attrs
    data/demo_<i>        attrs: num_samples, plus the episode's attrs
        actions          (T, A) float32   executed action
        obs/<key>        (T, ...)         observation before each action
        rewards          (T,)   float32
        dones            (T,)   uint8
        labels           (T, A) float32   clean expert action (optional)
        states           (T, S) float64   flattened simulator states, LIBERO's (optional)

Attribute values that are not bool / int / float / str are stored as JSON
strings, and their names are listed in the JSON attr ``_json_attrs`` so that a
plain string such as ``"123"`` reads back as a string.

The writer builds the file under a temporary name beside the target and
renames it only once it is complete, so a collection that dies part-way never
leaves a file under the final name. The reader validates everything it returns
and reports each problem as an ``EpisodeFileError`` naming file, demo and key.
Files written by LIBERO's own scripts (no ``format_version``) read too, and so
does a LeRobotDataset v3.0 directory (`icadapt.data.lerobot`).

The code lives in four modules: the data model (`model`), what writer and reader
share, the format version, array checks and attribute encoding (`schema`), the
writer (`write`) and the reader (`read`). Every public name is here.
"""

from __future__ import annotations

from icadapt.data.episodes.model import Episode, EpisodeFile, EpisodeFileError, episode_from_steps
from icadapt.data.episodes.read import read_episodes
from icadapt.data.episodes.schema import FORMAT_VERSION
from icadapt.data.episodes.write import EpisodeWriter

__all__ = [
    "FORMAT_VERSION",
    "Episode",
    "EpisodeFile",
    "EpisodeFileError",
    "EpisodeWriter",
    "episode_from_steps",
    "read_episodes",
]
