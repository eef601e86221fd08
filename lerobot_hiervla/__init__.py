"""lerobot_hiervla: HierVLA, a hierarchical VLA with continuous skill abstraction, as a LeRobot policy.

Importing this package registers the `hiervla` policy type (config + processor step) with LeRobot.
The heavy modules (VLM, torchvision) load only when a policy is built.
"""

from importlib.util import find_spec
from pathlib import Path

from .configuration_hiervla import HierVLAConfig
from .processor_hiervla import HierVLAInputCheckStep, make_hiervla_pre_post_processors

__version__ = "0.1.0"
# The draccus configs (training stages, LIBERO eval) for `--config_path`: the repository's `configs/`,
# which a wheel installs as `lerobot_hiervla/configs/` (an editable install reads the checkout's folder).
_packaged = find_spec("lerobot_hiervla.configs")
CONFIGS_DIR = (Path(list(_packaged.submodule_search_locations)[0]) if _packaged is not None
               else Path(__file__).resolve().parent.parent / "configs")
__all__ = ["CONFIGS_DIR", "HierVLAConfig", "HierVLAInputCheckStep", "make_hiervla_pre_post_processors",
           "__version__"]
