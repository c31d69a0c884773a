"""Training: seeded reproducibility, learning on a synthetic problem, the ablation / ranking variants, DDP."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from _learned_data import synthetic_table, tiny_config

from safefilter.core import InputError
from safefilter.learned.checkpoint import load_checkpoint
from safefilter.learned.model import VerifierConfig
from safefilter.learned.train import TrainConfig, train, weights_digest

TESTS = Path(__file__).parent


@pytest.fixture(autouse=True)
def one_thread() -> None:
    torch.set_num_threads(1)


def test_same_seed_gives_identical_weights(tmp_path: Path) -> None:
    table = synthetic_table(contexts=60)
    config = TrainConfig(epochs=2, batch_size=16, lr=3e-3, seed=7, num_threads=1)
    first = train(table, tiny_config(), config, tmp_path / "a", progress=False)
    second = train(table, tiny_config(), config, tmp_path / "b", progress=False)
    assert first.weights_sha256 == second.weights_sha256 == weights_digest(second.model)
    for (name, a), (_, b) in zip(first.model.state_dict().items(), second.model.state_dict().items()):
        assert torch.equal(a, b), name
    other = train(table, tiny_config(), TrainConfig(**{**config.to_dict(), "seed": 8}), tmp_path / "c", progress=False)
    assert other.weights_sha256 != first.weights_sha256


def test_loss_decreases_and_the_model_learns(tmp_path: Path) -> None:
    table = synthetic_table(contexts=200)
    rows, val = np.arange(450), np.arange(450, 600)
    result = train(
        table,
        tiny_config(),
        TrainConfig(epochs=4, batch_size=32, lr=3e-3),
        tmp_path,
        progress=False,
        rows=rows,
        val_rows=val,
    )
    losses = [record["train_loss"] for record in result.history]
    assert losses[-1] < 0.5 * losses[0]
    assert result.history[-1]["val_auc"] > 0.95
    log = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [record["epoch"] for record in log] == [1, 2, 3, 4]
    assert set(log[0]) >= {"train_focal", "train_soft", "train_reg", "train_loss", "val_nll", "val_auc", "seconds"}
    model, meta = load_checkpoint(tmp_path)
    assert meta["calibrated"] is False and meta["train_config"]["epochs"] == 4
    assert weights_digest(model) == result.weights_sha256


def test_bce_ablation_and_ranking_term(tmp_path: Path) -> None:
    table = synthetic_table(contexts=60)
    bce = train(table, tiny_config(), TrainConfig.raw_bce(epochs=1, batch_size=16), tmp_path / "bce", progress=False)
    assert set(bce.history[0]) >= {"train_bce"} and "train_focal" not in bce.history[0]
    ranked = train(
        table,
        tiny_config(),
        TrainConfig(epochs=1, batch_size=16, lambda_rank=0.5, rank_groups_per_batch=4),
        tmp_path / "rank",
        progress=False,
    )
    assert ranked.history[0]["train_rank"] > 0
    with pytest.raises(InputError, match="loss"):
        TrainConfig(loss="mse")
    with pytest.raises(InputError, match="state dim"):
        train(table, VerifierConfig.embedded(state_dim=10, use_image=False), TrainConfig(epochs=1), tmp_path / "x")


DDP_SCRIPT = textwrap.dedent(
    """
    import os, sys
    sys.path.insert(0, {tests!r})
    import torch
    torch.set_num_threads(1)
    from _learned_data import synthetic_table, tiny_config
    from safefilter.learned.train import TrainConfig, train

    result = train(synthetic_table(contexts=60), tiny_config(), TrainConfig(epochs=2, batch_size=16, seed=3),
                   {out!r}, progress=False)
    with open(os.path.join({out!r}, f"rank{{result.rank}}.txt"), "w") as handle:
        steps = result.history[0]["steps"] if result.history else -1  # only rank 0 keeps the log
        handle.write(f"{{result.world_size}} {{result.weights_sha256}} {{steps}}")
    """
)


# Two torchrun processes (~27 s): make test-slow.
@pytest.mark.slow
def test_torchrun_two_process_gloo(tmp_path: Path) -> None:
    script = tmp_path / "ddp_train.py"
    out = tmp_path / "run"
    script.write_text(DDP_SCRIPT.format(tests=str(TESTS), out=str(out)))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(script)]
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    rank0 = (out / "rank0.txt").read_text().split()
    rank1 = (out / "rank1.txt").read_text().split()
    assert rank0[0] == rank1[0] == "2"
    assert rank0[1] == rank1[1]  # DDP keeps the replicas identical
    # 180 chunks, 30% of 16 = 5 negatives -> ceil(#positives / 11) global batches, half of them per rank.
    positives = int(np.sum(synthetic_table(contexts=60).binary == 1))
    assert int(rank0[2]) == math.ceil(math.ceil(positives / 11) / 2)
    assert (out / "metrics.jsonl").is_file() and (out / "verifier.json").is_file()


def test_the_raw_bce_ablation_shares_only_the_optimisation_settings() -> None:
    full = TrainConfig(epochs=3, batch_size=64, lr=1e-3, seed=5, grad_clip=2.0, lambda_soft=0.7, negative_share=0.4)
    raw = full.raw_bce_ablation()
    assert (raw.loss, raw.sampling) == ("bce", "natural")
    assert (raw.epochs, raw.batch_size, raw.lr, raw.seed, raw.grad_clip) == (3, 64, 1e-3, 5, 2.0)
    assert raw.lambda_soft == TrainConfig().lambda_soft and raw.negative_share == TrainConfig().negative_share
