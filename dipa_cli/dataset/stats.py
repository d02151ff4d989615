"""Feature statistics in LeRobot's layout: per episode, and aggregated over episodes.

Keys and the aggregation rule (count-weighted means and quantiles, pooled variance) follow
lerobot's ``compute_stats``; quantiles here are exact per episode.
"""

from __future__ import annotations

import numpy as np

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


def episode_stats(columns: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """Stats of every column of one episode; each column is (T,) or (T, D)."""
    blocks = [np.asarray(v, np.float64).reshape(len(v), -1) for v in columns.values()]
    x = np.concatenate(blocks, axis=1)  # one reduction per statistic for all columns at once
    summary = {"min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0), "std": x.std(axis=0)}
    for name, q in zip(QUANTILES, np.quantile(x, list(QUANTILES.values()), axis=0)):
        summary[name] = q
    out, start = {}, 0
    for key, block in zip(columns, blocks):
        stop = start + block.shape[1]
        out[key] = {name: v[start:stop] for name, v in summary.items()}
        out[key]["count"] = np.array([len(x)], np.int64)
        start = stop
    return out


def aggregate(stats_list: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Combine per-episode (or per-dataset) stats into one, feature by feature."""
    keys = dict.fromkeys(k for s in stats_list for k in s)  # first-seen order: the same file every run
    out = {}
    for key in keys:
        parts = [s[key] for s in stats_list if key in s]
        means = np.stack([p["mean"] for p in parts])
        # one weight per part, broadcast over vectors (D,) and images' per-channel (C, 1, 1)
        counts = np.array([p["count"][0] for p in parts], np.float64).reshape(-1, *[1] * (means.ndim - 1))
        total = counts.sum()
        mean = (means * counts).sum(axis=0) / total
        var = ((np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2) * counts).sum(axis=0) / total
        agg = {
            "min": np.min(np.stack([p["min"] for p in parts]), axis=0),
            "max": np.max(np.stack([p["max"] for p in parts]), axis=0),
            "mean": mean, "std": np.sqrt(var), "count": np.array([int(total)], np.int64),
        }
        for name in QUANTILES:
            if all(name in p for p in parts):
                agg[name] = (np.stack([p[name] for p in parts]) * counts).sum(axis=0) / total
        out[key] = agg
    return out


def _is_per_channel(a: np.ndarray) -> bool:
    """An image feature's statistic: one number per channel, shaped (C, 1, 1) as LeRobot keeps it."""
    return a.ndim == 3 and a.shape[1:] == (1, 1)


def image_episode_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of one episode's (T, H, W, C) uint8 frames, in the layout LeRobot's
    ``compute_episode_stats`` gives a video feature: over LeRobot's sample of frames
    (``image_sampling``), scaled to [0, 1], shaped (C, 1, 1), ``count`` the frames sampled."""
    return sampled_image_stats(frames, *image_sampling(*frames.shape[:3]))


def image_sampling(length: int, height: int, width: int) -> tuple[list[int], int]:
    """LeRobot's sample of an episode's frames for their statistics: the frames
    (``sample_indices``) and the step of the rows and columns kept
    (``auto_downsample_height_width`` keeps every step-th)."""
    from lerobot.datasets.compute_stats import auto_downsample_height_width, sample_indices

    rows = auto_downsample_height_width(np.broadcast_to(np.arange(height)[None, :, None], (1, height, width)))
    step = int(rows[0, 1, 0]) if rows.shape[1] > 1 else 1
    return [int(i) for i in sample_indices(length)], step


def sampled_image_stats(frames: np.ndarray, indices: list[int], step: int) -> dict[str, np.ndarray]:
    """``image_episode_stats`` over the sample ``image_sampling`` gives. Every statistic,
    quantiles too, is exact, from each channel's histogram of its 256 values."""
    sampled = frames[indices][:, ::step, ::step] if step > 1 else frames[indices]
    channels = sampled.shape[-1]
    values = np.arange(256, dtype=np.float64)
    out = {name: np.empty((channels, 1, 1)) for name in ("min", "max", "mean", "std", *QUANTILES)}
    for c in range(channels):
        counts = np.bincount(sampled[..., c].ravel(), minlength=256)
        n = counts.sum()
        present = np.flatnonzero(counts)
        mean = counts @ values / n
        out["min"][c], out["max"][c] = present[0], present[-1]
        out["mean"][c], out["std"][c] = mean, np.sqrt(counts @ (values - mean) ** 2 / n)
        ranks = np.cumsum(counts)  # values[k] holds the ranks ranks[k-1] .. ranks[k]-1
        for name, q in QUANTILES.items():  # numpy's linear interpolation between order statistics
            h = (n - 1) * q
            low, high = np.searchsorted(ranks, [np.floor(h), np.ceil(h)], side="right")
            out[name][c] = low + (h - np.floor(h)) * (high - low)
    return {**{name: v / 255.0 for name, v in out.items()}, "count": np.array([len(indices)], np.int64)}


def to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def from_json(raw) -> dict[str, dict[str, np.ndarray]]:
    """Stats read back from ``meta/stats.json``; ``ValueError`` for anything that is not
    LeRobot's layout (features → statistic → finite numbers, each with a positive count)."""
    if not isinstance(raw, dict) or not all(isinstance(d, dict) for d in raw.values()):
        raise ValueError("expected features, each a table of statistics")
    out = {}
    for key, d in raw.items():
        if not {"min", "max", "mean", "std", "count"} <= set(d):
            raise ValueError(f"{key} lacks min, max, mean, std or count")
        arrays = {}
        for name, v in d.items():
            a = np.atleast_1d(np.asarray(v))
            if a.dtype.kind not in "iuf" or not (a.ndim == 1 or _is_per_channel(a)) or not np.all(np.isfinite(a)):
                raise ValueError(f"{key}/{name} is not a list of finite numbers")
            arrays[name] = a
        if arrays["count"].shape != (1,) or arrays["count"][0] < 1:
            raise ValueError(f"{key}/count is not one positive number")
        out[key] = arrays
    return out
