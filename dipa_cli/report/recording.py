"""One episode of a dataset as a Rerun recording (``.rrd``), with what ``lerobot-dataset-viz``
leaves out: LeRobot's viewer logs only the action, ``observation.state``, cameras and
done/reward/success, with no way to add columns, so the mode, the disturbance ε and the
iteration of a dipa dataset are not seen there.

Entities (on the timelines ``frame_index`` and ``timestamp``): ``state`` and ``action`` (the
clean action) and ``disturbance``, one series per named dimension; ``mode`` (the mode id) and
``iteration``; ``mode_changes``, a text log naming each mode as it starts; and each camera of
the dataset under its feature key (``observation.images.<name>``, as ``lerobot-dataset-viz``
names it), its frames as LeRobot decodes them from the episode's span of the video file, shown
beside the time series. Needs the ``view`` extra (``pip install 'dipa[view]'``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dipa_cli.dataset import DipaDataset, layout, paths
from dipa_cli.dataset.storage import new_temporary
from dipa_cli.dataset.validate import check_valid
from dipa_cli.errors import DatasetError, DipaError

VECTORS = ("state", "action", "disturbance")
SCALARS = ("mode", "iteration")
MODE_CHANGES = "mode_changes"


def _rerun():
    try:
        import rerun
    except ImportError:
        raise DipaError("dipa view needs rerun-sdk: pip install 'dipa[view]'") from None
    return rerun


def save_episode_recording(root: str | Path, episode: int, out: str | Path) -> Path:
    """Write episode ``episode`` of the dataset at ``root`` to the Rerun file ``out`` (replaced
    atomically); returns ``out``."""
    rr = _rerun()
    import rerun.blueprint as rrb

    check_valid(root)  # nothing is shown from what validate rejects
    ds = DipaDataset.open(root)
    out = paths.check_recording_target(out, ds.root, "--save names the .rrd file")
    if not 0 <= episode < ds.num_episodes:
        raise DatasetError(f"{root} has episodes 0..{ds.num_episodes - 1}; no episode {episode}")
    ep = next(e for e in ds.iter_episodes() if e.index == episode)
    modes = {m["id"]: m for m in ds.modes}

    names = {"state": ds.state_names, "action": ds.action_names, "disturbance": ds.action_names}
    values = {"state": ep.state, "action": ep.action, "disturbance": ep.disturbance, "mode": ep.mode,
              "iteration": np.full(len(ep), ep.iteration)}
    cameras = {key: ds.episode_frames(ep, key) for key in ds.video_keys}  # decoded before anything is written
    frames = np.arange(len(ep))
    times = [rr.TimeColumn("frame_index", sequence=frames), rr.TimeColumn("timestamp", duration=frames / ds.fps)]
    rec = rr.RecordingStream("dipa", recording_id=f"{ds.root.name}/episode_{episode}", send_properties=False)
    tmp = new_temporary(out)
    try:
        rec.save(tmp)
        series = rrb.Grid(*[rrb.TimeSeriesView(origin=key, name=key) for key in VECTORS + SCALARS],
                          rrb.TextLogView(origin=MODE_CHANGES, name="mode changes"))
        views = [rrb.Spatial2DView(origin=key, name=layout.camera_of(key)) for key in cameras]
        rec.send_blueprint(rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*views), series, column_shares=[1, 2])
                                         if views else series))
        for key, shots in cameras.items():
            height, width = shots.shape[1:3]
            rec.log(key, rr.Image.from_fields(format=rr.components.ImageFormat(
                width=width, height=height, color_model="RGB", channel_datatype="U8")), static=True)
            rec.send_columns(key, indexes=times, columns=rr.Image.columns(buffer=shots.reshape(len(shots), -1)))
        for key in VECTORS:
            rec.log(key, rr.SeriesLines(names=names[key]), static=True)
            rec.send_columns(key, indexes=times, columns=rr.Scalars.columns(scalars=values[key].astype(np.float64)))
        for key in SCALARS:
            rec.log(key, rr.SeriesLines(names=key), static=True)
            rec.send_columns(key, indexes=times, columns=rr.Scalars.columns(scalars=values[key].astype(np.float64)))
        starts = np.flatnonzero(np.r_[True, np.diff(ep.mode) != 0])
        labels = [f"mode {m} {modes[m]['name']} ({'manual' if modes[m]['manual'] else 'automatic'})"
                  for m in ep.mode[starts].tolist()]
        rec.send_columns(MODE_CHANGES, indexes=[rr.TimeColumn("frame_index", sequence=starts),
                                                rr.TimeColumn("timestamp", duration=starts / ds.fps)],
                         columns=rr.TextLog.columns(text=labels))
        rec.flush()
        rec.disconnect()
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out
