"""Shared fixtures: tiny frozen encoders built by the tests themselves and small policy configs."""

import os

# Before torch loads OpenMP: on a 2-core machine whose other core is busy, spinning OpenMP
# barriers make every small op wait milliseconds (the Makefile sets the same).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402
import torch  # noqa: E402

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402

from lerobot_arvrm import ARVRMConfig, ARVRMPolicy  # noqa: E402
from lerobot_arvrm.human.keypoints import KEYPOINT_FEATURE_SHAPE, keypoints_to_feature  # noqa: E402

IMAGE_SIZE = 32


@pytest.fixture(scope="session")
def tiny_vit_dir(tmp_path_factory) -> str:
    """A randomly initialised ViT-MAE saved with save_pretrained: exercises the real loading path."""
    from transformers import ViTMAEConfig, ViTMAEModel

    torch.manual_seed(0)
    config = ViTMAEConfig(
        image_size=IMAGE_SIZE,
        patch_size=8,
        hidden_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        intermediate_size=64,
        mask_ratio=0.0,
    )
    path = tmp_path_factory.mktemp("tiny_vit_mae")
    ViTMAEModel(config).save_pretrained(path)
    return str(path)


def small_config(image_encoder: str, cameras=("observation.images.front",), **overrides) -> ARVRMConfig:
    """A 2-layer, 32-wide ARVRM over 4-d state/action and 32x32 cameras."""
    fields = dict(
        text_encoder="offline:minilm",
        image_encoder=image_encoder,
        image_encoder_size=IMAGE_SIZE,
        dim_model=32,
        n_layers=2,
        n_heads=2,
        history_length=4,
        resampler_depth=1,
        resampler_heads=2,
        resampler_dim_head=8,
        resampler_num_latents=3,
        dropout=0.0,
        random_shift_ratio=0.0,
        human_branch="none",
        keypoint_encoder_channels=(8, 16, 16),
        keypoint_encoder_blocks=1,
        device="cpu",
        push_to_hub=False,
    )
    fields.update(overrides)
    config = ARVRMConfig(**fields)
    config.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (4,))}
    for key in cameras:
        config.input_features[key] = PolicyFeature(FeatureType.VISUAL, (3, IMAGE_SIZE, IMAGE_SIZE))
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
    return config


@pytest.fixture(scope="session")
def tiny_human_root(tmp_path_factory):
    """A small human LeRobotDataset (as arvrm-convert-human writes) for stage-2 policies whose
    tests attach their own human windows: a stage-2 run needs its human dataset to exist."""
    from synthetic import make_human_dataset

    root = tmp_path_factory.mktemp("human_data") / "human"
    make_human_dataset(root, episodes=2, frames=4)
    return root


@pytest.fixture
def make_policy(tiny_vit_dir):
    def build(**kwargs) -> ARVRMPolicy:
        torch.manual_seed(0)
        return ARVRMPolicy(small_config(tiny_vit_dir, **kwargs))

    return build


