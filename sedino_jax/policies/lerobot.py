"""Demonstrations as a LeRobot v3.0 dataset (`sedino export lerobot`, `sedino collect --format lerobot`).

Reads the npz episodes of `data.py` and writes what `LeRobotDataset(repo_id, root=OUT)` reads:

    OUT/meta/info.json                         codebase_version v3.0, fps, features, totals, splits, paths
    OUT/meta/stats.json                        per feature: min, max, mean, std, count, q01 q10 q50 q90 q99
    OUT/meta/tasks.parquet                     the instructions (index) and their task_index
    OUT/meta/episodes/chunk-000/file-000.parquet   per episode: tasks, length, frame range, file and video
                                               offsets, and the episode's own stats (stats/<feature>/<stat>)
    OUT/data/chunk-000/file-000.parquet        one row per frame: observation.state, action, timestamp,
                                               frame_index, episode_index, index, task_index (+ PNG images)
    OUT/videos/observation.images.<cam>/chunk-000/file-000.mp4   every episode's frames, one after another

Features: `observation.images.agentview` / `.wrist` (H, W, 3) as `video` (mp4, LeRobot's encoder settings:
libsvtav1, yuv420p, GOP 2, CRF 30; PyAV) or `image` (PNG bytes inside the parquet, `images="png"`),
`observation.state` (12,) float32 (the env's proprioception), `action` (5,) float32 (dx, dy, dz, dyaw,
gripper), and the instruction as each frame's task. fps = 1 / control period (20).

The stats are LeRobot's (`compute_episode_stats` then `aggregate_stats`, episode by episode; computed in
`lerobot_stats`): numbers over all frames, its 5000-bin histogram quantiles, images per channel in [0, 1]
over the frames it samples. One deliberate difference: LeRobot (lerobot-dataset 0.4.4) squares the uint8
pixels in uint8, which wraps and gives image std 0; here image moments are taken in float64, so image std
is the real one.

Everything goes into one data file and one video per camera (LeRobot rolls over at 100 / 200 MB; a
collection here is far smaller). Needs the `lerobot` extra: pyarrow, pandas, av.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from sedino_jax.errors import SedinoError
from sedino_jax.io import check_replaceable, claim_output_dir
from sedino_jax.policies.lerobot_stats import aggregate, feature_stats, image_stats, jsonable

CODEBASE_VERSION = "v3.0"
IMAGE_MODES = ("video", "png")
VIDEO_CODECS = ("libsvtav1", "h264", "hevc")
MIN_SVTAV1_SIDE = 32  # SVT-AV1 3.0 crashes the process (SIGFPE) on frames of 24 pixels and less
STATE_NAMES = ("tcp_x", "tcp_y", "tcp_z", "sin_yaw", "cos_yaw", "gripper_opening",
               "joint_0", "joint_1", "joint_2", "joint_3", "joint_4", "joint_5")
ACTION_NAMES = ("dx", "dy", "dz", "dyaw", "gripper")
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
DATA_FILE = "data/chunk-000/file-000.parquet"
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def _require():
    try:
        import pandas as pd
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise SedinoError(
            'the LeRobot export needs the lerobot extra: pip install "sedino-jax[lerobot]"'
        ) from None
    return pa, pq, pd


# ------------------------------------------------------------------------------------------ video
def encode_video(frames: np.ndarray, path: Path, fps: int, vcodec: str = "libsvtav1") -> None:
    """(F, H, W, 3) uint8 -> an mp4 with LeRobot's encoder settings (yuv420p, GOP 2, CRF 30; SVT-AV1
    preset 12), frame k at time k / fps."""
    import av

    h, w = frames.shape[1:3]
    if vcodec == "libsvtav1" and min(h, w) < MIN_SVTAV1_SIDE:
        raise SedinoError(
            f"{w}x{h} frames are too small for libsvtav1 (at least {MIN_SVTAV1_SIDE} pixels a side); "
            "pass --vcodec h264 or --images png"
        )
    options = {"g": "2", "crf": "30"}
    if vcodec == "libsvtav1":
        options["preset"] = "12"
    av.logging.set_level(av.logging.ERROR)
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner to stderr unless told errors only
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        stream = out.add_stream(vcodec, int(fps), options=options)
        stream.pix_fmt, stream.width, stream.height = "yuv420p", w, h
        for frame in frames:
            image = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            for packet in stream.encode(image):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def video_info(path: Path) -> dict:
    """The `info` LeRobot records for a video feature (its `get_video_info`)."""
    import av

    with av.open(str(path)) as f:
        s = f.streams.video[0]
        return {"video.height": s.height, "video.width": s.width, "video.codec": s.codec.canonical_name,
                "video.pix_fmt": s.pix_fmt, "video.is_depth_map": False, "video.fps": int(s.base_rate),
                "video.channels": 3, "has_audio": len(f.streams.audio) > 0}


def decode_video(path: str | os.PathLike) -> np.ndarray:
    """Every frame of an mp4 as (F, H, W, 3) uint8 (PyAV)."""
    import av

    with av.open(str(path)) as f:
        return np.stack([fr.to_ndarray(format="rgb24") for fr in f.decode(video=0)])


def _png(frame: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format="PNG", compress_level=6)  # LeRobot's level for image features
    return buffer.getvalue()


# ------------------------------------------------------------------------------------------ export
EXPORT_KIND = "export-lerobot"  # the owner marker's kind of an exported dataset folder
EXPORT_OUTPUTS = ("meta", "data", "videos", "images")  # what an export writes (and --overwrite replaces)


def check_export_target(out: Path, overwrite: bool) -> bool:
    """Whether `out` holds an export of ours to replace; a SedinoError when it must not be touched: a
    non-empty folder without --overwrite, and with it anything but a dataset this command wrote (its owner
    marker), such as a LeRobot dataset made elsewhere."""
    out = Path(out)
    if not (out.exists() and any(out.iterdir())):
        return False
    if not overwrite:
        raise SedinoError(f"{out} is not empty; pass --overwrite to replace it")
    if not (out / "meta" / "info.json").is_file():
        raise SedinoError(f"{out} is not empty and holds no LeRobot dataset; refusing to replace it")
    check_replaceable(out, EXPORT_KIND, what="OUT")
    return True


def _features(cams: list[str], size: int, images: str) -> dict[str, Any]:
    """info.json's features in LeRobot's order: the cameras, the state, the action, LeRobot's defaults."""
    dtype = "video" if images == "video" else "image"
    features: dict[str, Any] = {}
    for c in cams:
        features[f"observation.images.{c}"] = {"dtype": dtype, "shape": [size, size, 3],
                                               "names": ["height", "width", "channels"]}
    features["observation.state"] = {"dtype": "float32", "shape": [len(STATE_NAMES)],
                                     "names": list(STATE_NAMES)}
    features["action"] = {"dtype": "float32", "shape": [len(ACTION_NAMES)], "names": list(ACTION_NAMES)}
    features.update(json.loads(json.dumps(DEFAULT_FEATURES)))
    return features


