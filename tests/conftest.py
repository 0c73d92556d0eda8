"""Shared test set-up: headless rendering and small helpers."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import errno
from pathlib import Path

import pytest


@pytest.fixture(autouse=True, scope="session")
def _prop_synthesis_cache(tmp_path_factory):
    """Episodes synthesised for new props are cached in a session folder, not in ~/.cache."""
    if "GRAB_SUITE_CACHE" not in os.environ:
        os.environ["GRAB_SUITE_CACHE"] = str(tmp_path_factory.mktemp("grab_suite_cache"))
    yield


@pytest.fixture
def full_disk_on_save(monkeypatch):
    """Makes ``torch.save`` write half a file, then fail as a full disk does.

    Call the fixture's value, optionally with ``when()``: saves for which it is
    false go through unchanged.
    """
    import torch

    save = torch.save

    def install(when=lambda: True):
        def fake_save(obj, file, *args, **kwargs):
            if not when():
                return save(obj, file, *args, **kwargs)
            half = b"PK\x03\x04 half a checkpoint"
            if isinstance(file, str | os.PathLike):
                Path(file).write_bytes(half)
            else:
                file.write(half)
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(torch, "save", fake_save)

    return install
