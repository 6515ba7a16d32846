"""Pre/post-processing pipelines of the AR-VRM policy.

In: rename -> add batch dim -> device -> normalise (state and action with the dataset's
mean/std; images stay in [0, 1]). Out: unnormalise actions -> CPU. The normaliser's statistics
are written next to the checkpoint (``policy_preprocessor_step_*_normalizer_processor.safetensors``)
and read back by ``--policy.path``, so a loaded policy uses exactly the statistics it trained with.

Hand keypoints (stage 1) are not normalised: they are already in the canonical A3 units (image
fractions and wrist-relative depth / 0.4 m), and a mean/std over zero-filled absent hands would
shift the present ones; the presence mask must stay 0/1.
"""

from typing import Any

import torch
from lerobot.processor import NormalizerProcessorStep, PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from .configuration_arvrm import ARVRMConfig
from .human.keypoints import HAND_KEYPOINTS_KEY, HAND_PRESENT_KEY

UNNORMALISED_KEYS = (HAND_KEYPOINTS_KEY, HAND_PRESENT_KEY)


def make_arvrm_pre_post_processors(
    config: ARVRMConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    steps = make_default_policy_processor_steps(config, dataset_stats, normalizer_device=config.device)
    features = {**config.input_features, **config.output_features}
    normalize = NormalizerProcessorStep(
        features={k: v for k, v in features.items() if k not in UNNORMALISED_KEYS},
        norm_map=config.normalization_mapping,
        stats=dataset_stats,
        device=config.device,
    )
    return make_policy_processor_pipelines(
        input_steps=[steps.rename_observations, steps.add_batch_dim, steps.to_device, normalize],
        output_steps=[steps.unnormalize, steps.to_cpu],
    )