class _Frames(NamedTuple):
    """Every frame of the demonstrations, in episode order (S frames)."""

    order: np.ndarray  # (S,) the frame's row in the npz arrays
    episode: np.ndarray  # (S,) int64
    frame_index: np.ndarray  # (S,) int64
    state: np.ndarray  # (S, 12) float32
    action: np.ndarray  # (S, 5) float32
    instr: np.ndarray  # (S,) int64 task index
    timestamp: np.ndarray  # (S,) float64 in the stats (LeRobot stacks Python floats), float32 on disk


def _frames(ds: Any, arrays: dict[str, np.ndarray], task_index: dict[str, int], fps: int) -> _Frames:
    """The frames of `arrays` (proprio, action, episode, step) sorted by episode, then step."""
    # rows in episode order; an episode's rows are contiguous in the npz shards
    order = np.lexsort((arrays["step"], arrays["episode"]))
    episode = arrays["episode"][order].astype(np.int64)
    frame_index = arrays["step"][order].astype(np.int64)
    state = arrays["proprio"][order].astype(np.float32)  # (S, 12)
    action = arrays["action"][order].astype(np.float32)  # (S, 5)
    instr = np.asarray([task_index[ds.episodes[int(e)]["instruction"]] for e in episode], np.int64)
    timestamp = frame_index / fps
    return _Frames(order, episode, frame_index, state, action, instr, timestamp)


def _write_data(out: Path, fr: _Frames, frames: dict[str, np.ndarray], cams: list[str], images: str,
                progress: bool) -> None:
    """data/chunk-000/file-000.parquet: one row per frame (with the PNG bytes when images="png")."""
    from tqdm import tqdm

    pa, pq, _ = _require()
    order, episode, frame_index, state, action, instr, timestamp = fr
    n = len(order)
    columns: dict[str, Any] = {
        "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), len(STATE_NAMES)),
        "action": pa.FixedSizeListArray.from_arrays(pa.array(action.reshape(-1)), len(ACTION_NAMES)),
        "timestamp": pa.array(timestamp.astype(np.float32)),
        "frame_index": pa.array(frame_index),
        "episode_index": pa.array(episode),
        "index": pa.array(np.arange(n, dtype=np.int64)),
        "task_index": pa.array(instr),
    }
    if images == "png":
        image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        for c in cams:
            cam = frames[f"image_{c}"][order]
            pngs = [{"bytes": _png(f), "path": None}
                    for f in tqdm(cam, desc=f"png {c}", unit="frame", disable=not progress)]
            columns[f"observation.images.{c}"] = pa.array(pngs, type=image_type)
        # LeRobot's column order: the features in order, images first
        columns = {k: columns[k] for k in [*(f"observation.images.{c}" for c in cams), *list(columns)[:7]]}
    (out / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(columns), out / DATA_FILE, compression="snappy")


