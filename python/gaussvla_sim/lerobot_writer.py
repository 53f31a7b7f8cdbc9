"""A streaming writer of LeRobot v3.0 datasets with `image` features (PNG bytes in the parquet),
in the layout gaussvla's Rust reader checks (crates/data/src/lerobot.rs) and its generator
writes (crates/data/src/generate.rs):

    meta/info.json                               codebase_version v3.0, fps, features, totals
    meta/stats.json                              mean/std/min/max/q01/q99/count of float features
    meta/tasks.parquet                           task_index, task
    meta/episodes/chunk-000/file-000.parquet     episode_index, tasks, length, dataset_from_index,
                                                 dataset_to_index, data/chunk_index, data/file_index
    data/chunk-XXX/file-YYY.parquet              one row per frame, one row group per episode

Episodes are appended to the current data file until it exceeds `file_size_mb` (LeRobot's
default 100 MB), then a new file is started (1000 files per chunk). Everything is written into a
temporary directory beside the destination, which is renamed into place by `finish()`; an
aborted run leaves no partial dataset.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
INDEX_FEATURES = {
    "timestamp": ("float32", pa.float32()),
    "frame_index": ("int64", pa.int64()),
    "episode_index": ("int64", pa.int64()),
    "index": ("int64", pa.int64()),
    "task_index": ("int64", pa.int64()),
}
# PNG compression level: 1 is ~2x faster than Pillow's default 6 at the same size here.
PNG_COMPRESS_LEVEL = 1

IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def encode_png(array: np.ndarray) -> bytes:
    """PNG bytes of a uint8 HxWx3 image or a uint16 HxW depth map (16-bit grey)."""
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    return buffer.getvalue()


def image_feature(height: int, width: int, channels: int, depth_scale: float | None = None) -> dict:
    """An `image` feature of info.json; with `depth_scale` (metres per stored unit) a depth map."""
    info: dict = {"is_depth_map": depth_scale is not None}
    if depth_scale is not None:
        info["depth_scale"] = depth_scale
    return {
        "dtype": "image",
        "shape": [height, width, channels],
        "names": ["height", "width", "channel"],
        "info": info,
    }


def rgbd_features(cameras: list[str], size: int) -> dict[str, dict]:
    """Per camera its RGB image feature (`observation.images.{camera}`) and its depth map
    (`…_depth`, uint16 millimetres), square images of side `size`."""
    from gaussvla_sim.observation import DEPTH_SCALE, depth_key, image_key

    features = {}
    for camera in cameras:
        features[image_key(camera)] = image_feature(size, size, 3)
        features[depth_key(camera)] = image_feature(size, size, 1, depth_scale=DEPTH_SCALE)
    return features


def vector_feature(names: list[str]) -> dict:
    """A float32 vector feature of info.json."""
    return {"dtype": "float32", "shape": [len(names)], "names": names}


def feature_stats(values: np.ndarray) -> dict:
    """LeRobot's per-dimension statistics of (frames, d) values."""
    v = np.asarray(values, dtype=np.float64)
    return {
        "mean": v.mean(0).tolist(),
        "std": v.std(0).tolist(),
        "min": v.min(0).tolist(),
        "max": v.max(0).tolist(),
        "q01": np.quantile(v, 0.01, axis=0).tolist(),
        "q99": np.quantile(v, 0.99, axis=0).tolist(),
        "count": [int(v.shape[0])],
    }


def create_writer(root: Path, fps: int, features: dict[str, dict], robot_type: str,
                  file_size_mb: float) -> "LeRobotWriter | None":
    """A LeRobotWriter, or None after printing why not (the destination is not empty)."""
    try:
        return LeRobotWriter(root, fps, features, robot_type=robot_type, file_size_mb=file_size_mb)
    except FileExistsError as e:
        print(f"error: {e}", file=sys.stderr)
        return None


