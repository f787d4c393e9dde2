"""controllers — compliant control of a position-controlled arm, its dynamics and its analysis.

Public API only; each topic lives in a ``_``-prefixed module that declares its ``__all__``.
"""

from ._capture import *  # noqa: F403
from ._compliance import *  # noqa: F403
from ._contact_demo import *  # noqa: F403
from ._contact_model import *  # noqa: F403
from ._dls import *  # noqa: F403
from ._dmp import *  # noqa: F403
from ._drill import *  # noqa: F403
from ._filters import *  # noqa: F403
from ._forward_dynamics import *  # noqa: F403
from ._inclination import *  # noqa: F403
from ._mapping import *  # noqa: F403
from ._replay import *  # noqa: F403
from ._sampled_loop import *  # noqa: F403
from ._servo import *  # noqa: F403
from ._stability import *  # noqa: F403
from ._teaching import *  # noqa: F403
from ._tool_weight import *  # noqa: F403
