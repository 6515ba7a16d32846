"""Frozen-encoder features of every frame of a human dataset, computed once and kept on disk.

Stage 2 reads human windows at every training step: their keypoints, their frames' frozen image
features (the resampler and projections are trainable, the encoder is not) and their task
embedding. Decoding video and running the image encoder per step would cost more than the
robot forward itself, so the store encodes each frame once, up front, and training gathers
windows from memory-mapped arrays.

Layout, next to the dataset: ``<human root>/arvrm_features/<fingerprint>/``

=================== ==================== ===================================================
file                dtype, shape         content
=================== ==================== ===================================================
``spec.json``                            what the features were computed with (encoders)
                                         and from (the task strings, the dataset's files);
                                         its hash names the directory
``cls.npy``         float16 (N, D)       image encoder's global feature per frame
``patches.npy``     float16 (N, P, D)    patch features per frame
``keypoints.npy``   float32 (N, 2,21,3)  canonical hand keypoints
``present.npy``     bool (N, 2)          hand presence
``episode.npy``     int64 (N, 3)         per frame: episode index, first and end (exclusive)
                                         global frame index of its episode
``text_id.npy``     int64 (N,)           row of the frame's task in ``texts.npy``
``texts.npy``       float32 (U, D_text)  L2-normalised text embedding of every task
``tasks.json``                           the U task strings
=================== ==================== ===================================================

N frames, U distinct tasks. Size: about ``2 * P * D`` bytes per frame (EfficientNet-Lite0 at 128
px: 16 x 1280 -> 41 KB; MAE ViT-B/16: 196 x 768 -> 301 KB), so a corpus of Ego4D's size needs a
subset or a smaller patch grid; the build prints the size before it starts.

The store is keyed on what it encodes: the encoders (their specs, settings and a hash of their
weights, so new weights in a named directory or package count), the task strings
(edited in place, as LeRobot's ``modify_tasks`` does, they change the key) and the frames'
identity, the size and mtime of every file of the dataset (``resumable.dataset_digest``) except
the two that no stored feature depends on: LeRobot's ``meta/stats.json`` (``recompute_stats``
rewrites it) and the project's own ``meta/arvrm_*.json`` sidecars (``arvrm-carry-sidecars``
rewrites them). A dataset whose frames, episodes or tasks changed therefore gets a new store, and
a metadata edit keeps the one it has; once a new store is complete, the stores it supersedes (same
dataset and encoders, other content or an older format) are deleted, so a dataset keeps one store
per encoder set.

Building is resumable: frames are encoded in chunks, each written atomically to ``chunks/``
under a work directory and skipped on a rerun; the finished store is moved into place in one
rename, so a store directory is always complete.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..human.keypoints import HAND_KEYPOINTS_KEY, HAND_PRESENT_KEY, keypoints_from_feature
from ..resumable import SIDECAR_GLOB, atomic_write_json, atomic_write_npz, dataset_digest, fsync_dir
from .windows import HumanWindows

FORMAT_VERSION = 3  # 2: keyed on content (tasks, files), not on counts; 3: not on stats or sidecars, on weights
# Files of the dataset that no stored feature is computed from (module docstring).
NOT_ENCODED = ("meta/stats.json", f"meta/{SIDECAR_GLOB}")
CHUNK_FRAMES = 1024
ARRAYS = ("cls", "patches", "keypoints", "present", "episode", "text_id")


class HumanFeatureStore:
    """Memory-mapped per-frame features of a human dataset (see the module docstring)."""

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        self.spec = json.loads((self.directory / "spec.json").read_text())
        load = lambda name: np.load(self.directory / f"{name}.npy", mmap_mode="r")  # noqa: E731
        self.cls, self.patches = load("cls"), load("patches")
        self.keypoints, self.present = load("keypoints"), load("present")
        self.episode, self.text_id = load("episode"), load("text_id")
        self.text_embeddings = np.load(self.directory / "texts.npy")
        self.tasks: list[str] = json.loads((self.directory / "tasks.json").read_text())

    def __len__(self) -> int:
        return len(self.cls)

    # ------------------------------------------------------------------ windows
    def windows(self, frame_index: np.ndarray, window: int, scores: np.ndarray) -> HumanWindows:
        """Gather the windows of ``window`` steps ending at each frame of ``frame_index`` (B, J)."""
        b, j = frame_index.shape
        last = frame_index.reshape(-1).astype(np.int64)
        first_of_episode, end_of_episode = self.episode[last, 1], self.episode[last, 2]
        offsets = np.arange(window - 1, -1, -1)
        steps = last[:, None] - offsets[None]  # (BJ, T), the window ends at `last`
        valid = steps >= first_of_episode[:, None]
        steps = np.where(valid, steps, last[:, None])  # any in-episode row; zeroed below
        nxt = steps + 1
        next_ok = valid & (nxt < end_of_episode[:, None])
        nxt = np.where(next_ok, nxt, steps)

        def gather(array: np.ndarray, rows: np.ndarray, ok: np.ndarray, dtype=None) -> Tensor:
            out = torch.from_numpy(np.ascontiguousarray(array[rows.reshape(-1)])).view(*rows.shape, *array.shape[1:])
            out = out.to(dtype) if dtype is not None else out
            mask = torch.from_numpy(ok).view(*ok.shape, *([1] * (out.ndim - ok.ndim)))
            return torch.where(mask, out, torch.zeros((), dtype=out.dtype))

        shape = lambda x: x.view(b, j, *x.shape[1:])  # noqa: E731
        return HumanWindows(
            keypoints=shape(gather(self.keypoints, steps, valid)),
            present=shape(gather(self.present, steps, valid)),
            step_valid=shape(torch.from_numpy(valid)),
            cls=shape(gather(self.cls, steps, valid, torch.float32)).unsqueeze(3),
            patches=shape(gather(self.patches, steps, valid, torch.float32)).unsqueeze(3),
            text_embedding=torch.from_numpy(self.text_embeddings[self.text_id[last]]).view(b, j, -1),
            next_keypoints=shape(gather(self.keypoints, nxt, next_ok)),
            next_present=shape(gather(self.present, nxt, next_ok)),
            frame_index=torch.from_numpy(last).view(b, j),
            scores=torch.as_tensor(scores, dtype=torch.float32).view(b, j),
        )

    # ------------------------------------------------------------------ building
    @classmethod
    def build_or_load(
        cls,
        repo_id: str,
        root: str | Path | None,
        text_encoder,
        image_encoder,
        *,
        image_encoder_spec: str,
        text_encoder_spec: str,
        batch_size: int = 64,
        progress: bool = True,
    ) -> HumanFeatureStore:
        """The store of this dataset and these encoders: loaded if it exists, else built."""
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        dataset = LeRobotDataset(repo_id, root=root)
        camera = _single_camera(dataset)
        spec = {
            "format_version": FORMAT_VERSION,
            "repo_id": repo_id,
            "total_frames": dataset.meta.total_frames,
            "total_episodes": dataset.meta.total_episodes,
            "fps": dataset.meta.fps,
            "camera": camera,
            "image_encoder": image_encoder_spec,
            "image_encoder_size": image_encoder.image_size,
            "text_encoder": text_encoder_spec,
            # the weights themselves: a spec names a directory or a package, whose content may change
            "encoder_weights": [_weights_digest(image_encoder), _weights_digest(text_encoder)],
            "content": _content_digest(Path(dataset.root), _task_strings(dataset)),
            "encoder_dtype": str(image_encoder.compute_dtype),  # bf16 features differ from fp32 ones
        }
        digest = hashlib.sha1(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]
        base = Path(dataset.root) / "arvrm_features"
        final = base / digest
        if (final / "spec.json").is_file():
            return cls(final)
        work = base / f".{digest}.work"
        work.mkdir(parents=True, exist_ok=True)
        _build(dataset, camera, spec, work, text_encoder, image_encoder, batch_size, progress)
        final.parent.mkdir(parents=True, exist_ok=True)
        (work / "store").rename(final)
        fsync_dir(base)
        shutil.rmtree(work)
        _remove_superseded(base, spec, keep=final)
        return cls(final)


def _weights_digest(module) -> str:
    """sha1 of a module's parameters and buffers (names, dtypes, shapes, bytes): which weights encoded the features."""
    digest = hashlib.sha1()
    for name, tensor in sorted(module.state_dict().items()):
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)};".encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    return digest.hexdigest()


