"""Open-loop errors of world models and the gate's call count, by hand on the synthetic system of
tests/_dynamics_data.py."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from _dynamics_data import K, episode

from safefilter.core import InputError
from safefilter.data.rollouts.write import write_episodes
from safefilter.eval.rollout_error import gated_rollout_error, rollout_error
from safefilter.scheduler.world_model import StaticWorldModel


@pytest.fixture(scope="module")
def constant_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("dyn") / "constant.h5"
    write_episodes(path, [episode(np.random.default_rng(1), 20, constant=True)])
    return path


def test_rollout_error_of_the_static_model_by_hand(constant_file: Path) -> None:
    report = rollout_error(StaticWorldModel(K), constant_file, horizon_chunks=3)
    # T = 20: 4 chunks; 3-chunk rollouts start at chunks 0 and 1.
    assert report.windows == 2 and report.calls == 6
    h = np.arange(1, 4)
    for metric, per_chunk in (
        ("ee_position_m", 0.05),
        ("object_position_m", 0.025),
        ("joint_rad", math.sqrt(7) * 0.005),
    ):
        np.testing.assert_allclose(report.mean(metric), per_chunk * h, rtol=1e-9, err_msg=metric)
        np.testing.assert_allclose(report.p90(metric), per_chunk * h, rtol=1e-9, err_msg=metric)
        np.testing.assert_array_equal(report.count(metric), [2, 2, 2])
    summary = report.to_dict()
    assert summary["ee_position_m"]["mean"] == pytest.approx([0.05, 0.10, 0.15])
    assert "| 3 | 15 | 150.0 | 150.0 | 75.0 | 75.0 |" in report.table()
    with pytest.raises(InputError, match="horizon_chunks"):
        rollout_error(StaticWorldModel(K), constant_file, horizon_chunks=0)


def test_gate_counts_the_calls_saved(constant_file: Path) -> None:
    admitted = [np.array([True, False, True, True])]
    report = gated_rollout_error(StaticWorldModel(K), constant_file, admitted, horizon_chunks=3)
    # Rollout from chunk 0 imagines chunk 0 and stops at rejected chunk 1; the one from chunk 1 imagines nothing.
    assert report.ungated.calls == 6 and report.gated.calls == 1
    assert report.calls_saved == 5 and report.fraction_saved == pytest.approx(5 / 6)
    assert report.truncated_windows == 2
    np.testing.assert_array_equal(report.gated.count("ee_position_m"), [1, 0, 0])
    assert report.gated.mean("ee_position_m")[0] == pytest.approx(0.05)
    assert math.isnan(report.gated.mean("ee_position_m")[1])
    assert report.to_dict()["gated"]["ee_position_m"]["mean"][1] is None
    every = gated_rollout_error(StaticWorldModel(K), constant_file, {0: np.ones(4, dtype=bool)}, horizon_chunks=3)
    assert every.calls_saved == 0 and every.truncated_windows == 0
    for bad in ([np.ones(3, dtype=bool)], [np.ones(4, dtype=int)], {1: np.ones(4, dtype=bool)}, "yes"):
        with pytest.raises(InputError, match="admitted"):
            gated_rollout_error(StaticWorldModel(K), constant_file, bad, horizon_chunks=3)  # type: ignore[arg-type]
