"""Stage 2's source of human windows: the feature store of the human dataset plus its search index."""

from __future__ import annotations

import fcntl
import logging
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..random_streams import stream_seed
from .oracle import OracleRetrieval
from .search import HumanWindowIndex
from .store import HumanFeatureStore
from .windows import HumanWindows

logger = logging.getLogger(__name__)


class HumanClipSource:
    """Retrieves the top-J human windows for robot windows and gathers them."""

    def __init__(
        self,
        store: HumanFeatureStore,
        index: HumanWindowIndex,
        num_retrieved: int,
        window: int,
        mode: str = "similarity",
        oracle: OracleRetrieval | None = None,
    ):
        self.store, self.index = store, index
        self.num_retrieved, self.window = num_retrieved, window
        self.mode = mode  # ARVRMConfig.retrieval_mode
        self.oracle = oracle  # mode "oracle": the ground truth of every human frame
        # "random": the draws come from a stream of their own (the global one stays the rows' own).
        self._random_generator = torch.Generator().manual_seed(stream_seed("random retrieval"))

    @classmethod
    def open(cls, config, text_encoder, image_encoder) -> HumanClipSource:
        """The store (built on first use) and index of ``config.human_root`` / ``human_repo_id``."""
        if not (config.human_root or config.human_repo_id):
            raise ValueError(
                "No human dataset: pass --policy.human_root=<dir> (and --policy.human_repo_id=<id>) of a "
                "dataset made by arvrm-convert-human."
            )
        repo_id = config.human_repo_id or f"local/{Path(config.human_root).name}"
        with _building_lock(_dataset_root(config.human_root, repo_id)):
            return cls._open(config, repo_id, text_encoder, image_encoder)

    @classmethod
    def _open(cls, config, repo_id: str, text_encoder, image_encoder) -> HumanClipSource:
        store = HumanFeatureStore.build_or_load(
            repo_id,
            config.human_root,
            text_encoder,
            image_encoder,
            image_encoder_spec=config.image_encoder,
            text_encoder_spec=config.text_encoder,
        )
        # Built once and saved next to the features (under the human dataset), one per backend.
        index = HumanWindowIndex.load_or_build(
            store.directory / f"index_{config.retrieval_backend}",
            store.text_embeddings,
            store.text_id,
            store.cls,
            store.episode[:, 0],
            window=config.history_length,
            shortlist=config.retrieval_shortlist,
            backend=config.retrieval_backend,
            vis_sum_normalize=config.retrieval_vis_sum_normalize,
            language_margin=config.retrieval_language_margin,
            phase_weight=config.retrieval_phase_weight,
            # A window is retrieved for the hand motion it ends with: its last frame needs a hand.
            valid_units=torch.from_numpy(store.present.any(-1).copy()),
        )
        if index.shortlist >= index.num_units and not config.retrieval_vis_sum_normalize and index.language_margin is None:
            # The paper's ~1k shortlist is ~0.1% of Ego4D; one that holds every window leaves the
            # choice to the visual sum (up to T times the language cosine), whatever the instruction.
            logger.warning(
                "retrieval_shortlist=%d covers all %d human windows of %s, so the language term "
                "barely counts (the visual sum spans up to %d): pass a smaller "
                "--policy.retrieval_shortlist (e.g. %d) or --policy.retrieval_vis_sum_normalize=true.",
                index.shortlist, index.num_units, config.human_root or repo_id, config.history_length,
                max(config.num_retrieved, index.num_units // 10),
            )  # fmt: skip
        oracle = None
        if config.retrieval_mode == "oracle":
            oracle = OracleRetrieval(
                store, _dataset_root(config.human_root, repo_id), config.oracle_corpus_root, store.present.any(-1)
            )
        return cls(store, index, config.num_retrieved, config.history_length, config.retrieval_mode, oracle)

    @torch.no_grad()
    def retrieve(self, lang: Tensor, robot_cls: Tensor, step_valid: Tensor, progress=None) -> HumanWindows:
        """Top-J windows for each robot window.

        Args:
            lang: (B, D_text) the robot instructions' frozen embedding.
            robot_cls: (B, T, D_img) camera 0's frozen global feature per step.
            step_valid: (B, T) bool, False at padded steps.
            progress: (B,) the robot samples' progress through their episodes, for the index's
                phase weight (``HumanWindowIndex``), or None.
        Returns:
            :class:`HumanWindows` with J = ``num_retrieved``, on the device of ``lang``. In mode
            "random" they are drawn uniformly (with replacement) from the retrievable windows, and
            their scores are 0.
        """
        if self.mode == "random":
            units = self.index.units_by_text
            drawn = torch.randint(len(units), (len(lang), self.num_retrieved), generator=self._random_generator)
            frames, scores = units[drawn].numpy(), np.zeros(drawn.shape, dtype=np.float32)
        else:
            found = self.index.search(lang.float().cpu(), robot_cls.float().cpu(), step_valid.cpu(), k=self.num_retrieved,
                                      query_progress=progress)  # fmt: skip
            frames, scores = found.frame_indices.numpy(), found.scores.numpy()
        return self.store.windows(frames, self.window, scores).to(lang.device)

    def retrieve_oracle(self, tasks: list[str], progress: np.ndarray, device: torch.device) -> HumanWindows:
        """Mode "oracle": J windows for robot samples of Meta-World ``tasks`` at ``progress`` (B,)
        through their episodes (``OracleRetrieval.frames``); their scores are 0."""
        frames = self.oracle.frames(tasks, progress, self.num_retrieved)
        return self.store.windows(frames, self.window, np.zeros(frames.shape, dtype=np.float32)).to(device)


def _dataset_root(human_root: str | None, repo_id: str) -> Path:
    from lerobot.utils.constants import HF_LEROBOT_HOME

    return Path(human_root) if human_root else HF_LEROBOT_HOME / repo_id


@contextmanager
def _building_lock(dataset_root: Path):
    """Hold the human dataset's feature-building lock: the processes of a multi-process run (and
    separate runs on one human dataset) open the source at the same time, and the first builds
    the store and index while the others wait, then load them. Without it each process would
    build them, and one's clean-up deleted another's work in progress."""
    features = dataset_root / "arvrm_features"
    features.mkdir(parents=True, exist_ok=True)
    with open(features / ".build.lock", "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            logger.info("Waiting for another process to finish the retrieval features in %s", features)
            fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
