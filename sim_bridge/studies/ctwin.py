"""The C twin's tooling, :mod:`sim_bridge.twin.ctwin`, by its former name (the SIL's C
firmware needs it below ``runs``): this module is that one."""

import sys

from sim_bridge.twin import ctwin

sys.modules[__name__] = ctwin