def random_batch(config: ARVRMConfig, batch_size: int = 2, time: int | None = None, seed: int = 0) -> dict:
    """A training-style batch with a time axis (or a single step when ``time`` is 0)."""
    g = torch.Generator().manual_seed(seed)
    t = config.history_length if time is None else time
    lead = (batch_size, t) if t else (batch_size,)
    batch = {
        "observation.state": torch.randn(*lead, 4, generator=g),
        "action": torch.randn(*lead, 4, generator=g),
        "task": ["pick up the red block", "open the drawer"][:batch_size] * (batch_size // 2 or 1),
    }
    batch["task"] = (batch["task"] * batch_size)[:batch_size]
    for key in config.image_features:
        batch[key] = torch.rand(*lead, 3, IMAGE_SIZE, IMAGE_SIZE, generator=g)
    if t:
        batch["observation.state_is_pad"] = torch.zeros(batch_size, t, dtype=torch.bool)
        batch["action_is_pad"] = torch.zeros(batch_size, t, dtype=torch.bool)
    return batch


HUMAN_CAMERA = "observation.images.ego"


def small_human_config(image_encoder: str, **overrides) -> ARVRMConfig:
    """``small_config``'s architecture for stage 1 on a human dataset (one camera, hand keypoints)."""
    config = small_config(image_encoder, cameras=(HUMAN_CAMERA,), **{"stage": "pretrain", **overrides})
    config.input_features = {
        HUMAN_CAMERA: PolicyFeature(FeatureType.VISUAL, (3, IMAGE_SIZE, IMAGE_SIZE)),
        "observation.hand_keypoints": PolicyFeature(FeatureType.STATE, KEYPOINT_FEATURE_SHAPE),
        "observation.hand_present": PolicyFeature(FeatureType.STATE, (2,)),
    }
    config.output_features = {}
    return config


def moving_hands(batch_size: int, steps: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Keypoints of hands translating at a constant, per-sample velocity: (B, T, 2, 21, 3), (B, T, 2).

    The next step is predictable from the history, so a model that learns lowers its error.
    """
    g = torch.Generator().manual_seed(seed)
    shape = torch.rand(batch_size, 1, 2, 21, 3, generator=g) * 0.1
    start = torch.rand(batch_size, 1, 2, 1, 3, generator=g) * 0.5 + 0.2
    velocity = (torch.rand(batch_size, 1, 2, 1, 3, generator=g) - 0.5) * 0.05
    t = torch.arange(steps, dtype=torch.float32).view(1, steps, 1, 1, 1)
    keypoints = start + shape + velocity * t
    present = torch.ones(batch_size, steps, 2, dtype=torch.bool)
    present[0, :, 0] = False  # sample 0 shows only its right hand
    keypoints = keypoints * present[..., None, None]
    return keypoints, present


def random_human_batch(config: ARVRMConfig, batch_size: int = 2, seed: int = 0) -> dict:
    """A stage-1 training batch: T+1 steps of frames, keypoints (stored flat) and presence."""
    g = torch.Generator().manual_seed(seed)
    steps = config.history_length + 1
    keypoints, present = moving_hands(batch_size, steps, seed)
    pad = torch.zeros(batch_size, steps, dtype=torch.bool)
    return {
        HUMAN_CAMERA: torch.rand(batch_size, steps, 3, IMAGE_SIZE, IMAGE_SIZE, generator=g),
        "observation.hand_keypoints": keypoints_to_feature(keypoints),
        "observation.hand_present": present.float(),
        "observation.hand_keypoints_is_pad": pad,
        "observation.hand_present_is_pad": pad.clone(),
        "task": (["pick up a cup", "open a drawer"] * batch_size)[:batch_size],
    }


def random_human_windows(policy: ARVRMPolicy, batch_size: int, num_windows: int, seed: int = 0):
    """Retrieved human windows as RetrievalCollate attaches them, with random frame features."""
    from lerobot_arvrm.retrieval.windows import HumanWindows

    g = torch.Generator().manual_seed(seed)
    t = policy.config.history_length
    b, j = batch_size, num_windows
    keypoints, present = moving_hands(b * j, t + 1, seed)
    dim, patches = policy.image_encoder.out_dim, policy.image_encoder.num_patches
    step_valid = torch.ones(b, j, t, dtype=torch.bool)
    step_valid[0, 0, :2] = False  # a window at its clip's start
    unflat = lambda x: x.view(b, j, *x.shape[1:])  # noqa: E731
    return HumanWindows(
        keypoints=unflat(keypoints[:, :t]),
        present=unflat(present[:, :t]) & step_valid[..., None],
        step_valid=step_valid,
        cls=torch.randn(b, j, t, 1, dim, generator=g),
        patches=torch.randn(b, j, t, 1, patches, dim, generator=g),
        text_embedding=torch.nn.functional.normalize(torch.randn(b, j, policy.text_encoder.out_dim, generator=g), dim=-1),
        next_keypoints=unflat(keypoints[:, 1:]),
        next_present=unflat(present[:, 1:]) & step_valid[..., None],
        # windows of distinct frames, as a store's windows of one frame index share its keypoints
        frame_index=(torch.arange(b * j) * (t + 1) + t - 1).view(b, j),
        scores=torch.rand(b, j, generator=g),
    )
