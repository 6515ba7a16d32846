"""Environments and data collection for the AR-VRM plugin.

Importing this package registers ``--env.type=arvrm_metaworld`` (``metaworld_env``) and
``--env.type=arvrm_libero`` (``libero_env``: LeRobot's LIBERO env rewarding the subgoals reached in
order); Meta-World and LIBERO themselves are only imported when envs are created. ``metaworld_collect`` is the ``arvrm-collect-metaworld`` CLI,
``fewshot`` the ``arvrm-fewshot-split`` CLI (a deterministic fraction of episodes per task), and
``paraphrases`` the held-out instructions of ``--env.instruction_set=paraphrase``, and
``libero_setup`` the ``arvrm-libero-setup`` CLI (LIBERO's assets and config, offline, in a venv of its own).
"""

from .libero_env import ArvrmLiberoEnvConfig
from .metaworld_env import ArvrmMetaworldEnvConfig

__all__ = ["ArvrmLiberoEnvConfig", "ArvrmMetaworldEnvConfig"]
