"""Retrieval-augmented collate: robot samples in, robot batch with the top-J human windows out.

For a plain ``torch.utils.data.DataLoader`` over a robot ``LeRobotDataset`` (with the policy's
``delta_timestamps``)::

    loader = DataLoader(robot_dataset, batch_size=8, collate_fn=RetrievalCollate(policy))
    batch = next(iter(loader))   # robot keys + observation.human.* (see retrieval.windows)
    loss, _ = policy.forward(preprocessor(batch))

``lerobot-train`` has no collate hook, so there the policy does the
same retrieval itself inside ``forward`` on the collated batch, from the camera-0 features that
its forward computes anyway. Both paths score the same language and frame features, so they pick
the same windows (unless random-shift augmentation is on: forward then scores the shifted frames).

Use ``num_workers=0``, or workers started with ``fork``: the collate holds the policy's frozen
encoders and the memory-mapped feature store, which ``spawn`` would copy into every worker.
"""

from __future__ import annotations

from torch.utils.data import default_collate


class RetrievalCollate:
    def __init__(self, policy):
        if not policy.config.uses_human_clips:
            raise ValueError(
                f"RetrievalCollate needs a stage-2 policy with human_branch 'ar' or 'replay' "
                f"(got stage={policy.config.stage!r}, human_branch={policy.config.human_branch!r})."
            )
        self.policy = policy

    def __call__(self, samples: list[dict]) -> dict:
        batch = default_collate(samples)
        batch.update(self.policy.retrieve_human_windows(batch).to_batch())
        return batch
