"""AR-VRM (ICCV 2025) as a LeRobot policy plugin: ``lerobot-train --policy.type=arvrm``.

Importing this package registers the ``arvrm`` policy type (and the ``arvrm_metaworld`` env type)
with LeRobot; the ``lerobot_policy_arvrm`` shim does so automatically for LeRobot's CLIs.
"""

from . import envs  # noqa: F401  (registers --env.type=arvrm_metaworld)
from .configuration_arvrm import ARVRMConfig
from .modeling_arvrm import ARVRMPolicy
from .processor_arvrm import make_arvrm_pre_post_processors

__all__ = ["ARVRMConfig", "ARVRMPolicy", "make_arvrm_pre_post_processors"]
