"""LeRobot's own policy tests (tests/policies/test_policies.py), ported for ``arvrm``.

LeRobot builds every policy from ``make_policy_config(name)`` with no arguments; here the two
frozen encoders are the offline ones (the default hub encoders cannot be downloaded offline, as
ACT's default backbone cannot), and everything else is ARVRMConfig's default. ``test_policy``
adds the ``task`` string that ``lerobot-eval`` supplies from the env's ``task_description`` (the
original drops it "for backward compatibility"; ARVRM is language-conditioned).
"""

import pytest
import torch
from lerobot.configs.types import FeatureType
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import get_policy_class, make_policy, make_policy_config, make_pre_post_processors
from lerobot.utils.feature_utils import dataset_to_policy_features
from synthetic import make_robot_dataset

OFFLINE = dict(text_encoder="offline:minilm", image_encoder="offline:efficientnet_lite0", device="cpu")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("robot") / "data"
    make_robot_dataset(root, episodes=2, frames=12, cameras=("observation.images.front",))
    return LeRobotDataset("local/synthetic", root=root)


def default_config(meta):
    config = make_policy_config("arvrm", **OFFLINE)
    features = dataset_to_policy_features(meta.features)
    config.output_features = {k: ft for k, ft in features.items() if ft.type is FeatureType.ACTION}
    config.input_features = {k: ft for k, ft in features.items() if k not in config.output_features}
    return config


def test_policy_defaults(dataset):
    config = default_config(dataset.meta)
    assert config.human_branch == "none"  # "auto" without human data
    get_policy_class("arvrm")(config)


def test_auto_is_pretraining_only_even_with_human_data_as_the_changes_round_decided(caplog):
    """No AR configuration beat pretraining only on the changes round, so by its pre-registered rule
    auto trains L_state alone when a human dataset is given, and says the AR branch is one flag away."""
    import logging

    with caplog.at_level(logging.WARNING):
        config = make_policy_config("arvrm", **OFFLINE, human_root="/data/human", human_repo_id="local/human")
    assert config.human_branch == "none" and not config.uses_human_clips
    assert "--policy.human_branch=ar" in caplog.text
    assert make_policy_config("arvrm", **OFFLINE, human_root="/data/human", human_branch="ar").human_branch == "ar"


def test_save_and_load_pretrained(dataset, tmp_path):
    config = default_config(dataset.meta)
    policy_cls = get_policy_class("arvrm")
    policy = policy_cls(config)
    policy.save_pretrained(tmp_path / "policy")
    loaded = policy_cls.from_pretrained(tmp_path / "policy", config=config)
    torch.testing.assert_close(list(policy.parameters()), list(loaded.parameters()), rtol=0, atol=0)


def test_policy(dataset):
    """One training step through LeRobot's factory, then an action for an env-style observation."""
    config = make_policy_config("arvrm", **OFFLINE)
    policy = make_policy(config, ds_meta=dataset.meta)
    windowed = LeRobotDataset(
        dataset.repo_id, root=dataset.root, delta_timestamps=resolve_delta_timestamps(config, dataset.meta)
    )
    preprocessor, postprocessor = make_pre_post_processors(config, dataset_stats=dataset.meta.stats)
    loader = torch.utils.data.DataLoader(windowed, batch_size=2, shuffle=True)
    batch = preprocessor(next(iter(loader)))
    policy.train()
    loss, _ = policy.forward(batch)
    loss.backward()
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    optimizer.step()
    assert torch.isfinite(loss)

    policy.eval()
    policy.reset()
    frame = dataset[0]
    observation = {k: frame[k][None] for k in ("observation.images.front", "observation.state")}
    observation["task"] = [frame["task"]]
    action = postprocessor(policy.select_action(preprocessor(observation)))
    assert action.shape == (1, 4) and torch.isfinite(action).all()
