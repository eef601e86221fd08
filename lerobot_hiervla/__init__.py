"""lerobot_hiervla: HierVLA, a hierarchical VLA with continuous skill abstraction, as a LeRobot policy.

Importing this package registers the `hiervla` policy type (config + processor step) with LeRobot.
The heavy modules (VLM, torchvision) load only when a policy is built.
"""

from pathlib import Path

from .configuration_hiervla import HierVLAConfig
from .processor_hiervla import HierVLAInputCheckStep, make_hiervla_pre_post_processors

__version__ = "0.1.0"
# The repository's draccus configs (training stages, LIBERO eval), for `--config_path`.
CONFIGS_DIR = Path(__file__).resolve().parent.parent / "configs"
__all__ = ["CONFIGS_DIR", "HierVLAConfig", "HierVLAInputCheckStep", "make_hiervla_pre_post_processors",
           "__version__"]
