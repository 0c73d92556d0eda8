"""Shared test set-up: headless rendering and small helpers."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import pytest


@pytest.fixture(autouse=True, scope="session")
def _prop_synthesis_cache(tmp_path_factory):
    """Episodes synthesised for new props are cached in a session folder, not in ~/.cache."""
    if "GRAB_SUITE_CACHE" not in os.environ:
        os.environ["GRAB_SUITE_CACHE"] = str(tmp_path_factory.mktemp("grab_suite_cache"))
    yield
