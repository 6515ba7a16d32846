"""Pre/post-processing pipelines of the AR-VRM policy.

In: rename -> add batch dim -> device -> normalise (state and action with the dataset's
mean/std; images stay in [0, 1]). Out: unnormalise actions -> CPU. The normaliser's statistics
are written next to the checkpoint (``policy_preprocessor_step_*_normalizer_processor.safetensors``)
and read back by ``--policy.path``, so a loaded policy uses exactly the statistics it trained with.

Hand keypoints (stage 1) are not normalised: they are already in the canonical units (image
fractions and wrist-relative depth / 0.4 m), and a mean/std over zero-filled absent hands would
shift the present ones; the presence mask must stay 0/1.
"""

from collections.abc import Iterable
from typing import Any

import torch
from lerobot.configs import NormalizationMode
from lerobot.processor import NormalizerProcessorStep, PolicyAction, PolicyProcessorPipeline
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from .configuration_arvrm import ARVRMConfig
from .human.keypoints import HAND_KEYPOINTS_KEY, HAND_PRESENT_KEY

UNNORMALISED_KEYS = (HAND_KEYPOINTS_KEY, HAND_PRESENT_KEY)
# The statistics each normalisation mode reads.
STATS_OF_MODE = {
    NormalizationMode.MEAN_STD: ("mean", "std"),
    NormalizationMode.MIN_MAX: ("min", "max"),
    NormalizationMode.QUANTILES: ("q01", "q99"),
    NormalizationMode.QUANTILE10: ("q10", "q90"),
}


class MissingStatsError(ValueError):
    """A feature that the processors normalise has no statistics."""


def missing_stats(config: ARVRMConfig, available: Iterable[str]) -> list[str]:
    """``"<feature>.<stat>"`` entries the normalisation of ``config``'s features needs but
    ``available`` (names such as "action.mean") lacks."""
    have = set(available)
    features = {**config.input_features, **config.output_features}
    needed = [
        f"{key}.{stat}"
        for key, feature in features.items()
        if key not in UNNORMALISED_KEYS
        for stat in STATS_OF_MODE.get(config.normalization_mapping.get(feature.type.value, NormalizationMode.IDENTITY), ())
    ]
    return [name for name in needed if name not in have]


def check_stats(config: ARVRMConfig, available: Iterable[str], source: str) -> None:
    """Refuse to normalise with the identity where statistics are missing (LeRobot's processors
    silently skip such features, so the policy would see raw values: a "blind" policy)."""
    missing = missing_stats(config, available)
    if missing and not config.allow_missing_stats:
        raise MissingStatsError(
            f"{source} has no statistics {missing[:6]}{'...' if len(missing) > 6 else ''}, which ARVRM's processors "
            "need to normalise those features; without them the policy would see raw values. Recompute the "
            "dataset's meta/stats.json (lerobot-edit-dataset --operation.type=recompute_stats), or pass "
            "--policy.allow_missing_stats=true to run without normalising them."
        )


def make_arvrm_pre_post_processors(
    config: ARVRMConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    check_stats(
        config,
        (f"{key}.{stat}" for key, stats in (dataset_stats or {}).items() for stat in stats),
        "The dataset's statistics (dataset_stats)" if dataset_stats else "No dataset statistics were given: it",
    )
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
