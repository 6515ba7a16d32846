"""Discovery shim.

LeRobot imports every installed distribution whose metadata name starts with
``lerobot_policy_`` (``lerobot.utils.import_utils.register_third_party_plugins``).
Importing the real package registers ``--policy.type=arvrm`` and the env types.
"""

from lerobot_arvrm import *  # noqa: F401,F403
from lerobot_arvrm import __all__  # noqa: F401
