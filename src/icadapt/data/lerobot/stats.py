"""Statistics of every feature, in LeRobot's keys and shapes; exact, over every frame."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from icadapt.data.lerobot.layout import QUANTILES, STAT_KEYS


def _vector_stats(values: np.ndarray) -> dict[str, list]:
    """Stats of ``(N, D)`` values per entry: lists of D numbers (count: [N])."""
    x = values.astype(np.float64)
    quantiles = np.quantile(x, QUANTILES, axis=0)
    stats = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0), "std": x.std(axis=0)}
    out = {k: v.tolist() for k, v in stats.items()}
    out["count"] = [int(len(x))]
    for key, q in zip(STAT_KEYS[5:], quantiles, strict=True):
        out[key] = q.tolist()
    return out


def _histogram_quantiles(counts: np.ndarray) -> list[float]:
    """``np.quantile`` (linear) of the values 0..255 occurring ``counts`` times, without expanding them."""
    cumulative = np.cumsum(counts)
    n = int(cumulative[-1])
    out = []
    for q in QUANTILES:
        position = q * (n - 1)
        lo, hi = math.floor(position), math.ceil(position)
        v_lo, v_hi = (int(np.searchsorted(cumulative, k, side="right")) for k in (lo, hi))
        out.append(v_lo + (position - lo) * (v_hi - v_lo))
    return out


def _channel_counts(frames: np.ndarray) -> np.ndarray:
    """``(C, 256)``: how often each value occurs in each channel of uint8 ``(N, H, W, C)`` frames."""
    channels = frames.reshape(-1, frames.shape[-1])
    return np.stack([np.bincount(channels[:, c], minlength=256) for c in range(channels.shape[1])])


def _image_stats(counts: np.ndarray, frames: int) -> dict[str, list]:
    """Per-channel stats of images with value ``counts`` (`_channel_counts`), scaled to [0, 1] and shaped
    (C, 1, 1) as LeRobot's are; the histogram gives them exactly, and sums over episodes."""
    values = np.arange(256, dtype=np.float64)
    per_channel: dict[str, list] = {k: [] for k in STAT_KEYS if k != "count"}
    for channel in counts.astype(np.float64):
        n = channel.sum()
        mean = float(channel @ values / n)
        present = np.flatnonzero(channel)
        stats = {"min": float(present[0]), "max": float(present[-1]), "mean": mean,
                 "std": float(np.sqrt(channel @ (values - mean) ** 2 / n))}
        stats.update(zip(STAT_KEYS[5:], _histogram_quantiles(channel), strict=True))
        for key, value in stats.items():
            per_channel[key].append([[value / 255.0]])
    return {**{k: per_channel[k] for k in ("min", "max", "mean", "std")}, "count": [int(frames)],
            **{k: per_channel[k] for k in STAT_KEYS[5:]}}


def _stats(numbers: Mapping[str, np.ndarray], counts: Mapping[str, np.ndarray], frames: int,
           order: Sequence[str]) -> dict[str, dict[str, list]]:
    """Every feature's stats, in ``order``: numeric ones from their values, images from their counts."""
    return {name: _image_stats(counts[name], frames) if name in counts
            else _vector_stats(numbers[name].reshape(len(numbers[name]), -1)) for name in order}
