"""The retrieved human windows attached to a robot batch.

A robot sample's window of T steps is paired with J human windows of T steps, aligned at their
ends (robot step t <-> human step t; both are padded at their episode start). The collate
(:class:`~lerobot_arvrm.retrieval.collate.RetrievalCollate`) writes them into the batch under
``observation.human.<field>`` (LeRobot's processors pass unknown ``observation.*`` keys through);
inside ``lerobot-train`` the policy retrieves them itself.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

BATCH_PREFIX = "observation.human."


@dataclass
class HumanWindows:
    """Top-J human windows per robot sample (B samples, J windows, T steps).

    Attributes:
        keypoints: (B, J, T, 2, 21, 3) canonical hand keypoints (zeros where absent or padded).
        present: (B, J, T, 2) bool, hand present (False on padded steps).
        step_valid: (B, J, T) bool, False for steps before the clip's first frame.
        cls: (B, J, T, 1, D_img) frozen image features of the egocentric frame.
        patches: (B, J, T, 1, P, D_img) frozen patch features.
        text_embedding: (B, J, D_text) frozen (L2-normalised) embedding of the clip's task string.
        next_keypoints: (B, J, T, 2, 21, 3) keypoints of step t+1 (the replay target).
        next_present: (B, J, T, 2) bool; False where step t+1 is past the clip's end.
        frame_index: (B, J) int64 human dataset index of each window's last frame.
        scores: (B, J) float retrieval similarity (language + visual).
    """

    keypoints: Tensor
    present: Tensor
    step_valid: Tensor
    cls: Tensor
    patches: Tensor
    text_embedding: Tensor
    next_keypoints: Tensor
    next_present: Tensor
    frame_index: Tensor
    scores: Tensor

    def to_batch(self) -> dict[str, Tensor]:
        return {BATCH_PREFIX + f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_batch(cls, batch: dict) -> HumanWindows | None:
        """The windows attached to ``batch``, or None if it has none."""
        keys = [BATCH_PREFIX + f.name for f in fields(cls)]
        found = [k for k in keys if k in batch]
        if not found:
            return None
        if len(found) != len(keys):
            missing = sorted(set(keys) - set(found))
            raise KeyError(f"The batch has human windows but lacks {missing}; attach them with RetrievalCollate.")
        return cls(**{f.name: batch[BATCH_PREFIX + f.name] for f in fields(cls)})

    def flatten(self) -> HumanWindows:
        """Merge B and J: every (B, J, ...) field becomes (B * J, ...)."""
        return HumanWindows(**{f.name: getattr(self, f.name).flatten(0, 1) for f in fields(self)})

    def select(self, rows: Tensor) -> HumanWindows:
        """The windows at ``rows`` of a flattened (N, ...) set: every field indexed on dim 0."""
        return HumanWindows(**{f.name: getattr(self, f.name)[rows] for f in fields(self)})

    def distinct(self) -> tuple[HumanWindows, Tensor]:
        """A flattened set's distinct windows and, per window, its row among them: ``(unique,
        inverse)`` with ``unique.select(inverse)`` equal to ``self``. A window is named by its
        last frame's dataset index (``frame_index``), which fixes all its fields."""
        _, inverse = torch.unique(self.frame_index, return_inverse=True)
        rows = torch.arange(len(inverse), device=inverse.device)
        first = torch.full((int(inverse.max()) + 1,), len(inverse), device=inverse.device, dtype=rows.dtype)
        first = first.scatter_reduce(0, inverse, rows, reduce="amin")
        return self.select(first), inverse

    def to(self, device: torch.device | str) -> HumanWindows:
        return HumanWindows(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})
