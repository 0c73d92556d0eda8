"""Agents for the grab_suite tasks (any dm_env environment works): `ppo`, `reflex`.

The submodules are imported on demand (``from grab_suite.agents import ppo``),
so the reflex does not pull in PyTorch.
"""

__all__ = ["ppo", "reflex"]
