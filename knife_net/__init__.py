"""knife_net — the plastering-knife shape estimator (THESIS_MAP §6.3.2).

The knife simulator (MuJoCo Warp physics and rendering), the point-cloud label pipeline, the on-disk dataset
format (docs/DATASET.md), the MobileNetV2 model, training/evaluation loops, the runtime estimator and export.
Public API only; each topic lives in a ``_``-prefixed module that declares its ``__all__``.
"""

from ._contact import *  # noqa: F403
from ._dataset import *  # noqa: F403
from ._demo import *  # noqa: F403
from ._elastica import *  # noqa: F403
from ._labels import *  # noqa: F403
from ._model import *  # noqa: F403
from ._preprocess import *  # noqa: F403
from ._preprocess_device import *  # noqa: F403
from ._recipe import *  # noqa: F403
from ._runtime import *  # noqa: F403
from ._sim import *  # noqa: F403
from ._stream import *  # noqa: F403
from ._stream_profiles import *  # noqa: F403
from ._streamdata import *  # noqa: F403
from ._train import *  # noqa: F403
