"""Hashed word tokens: a deterministic text tokenizer that needs no vocabulary file and no download."""

from __future__ import annotations

import functools
import re
import zlib
from collections.abc import Sequence

import torch

_WORD = re.compile(r"[a-z0-9]+")


@functools.lru_cache(maxsize=4096)
def hashed_tokens(text: str, vocab_size: int, max_tokens: int, pad_id: int = 0) -> tuple[tuple[int, ...], int]:
    """Token ids of the lowercase words of ``text``, padded or cut to ``max_tokens``.

    Each word w becomes ``1 + crc32(w) mod (vocab_size - 1)``, so no word takes id 0. CRC-32 is fixed by the
    zlib standard, so the ids are the same on every machine and Python run (unlike ``hash()``). Instructions
    repeat across chunks, hence the cache.

    Returns:
        ``(ids, n_words)``: ``max_tokens`` ids whose first ``n_words`` are words and the rest ``pad_id``.
    """
    words = _WORD.findall(text.lower())[:max_tokens]
    ids = [1 + zlib.crc32(word.encode("utf-8")) % (vocab_size - 1) for word in words]
    return tuple(ids) + (pad_id,) * (max_tokens - len(ids)), len(ids)


@functools.lru_cache(maxsize=4096)
def _hashed_row(text: str, vocab_size: int, max_tokens: int, pad_id: int) -> tuple[torch.Tensor, int]:
    ids, count = hashed_tokens(text, vocab_size, max_tokens, pad_id)
    # A row first made under torch.inference_mode (scoring) is reused in training: it must be a normal tensor,
    # since autograd refuses inference tensors.
    with torch.inference_mode(False):
        return torch.tensor(ids, dtype=torch.long), count


def hashed_token_batch(
    texts: Sequence[str], vocab_size: int, max_tokens: int, pad_id: int = 0, trim: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Hashed ids (B, L) int64 and their validity mask (B, L) bool of a batch of texts.

    Args:
        texts: B strings.
        vocab_size: Ids lie in [1, vocab_size).
        max_tokens: Words kept per text.
        pad_id: Id of padding positions.
        trim: Cut L from ``max_tokens`` down to the longest text of the batch (fewer tokens to encode; the
            cut positions are padding in every row).

    Returns:
        ``(ids, valid)``, L = ``max_tokens`` (or the longest word count when ``trim``). Do not modify them in
        place: rows may be views of cached tensors.
    """
    if len(texts) and all(text == texts[0] for text in texts):
        # One context scored against N candidates: tokenize once.
        row, count = _hashed_row(texts[0], vocab_size, max_tokens, pad_id)
        length = count if trim else max_tokens
        ids = row[:length].expand(len(texts), length)
        valid = (torch.arange(length) < count).expand(len(texts), length)
        return ids, valid
    rows = [_hashed_row(text, vocab_size, max_tokens, pad_id) for text in texts]
    counts = torch.tensor([row[1] for row in rows], dtype=torch.long)
    length = int(counts.max()) if trim and len(rows) else max_tokens
    ids = torch.stack([row[0][:length] for row in rows]) if rows else torch.zeros(0, length, dtype=torch.long)
    valid = torch.arange(length)[None, :] < counts[:, None]
    return ids, valid
