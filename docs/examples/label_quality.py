"""How learnable are a labelled rollout file's labels, by negative cause? A plain MLP and its test AUC.

The verifier cannot separate the classes better than its labels allow; this gives a reference that has nothing to do
with the verifier's architecture. Same split as ``safefilter train`` (by episode, seed 0). Each negative is put in
one cause (:mod:`safefilter.eval.causes`: chunk failure, later failure, no failure). Each cause's AUC ranks its
negatives against all positives. ``--rows precheck`` trains and tests on the chunks
that pass the kinematic precheck only (the verifier's input when deployed).

Run::

    .venv/bin/python docs/examples/label_quality.py datasets/default/rollouts.h5 --rows precheck
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from safefilter.data.rollouts.read import read_labels
from safefilter.eval.causes import auc_by_cause, negative_causes
from safefilter.learned.batch import StateSpec
from safefilter.learned.chunk_table import ChunkTable
from safefilter.learned.metrics import roc_auc
from safefilter.learned.split import split_by_episode


def fit_mlp(x: torch.Tensor, y: torch.Tensor, rows: np.ndarray, epochs: int) -> torch.nn.Module:
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], 512),
        torch.nn.ReLU(),
        torch.nn.Linear(512, 256),
        torch.nn.ReLU(),
        torch.nn.Linear(256, 1),
    )
    optimizer = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-4)
    for epoch in range(epochs):
        order = np.random.default_rng(epoch).permutation(rows)
        for start in range(0, len(order), 512):
            batch = order[start : start + 512]
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net(x[batch])[:, 0], y[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    return net


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rollouts")
    parser.add_argument("--rows", choices=("all", "precheck"), default="precheck")
    parser.add_argument("--state-keys", default="joint_pos,ee_pose,object_poses,goal")
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    spec = StateSpec(tuple(args.state_keys.split(",")))
    table = ChunkTable.from_files(args.rollouts, state_spec=spec, with_images=False, progress=False)
    split = split_by_episode(table, seed=0)
    if args.rows == "precheck":
        split = split.restricted(table.passes_precheck)
    task = table.task_id
    features = np.concatenate(
        [table.context_states[table.context], table.chunks.reshape(len(table), -1), np.eye(task.max() + 1)[task]],
        axis=1,
    ).astype(np.float32)
    mean, std = features[split.train].mean(0), features[split.train].std(0) + 1e-6
    x = torch.tensor((features - mean) / std)
    y = torch.tensor(table.binary.astype(np.float32))
    net = fit_mlp(x, y, split.train, args.epochs)
    with torch.no_grad():
        scores = net(x[split.test])[:, 0].numpy()
    labels = table.binary[split.test]
    causal = read_labels(args.rollouts, int(table.episode[0]))[1].mode == "causal"
    cause = negative_causes(table)[split.test]
    report = {
        "labels": "causal" if causal else "paper",
        "rows": args.rows,
        "state_keys": list(spec.keys),
        "chunks": {"train": int(split.train.size), "test": int(split.test.size)},
        "negative_share_test": float(1 - labels.mean()),
        "test_auc": roc_auc(scores, labels),
    }
    report.update(auc_by_cause(scores, labels == 1, cause))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
