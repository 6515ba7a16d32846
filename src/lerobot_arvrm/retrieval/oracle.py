"""Oracle retrieval (a control): the human windows a perfect retrieval would return.

For a robot sample of Meta-World task X at progress p through its episode (frame / the step of its
first success, ``ARVRMPolicy``'s ``_episode_spans``), the oracle returns J human windows that

* show X's own action: a clip of the generated corpus whose ground truth says the hand performs
  X at that moment (``human.corpus.corpus_actions``: a drawer video's closing performs
  drawer-close, whatever the video's task), and
* end at the clip's frame nearest the same progress through that action (0 when the hand sets
  off, 1 when it lets go: ``human.corpus.action_at``).

The J clips are drawn from every clip that shows X, from a random stream of their own. It needs
what no real corpus has, the generator's ground truth, and so serves only to ask whether AR-VRM's
stage 2 helps once the clips are the right ones at the right moment.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from ..random_streams import stream_seed
from .store import HumanFeatureStore

HUMAN_SIDECAR = "meta/arvrm_human.json"  # arvrm-convert-human's clip list (human.convert)


class OracleError(ValueError):
    """Oracle retrieval cannot label the human windows or the robot samples."""


class OracleRetrieval:
    """Per retrievable human frame, the action on screen and the progress through it.

    Args:
        store: the human dataset's feature store (its rows are the dataset's frames).
        human_root: the human dataset (its ``meta/arvrm_human.json`` names each episode's clip).
        corpus_root: the ``arvrm-make-human-corpus`` root the clips were cut from.
        retrievable: (N,) bool, the frames a window may end at (a hand in view).
    """

    def __init__(self, store: HumanFeatureStore, human_root: Path | str, corpus_root: Path | str, retrievable: np.ndarray):
        from ..human.corpus import action_at, corpus_actions

        sidecar_path = Path(human_root) / HUMAN_SIDECAR
        if not sidecar_path.is_file():
            raise OracleError(
                f"{sidecar_path} is missing: oracle retrieval reads each human episode's clip from it. Convert the "
                "corpus with arvrm-convert-human (or carry the sidecar with arvrm-carry-sidecars after a LeRobot edit)."
            )
        sidecar = json.loads(sidecar_path.read_text())
        clips = {int(e["episode_index"]): e for e in sidecar["episodes"]}
        actions = corpus_actions(corpus_root)
        episode, first = np.asarray(store.episode[:, 0]), np.asarray(store.episode[:, 1])
        self.performs = np.full(len(episode), "", dtype=object)
        self.progress = np.full(len(episode), np.nan)
        for row in np.flatnonzero(retrievable):
            clip = clips.get(int(episode[row]))
            video = Path(clip["video"]).stem if clip else None
            if video not in actions:
                raise OracleError(
                    f"human episode {int(episode[row])} ({clip['video'] if clip else 'not in ' + str(sidecar_path)}) is "
                    f"not a video of the corpus at {corpus_root}: pass the corpus the human dataset was converted from "
                    "(--policy.oracle_corpus_root)."
                )
            truth = action_at(actions[video], clip["start_sec"] + (row - first[row]) / sidecar["fps"])
            if truth is not None:
                self.performs[row], self.progress[row] = truth[0]["performs"], truth[1]
        # {action: {clip (human episode): its frames showing that action}}, for ``frames``
        self._clips_showing: dict[str, dict[int, np.ndarray]] = {}
        for action in set(self.performs) - {""}:
            rows = np.flatnonzero(self.performs == action)
            self._clips_showing[action] = {int(c): rows[episode[rows] == c] for c in np.unique(episode[rows])}
        self._generator = torch.Generator().manual_seed(stream_seed("oracle retrieval"))

    def frames(self, tasks: list[str], progress: np.ndarray, k: int) -> np.ndarray:
        """(B, k) human frames for robot samples of Meta-World ``tasks`` (``drawer-open-v3``) at
        ``progress`` (B,) through their episodes: k distinct clips showing the task's action (with
        replacement when fewer exist), each at its frame nearest that progress."""
        out = np.empty((len(tasks), k), dtype=np.int64)
        for i, (task, p) in enumerate(zip(tasks, progress, strict=True)):
            showing = self._clips_showing.get(task.removesuffix("-v3"))
            if not showing:
                raise OracleError(
                    f"no human clip of the corpus shows {task!r}'s action: oracle retrieval needs the corpus to cover "
                    "every robot task (arvrm-make-human-corpus --tasks)."
                )
            clips = np.array(sorted(showing))
            drawn = clips[torch.randperm(len(clips), generator=self._generator)[: min(k, len(clips))].numpy()]
            if len(drawn) < k:
                drawn = np.resize(drawn, k)
            for j, clip in enumerate(drawn):
                candidates = showing[int(clip)]
                out[i, j] = candidates[np.argmin(np.abs(self.progress[candidates] - p))]
        return out
