"""Pre/post-processing pipelines of the AR-VRM policy.

In: rename -> add batch dim -> device -> normalise (state and action with the dataset's
mean/std; images stay in [0, 1]). Out: unnormalise actions -> CPU. The normaliser's statistics
are written next to the checkpoint (``policy_preprocessor_step_*_normalizer_processor.safetensors``)
and read back by ``--policy.path``, so a loaded policy uses exactly the statistics it trained with.
"""

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from .configuration_arvrm import ARVRMConfig


def make_arvrm_pre_post_processors(
    config: ARVRMConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