def _episode_rows(ds: Any, fr: _Frames, frames: dict[str, np.ndarray], cams: list[str], images: str,
                  fps: int) -> tuple[dict[str, list], dict, int]:
    """meta/episodes' columns (per episode: its metadata and stats), the dataset's stats (aggregated
    episode by episode as LeRobot does) and the number of episodes."""
    order, episode, frame_index, state, action, instr, timestamp = fr
    n = len(order)
    starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
    ends = np.r_[starts[1:], n]
    rows: dict[str, list] = {}
    total_stats: dict | None = None
    for k, (lo, hi) in enumerate(zip(starts, ends, strict=True)):
        sl = slice(int(lo), int(hi))
        length = int(hi - lo)
        ep_stats = {}
        for c in cams:
            ep_stats[f"observation.images.{c}"] = image_stats(frames[f"image_{c}"][order[sl]])
        ep_stats["observation.state"] = feature_stats(state[sl])
        ep_stats["action"] = feature_stats(action[sl])
        for name, values in (("timestamp", timestamp[sl]), ("frame_index", frame_index[sl]),
                             ("episode_index", np.full(length, k, np.int64)),
                             ("index", np.arange(lo, hi, dtype=np.int64)), ("task_index", instr[sl])):
            ep_stats[name] = feature_stats(values.reshape(-1, 1))
        total_stats = ep_stats if total_stats is None else {
            f: aggregate(total_stats[f], ep_stats[f]) for f in ep_stats
        }
        row: dict[str, Any] = {
            "episode_index": k,
            "tasks": [ds.episodes[int(episode[lo])]["instruction"]],
            "length": length,
            "data/chunk_index": 0,
            "data/file_index": 0,
            "dataset_from_index": int(lo),
            "dataset_to_index": int(hi),
        }
        if images == "video":
            for c in cams:
                key = f"observation.images.{c}"
                row[f"videos/{key}/chunk_index"] = 0
                row[f"videos/{key}/file_index"] = 0
                row[f"videos/{key}/from_timestamp"] = float(lo) / fps
                row[f"videos/{key}/to_timestamp"] = float(hi) / fps
        for f, block in ep_stats.items():
            for stat, value in block.items():
                row[f"stats/{f}/{stat}"] = np.asarray(value).tolist()
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        for key, value in row.items():
            rows.setdefault(key, []).append(value)
    return rows, total_stats, len(starts)


def export_lerobot(
    demos: str | os.PathLike,
    out: str | os.PathLike,
    *,
    images: str = "video",
    vcodec: str = "libsvtav1",
    robot_type: str = "sedino-tabletop",
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Write the demonstrations in `demos` (a `sedino collect` folder) as a LeRobot v3.0 dataset at
    `out`; returns {"episodes", "frames", "tasks", "fps", "features", "path"}."""
    from tqdm import tqdm

    from sedino_jax.policies.data import DemoDataset

    pa, pq, pd = _require()
    if images not in IMAGE_MODES:
        raise SedinoError(f"--images must be one of {', '.join(IMAGE_MODES)}, got {images!r}")
    if vcodec not in VIDEO_CODECS:
        raise SedinoError(f"--vcodec must be one of {', '.join(VIDEO_CODECS)}, got {vcodec!r}")
    ds = DemoDataset(demos)
    out = Path(out)
    check_export_target(out, overwrite)
    claim_output_dir(out, EXPORT_KIND, overwrite=overwrite, outputs=EXPORT_OUTPUTS, what="OUT")
    fps = int(round(1.0 / float(ds.index["control_dt"])))
    arrays = ds.arrays("proprio", "action", "episode", "step")
    cams = list(ds.cameras)
    frames = ds.arrays(*[f"image_{c}" for c in cams])
    tasks = list(dict.fromkeys(e["instruction"] for e in ds.episodes))  # first-seen order, as LeRobot
    features = _features(cams, ds.image_size, images)
    fr = _frames(ds, arrays, {t: i for i, t in enumerate(tasks)}, fps)
    _write_data(out, fr, frames, cams, images, progress)

    # ---- videos: each camera's episodes back to back in one file
    if images == "video":
        for c in tqdm(cams, desc="encode videos", unit="camera", disable=not progress):
            key = f"observation.images.{c}"
            path = out / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
            encode_video(frames[f"image_{c}"][fr.order], path, fps, vcodec)
            features[key]["info"] = video_info(path)

    # ---- meta: the episodes table, the tasks, the stats and info.json
    rows, total_stats, episodes = _episode_rows(ds, fr, frames, cams, images, fps)
    n = len(fr.order)
    (out / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pydict(rows), out / EPISODES_FILE, compression="snappy")
    pd.DataFrame({"task_index": range(len(tasks))}, index=tasks).to_parquet(out / "meta" / "tasks.parquet")
    (out / "meta" / "stats.json").write_text(
        json.dumps({f: jsonable(s) for f, s in total_stats.items()}, indent=4) + "\n"
    )
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": robot_type,
        "total_episodes": episodes,
        "total_frames": n,
        "total_tasks": len(tasks),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": fps,
        "splits": {"train": f"0:{episodes}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if images == "video" else None,
        "features": features,
    }
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    return {"episodes": episodes, "frames": n, "tasks": len(tasks), "fps": fps,
            "features": list(features), "path": str(out)}
