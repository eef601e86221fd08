"""Discovery shim: LeRobot's `register_third_party_plugins()` imports the module named like the installed
distribution (`lerobot_policy_hiervla`); this registers HierVLA and makes LIBERO non-interactive."""

import logging

import lerobot_hiervla  # noqa: F401  (registers the `hiervla` policy type and its processor step)

try:  # `import libero` would block on input() without a config; write one if it is missing.
    from lerobot_hiervla.libero.offline import ensure_libero_config

    ensure_libero_config()
except Exception as err:  # LIBERO is optional for training: never break the plugin import for it
    logging.getLogger(__name__).debug("LIBERO offline config not written: %s", err)
