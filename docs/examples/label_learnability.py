"""How learnable are a rollout file's labels? A plain MLP on (state, chunk, task) and its test AUC.

The verifier cannot separate the classes better than its labels allow; this gives a reference ceiling that has
nothing to do with the verifier's architecture. Same split as ``safefilter train`` (by episode, seed 0).

Run::

    .venv/bin/python docs/examples/label_learnability.py datasets/default/rollouts.h5
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from safefilter.learned.chunk_table import ChunkTable
from safefilter.learned.metrics import roc_auc
from safefilter.learned.split import split_by_episode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rollouts")
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    table = ChunkTable.from_files(args.rollouts, with_images=False, progress=False)
    split = split_by_episode(table, seed=0)
    task = table.episode_task_id[table.context_episode[table.context]]
    features = np.concatenate(
        [
            table.context_states[table.context],
            table.chunks.reshape(len(table.chunks), -1),
            np.eye(task.max() + 1)[task],
        ],
        axis=1,
    ).astype(np.float32)
    mean, std = features[split.train].mean(0), features[split.train].std(0) + 1e-6
    x = torch.tensor((features - mean) / std)
    y = torch.tensor(table.binary.astype(np.float32))
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], 512),
        torch.nn.ReLU(),
        torch.nn.Linear(512, 256),
        torch.nn.ReLU(),
        torch.nn.Linear(256, 1),
    )
    optimizer = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-4)
    for epoch in range(args.epochs):
        order = np.random.default_rng(epoch).permutation(split.train)
        for start in range(0, len(order), 512):
            rows = order[start : start + 512]
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net(x[rows])[:, 0], y[rows])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    with torch.no_grad():
        scores = net(x[split.test])[:, 0].numpy()
    labels = table.binary[split.test]
    collision = table.collision[split.test] == 1
    print(f"negative share {1 - table.binary.mean():.3f}; test AUC {roc_auc(scores, labels):.3f}")
    passing = roc_auc(scores[~collision], labels[~collision])
    print(f"test AUC on chunks that pass the precheck (collision == 0): {passing:.3f}")


if __name__ == "__main__":
    main()
