"""The import contract (tools/import_contract.py): the tree holds it, and it catches what it must catch."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("import_contract", REPO / "tools" / "import_contract.py")
contract = importlib.util.module_from_spec(_spec)
sys.modules["import_contract"] = contract  # dataclasses look their module up
_spec.loader.exec_module(contract)


def _why(module: str, source: str) -> list[str]:
    return [v.why for v in contract.check_source(module, source, "x.py", known={"safefilter.data.rollouts"})]


def test_the_tree_holds_the_contract() -> None:
    assert [str(v) for v in contract.check_repo(REPO)] == []


def test_layers_from_the_module_names() -> None:
    assert contract.layer_of("safefilter.core") == "core"
    assert contract.layer_of("safefilter.io") == "core"
    assert contract.layer_of("safefilter.kinematic.reference.pybullet_route") == "kinematic"
    assert contract.layer_of("safefilter.data.sim.env") == "data"
    assert contract.layer_of("safefilter.learned.dynamics.model") == "learned"
    assert contract.layer_of("safefilter.scheduler.scheduler") == "scheduler"
    assert contract.layer_of("safefilter.filter") == "face"
    assert contract.layer_of("safefilter.eval.closed_loop") == "face"
    assert contract.layer_of("safefilter") == "face"


def test_an_upward_import_fails() -> None:
    assert _why("safefilter.data.labels", "import safefilter.scheduler.scheduler\n") == [
        "upward import (data must not import scheduler)"
    ]
    # inside a function, and in the from-form, too
    assert _why("safefilter.kinematic.checker", "def f():\n    from safefilter.learned import verifier\n") == [
        "upward import (kinematic must not import learned)"
    ]
    assert _why("safefilter.scheduler.scheduler", "from safefilter.filter import SafetyFilter\n") == [
        "upward import (scheduler must not import face)"
    ]
    assert _why("safefilter.core", "from safefilter.kinematic.robot import Robot\n") == [
        "upward import (core must not import kinematic)"
    ]


def test_the_face_package_is_not_a_library_for_the_layers() -> None:
    assert _why("safefilter.data.sim.env", "import safefilter as sf\n") == ["only the face may import the face package"]
    assert _why("safefilter.eval.demo", "import safefilter as sf\n") == []


def test_downward_and_sideways_imports_pass() -> None:
    assert _why("safefilter.learned.sampler", "from safefilter.data.rollouts import read\n") == []
    assert _why("safefilter.scheduler.scheduler", "from safefilter.core import State\nimport numpy\n") == []
    assert _why("safefilter.filter", "from safefilter.scheduler.scheduler import Scheduler\n") == []


def test_forbidden_external_packages() -> None:
    assert _why("safefilter.scheduler.world_model", "import torch\n") == ["the scheduler layer must not import torch"]
    assert _why("safefilter.core", "import pinocchio as pin\n") == ["the core layer must not import pinocchio"]
    assert _why("safefilter.learned.train", "import torch\n") == []


def test_light_modules_load_no_heavy_engine() -> None:
    code = (
        "import sys, safefilter, safefilter.core, safefilter.io, safefilter.data.labels;"
        "print(','.join(m for m in ('pinocchio', 'coal', 'torch', 'pybullet', 'osqp', 'h5py') if m in sys.modules))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert result.stdout.strip() == ""
