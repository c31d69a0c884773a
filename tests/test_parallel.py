"""Dataset generation: parallel workers, Ray, and resumption after SIGKILL giving the very same dataset."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import safefilter as sf
from safefilter.data.parallel import RunSpec, generate, pending_shards, shard_path
from safefilter.data.rollout import RolloutConfig
from safefilter.data.rollouts.read import episode_count, iter_episodes, rollout_profile

SPEC = RunSpec(
    families=("push", "reach"),
    episodes_per_family=2,
    seed=4,
    shard_size=1,
    rollout=RolloutConfig(n_candidates=2, render_images=False),
)
ARGS = [
    "--families",
    "push,reach",
    "--episodes-per-family",
    "2",
    "--seed",
    "4",
    "--shard-size",
    "1",
    "--candidates",
    "2",
    "--no-images",
    "--outcomes",  # as SPEC's RolloutConfig: no branch outcomes (the command's default is expert)
    "none",
]


def _assert_equal(left: object, right: object, where: str) -> None:
    """Every field, recursively: dataclasses, mappings, sequences, arrays and scalars (NaN equals NaN)."""
    if dataclasses.is_dataclass(left):
        assert type(left) is type(right), where
        for field in dataclasses.fields(left):
            _assert_equal(getattr(left, field.name), getattr(right, field.name), f"{where}.{field.name}")
    elif isinstance(left, dict):
        assert isinstance(right, dict) and sorted(left) == sorted(right), where
        for key in left:
            _assert_equal(left[key], right[key], f"{where}[{key!r}]")
    elif isinstance(left, (list, tuple)):
        assert isinstance(right, (list, tuple)) and len(left) == len(right), where
        for i, (x, y) in enumerate(zip(left, right)):
            _assert_equal(x, y, f"{where}[{i}]")
    else:
        np.testing.assert_array_equal(left, right, err_msg=where)


def _assert_same(a: Path, b: Path) -> None:
    assert episode_count(a) == episode_count(b) == 4
    for i, (left, right) in enumerate(zip(iter_episodes(a), iter_episodes(b))):
        _assert_equal(left, right, f"episode {i}")


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate(SPEC, tmp_path_factory.mktemp("reference"), workers=1, progress=False)


@pytest.mark.parametrize("shard_size", [1, 2])
def test_sigkill_then_resume_gives_the_same_dataset(tmp_path: Path, reference: Path, shard_size: int) -> None:
    # With one episode per shard the kill falls between shards; with two it falls inside the second shard, whose
    # first episode is lost with the process and must be rolled out again, identically.
    args = list(ARGS)
    args[args.index("--shard-size") + 1] = str(shard_size)
    command = [sys.executable, "-m", "safefilter", "rollout", str(tmp_path), *args]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not shard_path(tmp_path, 0).exists() and time.time() < deadline and process.poll() is None:
        time.sleep(0.02)
    if shard_size == 2:
        time.sleep(0.3)  # into the second shard's first episode
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    done = sorted(p.name for p in (tmp_path / "shards").glob("shard_*.h5"))
    assert 1 <= len(done) < 4 // shard_size, done  # killed mid-run
    resumed = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert not list((tmp_path / "shards").glob(".*tmp"))
    _assert_same(tmp_path / "rollouts.h5", reference)


def test_the_profile_is_recorded(reference: Path) -> None:
    assert rollout_profile(reference) == SPEC.rollout.profile == "slow"


def test_two_workers_match_one(tmp_path: Path, reference: Path) -> None:
    _assert_same(generate(SPEC, tmp_path, workers=2, progress=False), reference)


def test_a_different_run_in_the_same_folder_is_refused(tmp_path: Path) -> None:
    generate(RunSpec(families=("reach",), episodes_per_family=1, rollout=SPEC.rollout), tmp_path, progress=False)
    from safefilter.core import InputError

    with pytest.raises(InputError, match="different run"):
        generate(RunSpec(families=("push",), episodes_per_family=1, rollout=SPEC.rollout), tmp_path, progress=False)


def test_run_json_and_a_resume_of_a_finished_run(tmp_path: Path, reference: Path) -> None:
    run = tmp_path / "run"
    shutil.copytree(reference.parent, run)
    assert json.loads((run / "run.json").read_text()) == SPEC.to_dict()
    # run.json as written before it went through safefilter.io (compact JSON) names the same run
    (run / "run.json").write_text(json.dumps(SPEC.to_dict(), sort_keys=True))
    (run / ".rollouts.h5.0123abcd.tmp").write_bytes(b"left by a killed merge")
    _assert_same(generate(SPEC, run, progress=False), reference)
    assert not list(run.glob(".*tmp")) and json.loads((run / "run.json").read_text()) == SPEC.to_dict()


# Starts a local Ray instance (~25 s): make test-slow.
@pytest.mark.slow
def test_local_ray_instance(tmp_path: Path, reference: Path) -> None:
    pytest.importorskip("ray")
    _assert_same(generate(SPEC, tmp_path, ray_address="local", progress=False), reference)


def test_another_suite_seeds_its_init_states_and_brings_its_environment(tmp_path: Path) -> None:
    spec = RunSpec(families=("libero_spatial_0", "libero_spatial_3"), episodes_per_family=3, seed=5, suite="libero")
    # An init state's index per episode, the same for every task (the task is the family).
    assert spec.episodes() == [("libero_spatial_0", s) for s in (5, 6, 7)] + [
        ("libero_spatial_3", s) for s in (5, 6, 7)
    ]
    assert spec.to_dict()["suite"] == "libero" and "suite" not in SPEC.to_dict()  # old run folders still resume
    with pytest.raises(sf.InputError, match="make_pair"):
        generate(spec, tmp_path / "run", progress=False)
    with pytest.raises(sf.InputError, match="families"):
        RunSpec(families=("libero_spatial_0",))  # not a PyBullet family
    with pytest.raises(sf.InputError, match="seed"):
        RunSpec(seed=-1)


def test_a_shard_that_another_run_wrote_is_redone(tmp_path: Path, reference: Path) -> None:
    # A worker of an earlier run with other settings, still alive after its run folder was replaced, can leave its
    # shard in the new folder: the resume must not take it for this run's.
    assert pending_shards(SPEC, reference.parent) == []
    other = dataclasses.replace(SPEC, rollout=RolloutConfig(n_candidates=3, render_images=False))
    out = tmp_path / "run"
    (out / "shards").mkdir(parents=True)
    for suffix in (".h5", ".json"):
        shutil.copy(shard_path(reference.parent, 1).with_suffix(suffix), shard_path(out, 1).with_suffix(suffix))
    shard_path(out, 2).write_bytes(b"not an HDF5 file")
    assert pending_shards(other, out) == [0, 1, 2, 3]
    assert not shard_path(out, 1).exists() and not shard_path(out, 1).with_suffix(".json").exists()
    assert not shard_path(out, 2).exists()
    # The same shard under its own run's spec, but at another index, holds other episodes.
    shutil.copy(shard_path(reference.parent, 1), shard_path(out, 0))
    assert 0 in pending_shards(SPEC, out) and not shard_path(out, 0).exists()


def test_pool_workers_end_with_their_parent(tmp_path: Path) -> None:
    """A killed run leaves no worker behind (they once wrote shards into the next run's folder)."""
    # The worker is busy when its parent dies (an idle one ends anyway, on the closed task queue).
    script = (
        "import multiprocessing, os, sys, time\n"
        "from safefilter.data.parallel import exit_with_parent\n"
        "def busy(path):\n"
        "    open(path, 'w').write(str(os.getpid()))\n"
        "    time.sleep(60)\n"
        "if __name__ == '__main__':\n"
        "    pool = multiprocessing.get_context('spawn').Pool(1, initializer=exit_with_parent,"
        " initargs=(os.getpid(), 0.05))\n"
        "    pool.apply(busy, (sys.argv[1],))\n"
    )
    (tmp_path / "run.py").write_text(script)
    pid_file = tmp_path / "worker.pid"
    parent = subprocess.Popen([sys.executable, str(tmp_path / "run.py"), str(pid_file)])
    deadline = time.monotonic() + 60.0
    while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    worker = int(pid_file.read_text())
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        if not _running(worker):
            return
        time.sleep(0.05)
    os.kill(worker, signal.SIGKILL)
    raise AssertionError("the pool's worker outlived its killed parent")


def _running(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie (a container's init may never reap an orphan)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\nState:\tZ" not in status
