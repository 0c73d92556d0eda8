"""tasks/ and mjcf_assets/ are only importable as grab_suite.tasks / grab_suite.mjcf_assets.

Both the editable install (this venv) and a built wheel installed into a
throwaway venv must import ``grab_suite.tasks`` and read an asset.
"""

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig
from importlib import resources
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

_CHECK = """
import json, sys
from importlib import resources
import grab_suite, grab_suite.tasks, grab_suite.agents.ppo
text = resources.files("grab_suite.mjcf_assets").joinpath("default_skeleton.json").read_text()
from grab_suite.runs import pretrained_run
pretrained = pretrained_run()
assert (pretrained / "checkpoints" / "latest.pt").stat().st_size > 0
from grab_suite.observables.distilled import load_distilled
from grab_suite.observables.prediction import DISTILLED_FILE
assert load_distilled(DISTILLED_FILE).n_segments == 15
print(json.dumps({"grab_suite": grab_suite.__file__, "tasks": grab_suite.tasks.__file__,
                  "skeleton": json.loads(text)["name"], "pretrained": str(pretrained)}))
"""


def test_editable_install_maps_top_level_folders():
    import grab_suite.tasks

    assert Path(grab_suite.tasks.__file__).resolve() == REPO / "tasks" / "__init__.py"
    text = resources.files("grab_suite.mjcf_assets").joinpath("default_skeleton.json").read_text()
    assert json.loads(text)["name"] == "default_adult_right"


def test_no_generic_top_level_names():
    assert importlib.util.find_spec("tasks") is None or not Path(
        importlib.util.find_spec("tasks").origin or ""
    ).is_relative_to(REPO)
    assert importlib.util.find_spec("mjcf_assets") is None


@pytest.mark.slow
def test_wheel_installs_into_a_throwaway_venv(tmp_path):
    # Build from a clean copy: setuptools writes build/ into the source tree,
    # and stale files there would leak into the wheel.
    source = tmp_path / "src"
    ignore = shutil.ignore_patterns(
        ".venv", ".git", "build", "dist", "*.egg-info", "reports", "__pycache__", ".*cache"
    )
    shutil.copytree(REPO, source, ignore=ignore)
    wheel_dir = tmp_path / "wheels"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(wheel_dir),
            str(source),
        ],
        check=True,
    )
    (wheel,) = wheel_dir.glob("grab_suite-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    # Dependencies come from this venv's site-packages, added by a .pth line
    # (lines add paths; .pth files inside them, like the editable finder of
    # this checkout, are not processed), so the wheel's copy is what imports.
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    Path(site, "parent_env.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(python), "-m", "pip", "install", "--no-deps", "-q", str(wheel)], check=True)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run(
        [str(python), "-c", _CHECK],
        check=True,
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=env,
    ).stdout
    result = json.loads(out.strip().splitlines()[-1])
    assert Path(result["grab_suite"]).is_relative_to(venv)
    assert Path(result["tasks"]).is_relative_to(venv)
    assert result["tasks"].endswith(os.path.join("grab_suite", "tasks", "__init__.py"))
    assert result["skeleton"] == "default_adult_right"
    assert Path(result["pretrained"]).is_relative_to(venv)
    # The embedded episodes travel in the wheel, exactly the tracked ones.
    import zipfile

    names = zipfile.ZipFile(wheel).namelist()
    shipped = [n for n in names if n.startswith("grab_suite/mjcf_assets/episodes/episodes/")]
    assert len(shipped) == len(list((REPO / "mjcf_assets" / "episodes" / "episodes").glob("*.npz")))
