"""Agents for the grab_suite tasks (any dm_env environment works): `ppo`."""
