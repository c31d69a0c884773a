"""Merging rollouts files (the shards of a generation run) into one, atomically."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import h5py

from safefilter.core import DatasetError, InputError
from safefilter.data.rollouts.format import PathLike, check_episode, demo_name
from safefilter.data.rollouts.read import demo_groups, env_args_text, open_rollouts, read_demo
from safefilter.data.rollouts.write import write_demo, write_header
from safefilter.io import atomic_path

__all__ = ["merge_shards"]


def _merged_env_args(paths: list[Path]) -> str:
    """The shards' common ``env_args``, or ``{"merged": [<each shard's>]}`` when they differ."""
    texts = []
    for path in paths:
        with open_rollouts(path) as handle:
            texts.append(env_args_text(handle))
    if len(set(texts)) == 1:
        return texts[0]
    return json.dumps({"merged": [json.loads(text or "{}") for text in texts]})


def merge_shards(
    shard_paths: Sequence[PathLike], out_path: PathLike, keep_labels: bool = False, compression: str | None = "gzip"
) -> int:
    """Concatenate the episodes of several files into one file in this layout, renumbering ``demo_i``, atomically.

    Episodes are read one at a time (either layout) and rewritten in this layout. Labels are dropped by default:
    Ã is standardized per task over one file, so the merged file should be relabelled with
    :func:`~safefilter.data.label_file.label_file`; ``keep_labels=True`` copies each episode's ``labels`` group
    unchanged. ``env_args`` is kept when all shards agree, else stored as ``{"merged": [<each shard's env_args>]}``.

    Returns:
        The number of episodes written.

    Raises:
        InputError: when ``shard_paths`` is empty.
        DatasetError: for a missing or malformed shard, or one holding an episode that cannot be written.
    """
    paths = [Path(p) for p in shard_paths]
    if not paths:
        raise InputError("shard_paths: expected at least one file")
    env_json = _merged_env_args(paths)
    count = total = 0
    with atomic_path(out_path) as temporary, h5py.File(temporary, "w") as out:
        data = write_header(out, env_json)
        for path in paths:
            with open_rollouts(path) as handle:
                for name, demo in demo_groups(handle).items():
                    episode = read_demo(demo)
                    try:
                        check_episode(episode, f"{path}:{name}")
                    except InputError as error:
                        raise DatasetError(str(error)) from None
                    new = demo_name(count)
                    total += write_demo(data, new, episode, compression)
                    if keep_labels and "labels" in demo:
                        handle.copy(demo["labels"], data[new], name="labels")
                    count += 1
        data.attrs["total"] = total
    return count
