"""Discovery shim: LeRobot's `register_third_party_plugins()` imports the module named like the installed
distribution (`lerobot_policy_hiervla`); this registers HierVLA. It writes nothing: LIBERO's offline set-up is
the `hiervla-libero-setup` command, and a missing set-up is reported here, once, when LIBERO is installed."""

import importlib.util
import logging

import lerobot_hiervla  # noqa: F401  (registers the `hiervla` policy type and its processor step)

if importlib.util.find_spec("libero") is not None:  # only where LIBERO could be used at all
    try:
        from lerobot_hiervla.libero.offline import require_libero_config

        require_libero_config()
    except Exception as err:  # never break the plugin import for LIBERO: training on other data needs none
        logging.getLogger(__name__).warning("%s", err)
