"""The wheel works outside the repository: built from a copy of the tracked files, installed into a fresh venv, it
ships the defaults as package data, and ``SafetyFilter.from_pretrained()`` loads the bundled filter and checks.

The fresh venv gets the wheel alone (``--no-deps``); the dependencies (torch, Pinocchio, PyBullet, ...) come from
the project's ``.venv``, added behind the new venv's own site-packages, so that the test costs seconds and no
download. What it tests is the wheel's contents and the import of ``safefilter`` from site-packages, never from the
checkout: the child runs in an empty folder and asserts where ``safefilter`` was imported from.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
import textwrap
import zipfile
from pathlib import Path

import pytest
import tomllib

REPO = Path(__file__).resolve().parents[1]
UV = Path(sys.executable).with_name("uv")

CHILD = textwrap.dedent(
    """
    import sys
    from pathlib import Path

    import numpy as np

    import safefilter as sf
    from safefilter.data.policy import env_and_policy
    from safefilter.paths import DEFAULT_FILTER

    venv = Path(sys.argv[1]).resolve()
    assert Path(sf.__file__).resolve().is_relative_to(venv), sf.__file__
    assert DEFAULT_FILTER.resolve().is_relative_to(venv), DEFAULT_FILTER
    flt = sf.SafetyFilter.from_pretrained()  # the bundled default, from site-packages
    env, policy = env_and_policy("pick_place")
    obs, _ = env.reset(seed=0)
    state = env.filter_state(obs, with_image=flt.uses_image, gripper_command=-1.0, q_previous=env.world.q)
    hold = flt.check(flt.hold(state, 5), state)
    fast = np.zeros((5, 7))
    fast[:, 0] = 1.0  # +x at the action space's full scale every step: beyond the joint velocity limits
    reckless = flt.check(fast, state)
    env.close()
    print(hold.passed or hold.status.value, reckless.passed, reckless.status.value)
    """
)


def _copy_tracked(dst: Path) -> None:
    """The files git tracks (plus unstaged edits to them): what a clone would build from."""
    names = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout
    for name in names.splitlines():
        source = REPO / name
        if source.is_file():
            (dst / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, dst / name)


def _tracked_modules() -> set[str]:
    """The wheel paths of every module in a folder that pyproject.toml maps into the namespace, and of every package
    folder below one (which must be mapped too)."""
    mapped = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    folders = {(REPO / folder).resolve(): package for package, folder in mapped.items()}
    modules = set()
    for folder, package in folders.items():
        for path in folder.glob("*.py"):
            modules.add(f"{package.replace('.', '/')}/{path.name}")
        for init in folder.glob("*/__init__.py"):
            if init.parent.resolve() not in folders:
                modules.add(f"{package.replace('.', '/')}/{init.parent.name}/__init__.py")
    return modules


# Builds and installs the wheel (~29 s): make test-slow.
@pytest.mark.slow
@pytest.mark.skipif(not (REPO / ".git").exists() or not UV.exists(), reason="needs the git checkout and .venv's uv")
def test_the_wheel_ships_the_defaults_and_checks_outside_the_repo(tmp_path: Path) -> None:
    source, wheels, venv, elsewhere = (tmp_path / name for name in ("src", "wheels", "venv", "elsewhere"))
    for folder in (source, wheels, elsewhere):
        folder.mkdir()
    _copy_tracked(source)
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(wheels), "."],
        cwd=source,
        check=True,
    )
    (wheel,) = wheels.glob("safefilter-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        shipped = {name for name in archive.namelist() if "/defaults/" in name}
        top_level = {name.split("/")[0] for name in archive.namelist()}
    expected = {
        f"safefilter/data/{path.relative_to(REPO / 'data').as_posix()}"
        for path in (REPO / "data" / "defaults").rglob("*")
        if path.is_file()
    }
    assert expected and shipped == expected
    modules = {name for name in archive.namelist() if name.endswith(".py")}
    assert _tracked_modules() <= modules, sorted(_tracked_modules() - modules)  # every package of the tree ships
    assert top_level == {"safefilter", wheel.name.split("-py")[0] + ".dist-info"}  # no generic top-level names

    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run([str(UV), "pip", "install", "-q", "--no-deps", "--python", str(python), str(wheel)], check=True)
    child_site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    # addsitedir runs .venv's .pth files (cmeel's, for Pinocchio); it appends, so the wheel comes first on sys.path.
    dependencies = sysconfig.get_paths()["purelib"]
    (Path(child_site) / "dependencies.pth").write_text(f"import site; site.addsitedir({dependencies!r})\n")
    result = subprocess.run(
        [str(python), "-c", CHILD, str(venv)], cwd=elsewhere, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.split()[-3:] == ["True", "False", "reject"]
