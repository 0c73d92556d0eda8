"""grab_suite: a dm_control composer suite for slip-aware grasp stabilisation.

Import ``grab_suite.suite`` for the named tasks, ``grab_suite.entities`` for
the hand, props and arena, and ``grab_suite.tasks`` to compose new tasks.
"""

import os as _os

# Headless rendering: pick an offscreen backend unless the user chose one.
_os.environ.setdefault("MUJOCO_GL", "egl")

__all__ = ["__version__"]

__version__ = "0.1.0"