class LeRobotWriter:
    """Writes a LeRobot v3.0 dataset to `root` (which must not exist, or be empty).

    `features` are the data features of info.json (float32 vectors and `image` features); the
    index features are added. Call `add_episode` per episode and `finish` at the end (or `abort`).
    """

    def __init__(
        self,
        root: Path,
        fps: int,
        features: dict[str, dict],
        robot_type: str,
        file_size_mb: float = 100.0,
    ) -> None:
        self.root = Path(root)
        if self.root.exists() and (not self.root.is_dir() or any(self.root.iterdir())):
            raise FileExistsError(f"{self.root}: exists and is not an empty directory")
        self.tmp = self.root.parent / f".{self.root.name}.tmp-{os.getpid()}"
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        (self.tmp / "meta").mkdir(parents=True)
        self.fps = fps
        self.robot_type = robot_type
        self.features = dict(features)
        for name, (dtype, _) in INDEX_FEATURES.items():
            self.features[name] = {"dtype": dtype, "shape": [1], "names": None}
        self.file_size_bytes = file_size_mb * 1e6
        self.schema = pa.schema([(name, self._arrow_type(name, f)) for name, f in self.features.items()])
        self._image_columns = [n for n, f in features.items() if f["dtype"] == "image"]
        self._other_columns = [n for n in self.features if n not in self._image_columns]
        self.tasks: list[str] = []
        self.episodes: list[dict] = []
        self.total_frames = 0
        self._vectors: dict[str, list[np.ndarray]] = {
            n: [] for n, f in features.items() if f["dtype"] == "float32"
        }
        self._writer: pq.ParquetWriter | None = None
        self._file_number = -1
        self._file_bytes = 0.0

    @staticmethod
    def _arrow_type(name: str, feature: dict) -> pa.DataType:
        if name in INDEX_FEATURES:
            return INDEX_FEATURES[name][1]
        if feature["dtype"] == "image":
            return IMAGE_TYPE
        if feature["dtype"] == "float32":
            return pa.list_(pa.float32(), int(np.prod(feature["shape"])))
        raise ValueError(f"feature `{name}`: dtype {feature['dtype']} is not supported")

    def task_index(self, text: str) -> int:
        """The index of a task text, added to the task table when new."""
        if text not in self.tasks:
            self.tasks.append(text)
        return self.tasks.index(text)

    def _open_file(self) -> None:
        if self._writer is not None:
            self._writer.close()
        self._file_number += 1
        chunk, file = divmod(self._file_number, CHUNKS_SIZE)
        path = self.tmp / DATA_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = pq.ParquetWriter(
            path,
            self.schema,
            use_dictionary=self._other_columns,
            write_statistics=self._other_columns,
            write_page_index=True,
        )
        self._file_bytes = 0.0

    def add_episode(self, task: str, vectors: dict[str, np.ndarray], images: dict[str, list[bytes]]) -> int:
        """Appends one episode of `task` (its text): float features as (frames, d) arrays and
        image features as lists of encoded images, one per frame. Returns its episode index."""
        lengths = {len(v) for v in vectors.values()} | {len(v) for v in images.values()}
        if len(lengths) != 1 or 0 in lengths:
            raise ValueError(f"episode columns must have one non-zero length, got {sorted(lengths)}")
        expected = set(self._vectors) | set(self._image_columns)
        if set(vectors) | set(images) != expected:
            raise ValueError(f"episode has columns {sorted(set(vectors) | set(images))}, expected {sorted(expected)}")
        n = lengths.pop()
        episode_index = len(self.episodes)
        task_index = self.task_index(task)
        if self._writer is None or self._file_bytes >= self.file_size_bytes:
            self._open_file()
        frame_index = np.arange(n, dtype=np.int64)
        columns = {}
        for name, values in vectors.items():
            values = np.asarray(values, dtype=np.float32)
            self._vectors[name].append(values)
            width = self.schema.field(name).type.list_size
            columns[name] = pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), width)
        for name, encoded in images.items():
            columns[name] = pa.array([{"bytes": b, "path": None} for b in encoded], type=IMAGE_TYPE)
        columns["timestamp"] = pa.array(frame_index / self.fps, type=pa.float32())
        columns["frame_index"] = pa.array(frame_index)
        columns["episode_index"] = pa.array(np.full(n, episode_index, dtype=np.int64))
        columns["index"] = pa.array(self.total_frames + frame_index)
        columns["task_index"] = pa.array(np.full(n, task_index, dtype=np.int64))
        table = pa.table([columns[f.name] for f in self.schema], schema=self.schema)
        self._writer.write_table(table, row_group_size=n)
        self._file_bytes += table.nbytes
        chunk, file = divmod(self._file_number, CHUNKS_SIZE)
        self.episodes.append(
            {
                "episode_index": episode_index,
                "tasks": [task],
                "length": n,
                "data/chunk_index": chunk,
                "data/file_index": file,
                "dataset_from_index": self.total_frames,
                "dataset_to_index": self.total_frames + n,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
            }
        )
        self.total_frames += n
        return episode_index

    def finish(self, extra_meta: dict[str, dict] | None = None) -> Path:
        """Writes the metadata (and `extra_meta`: file name under meta/ → JSON object), then
        moves the dataset into place. Returns its path."""
        if not self.episodes:
            raise ValueError("no episodes to write")
        self._writer.close()
        self._writer = None
        meta = self.tmp / "meta"
        n = len(self.episodes)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "fps": self.fps,
            "total_episodes": n,
            "total_frames": self.total_frames,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": self.file_size_bytes / 1e6,
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": self.features,
            "splits": {"train": f"0:{n}"},
        }
        (meta / "info.json").write_text(json.dumps(info, indent=2) + "\n")
        stats = {name: feature_stats(np.concatenate(rows)) for name, rows in self._vectors.items()}
        (meta / "stats.json").write_text(json.dumps(stats, indent=2) + "\n")
        pq.write_table(
            pa.table({"task_index": pa.array(range(len(self.tasks)), pa.int64()), "task": self.tasks}),
            meta / "tasks.parquet",
        )
        episodes = pa.Table.from_pylist(
            self.episodes,
            schema=pa.schema(
                [("tasks", pa.list_(pa.string())) if k == "tasks" else (k, pa.int64()) for k in self.episodes[0]]
            ),
        )
        (self.tmp / EPISODES_PATH).parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(episodes, self.tmp / EPISODES_PATH)
        for name, value in (extra_meta or {}).items():
            (meta / name).write_text(json.dumps(value, indent=2) + "\n")
        if self.root.exists():
            self.root.rmdir()
        os.replace(self.tmp, self.root)
        return self.root

    def abort(self) -> None:
        """Removes the temporary directory."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        shutil.rmtree(self.tmp, ignore_errors=True)
