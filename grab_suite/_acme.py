"""acme's single-process interfaces, importable without its distributed runtime.

dm-acme 0.4.0 (the last release) pins ``dm-launchpad==0.5.0``, which has no
build for this Python, and imports it at package import time for one thing:
``acme.utils.signals.runtime_terminator``, which registers a stop handler with
a running Launchpad program so that ``EnvironmentLoop.run`` can be stopped
from outside. In a single process there is no Launchpad program to stop the
loop, so when Launchpad is missing this module registers a stand-in whose
``register_stop_handler``/``unregister_stop_handler`` do nothing, then imports
acme. Everything else (``acme.core``, ``acme.specs``, ``EnvironmentLoop``,
loggers, counting) is acme's own code. The package is installed with
``pip install --no-deps dm-acme==0.4.0`` (see the Makefile); its other core
requirements are in ``setup.cfg``.

Use ``from grab_suite._acme import acme`` (or import this module before acme).
"""

from __future__ import annotations

import importlib.util
import sys
import types

__all__ = ["acme", "launchpad_is_stand_in"]


def _install_launchpad_stand_in() -> bool:
    if "launchpad" in sys.modules or importlib.util.find_spec("launchpad") is not None:
        return False
    module = types.ModuleType("launchpad")
    module.__doc__ = "Stand-in for dm-launchpad's stop handlers (grab_suite._acme)."
    module.register_stop_handler = lambda handler: None
    module.unregister_stop_handler = lambda handler: None
    sys.modules["launchpad"] = module
    return True


launchpad_is_stand_in: bool = _install_launchpad_stand_in()

try:
    import acme
except ImportError as error:  # pragma: no cover - depends on the environment
    raise ImportError(
        "grab_suite's agents need acme's core: pip install --no-deps dm-acme==0.4.0 "
        f"dm-tree absl-py pillow ({error})"
    ) from error