def _content_digest(root: Path, tasks: list[str]) -> str:
    """A hash of the task strings and of the stamps of the files the features come from (module docstring)."""
    return hashlib.sha1(json.dumps([tasks, dataset_digest(root, ignore=NOT_ENCODED)]).encode()).hexdigest()


def _remove_superseded(base: Path, spec: dict, keep: Path) -> None:
    """Delete the complete stores of this dataset and these encoders made from other content.

    Only directories whose ``spec.json`` differs from ``spec`` in ``content``, ``format_version`` or
    ``encoder_weights`` alone (the weights a spec named before it was overwritten): stores of other
    encoders may still be used by other configs, and anything else is not ours.
    """
    superseding = ("content", "format_version", "encoder_weights")
    same_key = {k: v for k, v in spec.items() if k not in superseding}
    for directory in base.iterdir():
        if directory == keep or directory.name.startswith(".") or not directory.is_dir():
            continue
        try:
            other = json.loads((directory / "spec.json").read_text())
        except (OSError, ValueError):
            continue
        if isinstance(other, dict) and {k: v for k, v in other.items() if k not in superseding} == same_key:
            logging.info("Removing the superseded feature store %s", directory)
            shutil.rmtree(directory, ignore_errors=True)


def _single_camera(dataset) -> str:
    cameras = dataset.meta.camera_keys
    missing = [k for k in (HAND_KEYPOINTS_KEY, HAND_PRESENT_KEY) if k not in dataset.meta.features]
    if missing or len(cameras) != 1:
        raise ValueError(
            f"{dataset.root}: not a human keypoint dataset (needs one camera, {HAND_KEYPOINTS_KEY} and "
            f"{HAND_PRESENT_KEY}; it has cameras {cameras} and lacks {missing}). Make it with arvrm-convert-human "
            "and point --policy.human_root / --policy.human_repo_id at it."
        )
    return cameras[0]


@torch.no_grad()
def _build(dataset, camera, spec, work: Path, text_encoder, image_encoder, batch_size, progress) -> None:
    from tqdm.auto import tqdm

    n = dataset.meta.total_frames
    probe_cls, probe_patches = image_encoder(dataset[0][camera][None].float())
    per_frame = 2 * (probe_cls.numel() + probe_patches.numel())  # float16
    logging.info(
        "Encoding %d human frames once for retrieval (%.1f MB of features) into %s", n, n * per_frame / 2**20, work
    )
    chunks = work / "chunks"
    chunks.mkdir(exist_ok=True)
    bar = tqdm(total=n, desc="human frame features", unit="frame", disable=not progress, dynamic_ncols=True)
    for start in range(0, n, CHUNK_FRAMES):
        stop = min(n, start + CHUNK_FRAMES)
        path = chunks / f"chunk_{start:09d}.npz"
        if not path.is_file():
            atomic_write_npz(path, _encode_chunk(dataset, camera, range(start, stop), image_encoder, batch_size))
        bar.update(stop - start)
    bar.close()

    store = work / "store"
    if store.exists():
        shutil.rmtree(store)  # a kill while assembling: assemble again from the chunks
    store.mkdir()
    parts = [np.load(p) for p in sorted(chunks.glob("chunk_*.npz"))]
    episode_index = np.concatenate([p["episode_index"] for p in parts])
    bounds = _episode_bounds(episode_index)
    arrays = {name: np.concatenate([p[name] for p in parts]) for name in ("cls", "patches", "keypoints", "present", "text_id")}
    arrays["episode"] = np.stack([episode_index, *bounds], axis=1)
    for name in ARRAYS:
        np.save(store / f"{name}.npy", arrays[name])
    tasks = _task_strings(dataset)
    np.save(store / "texts.npy", text_encoder(tasks).float().cpu().numpy())
    atomic_write_json(store / "tasks.json", tasks)
    atomic_write_json(store / "spec.json", spec)  # written last: its presence marks a complete store


def _encode_chunk(dataset, camera: str, rows: range, image_encoder, batch_size: int) -> dict[str, np.ndarray]:
    out = {k: [] for k in ("cls", "patches", "keypoints", "present", "episode_index", "text_id")}
    for lo in range(rows.start, rows.stop, batch_size):
        items = [dataset[i] for i in range(lo, min(rows.stop, lo + batch_size))]
        images = torch.stack([it[camera] for it in items]).float()
        if images.max() > 1.0:  # uint8 frames
            images = images / 255.0
        cls, patches = image_encoder(images)
        out["cls"].append(cls.half().numpy())
        out["patches"].append(patches.half().numpy())
        out["keypoints"].append(keypoints_from_feature(torch.stack([it[HAND_KEYPOINTS_KEY] for it in items])).float().numpy())
        out["present"].append(torch.stack([it[HAND_PRESENT_KEY] for it in items]).numpy() > 0.5)
        out["episode_index"].append(np.array([int(it["episode_index"]) for it in items], dtype=np.int64))
        out["text_id"].append(np.array([int(it["task_index"]) for it in items], dtype=np.int64))
    return {k: np.concatenate(v) for k, v in out.items()}


def _episode_bounds(episode_index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: the global index of its episode's first frame and one past its last."""
    change = np.flatnonzero(np.diff(episode_index)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(episode_index)]])
    lengths = ends - starts
    return np.repeat(starts, lengths), np.repeat(ends, lengths)


def _task_strings(dataset) -> list[str]:
    """Task strings ordered by task_index (rows of texts.npy)."""
    tasks = dataset.meta.tasks  # DataFrame: index = task string, column task_index
    ordered = sorted(zip(tasks["task_index"].tolist(), tasks.index.tolist(), strict=True))
    if [i for i, _ in ordered] != list(range(len(ordered))):
        raise ValueError(f"{dataset.root}/meta/tasks.parquet: task_index is not 0..{len(ordered) - 1}")
    return [t for _, t in ordered]
