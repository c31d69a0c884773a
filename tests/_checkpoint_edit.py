"""Editing a checkpoint document as a forger would: change it, then recompute ``document_sha256``.

The document hash catches naive edits; tests that need a hash-consistent but wrong document (to reach the loader's
own field checks) write it through :func:`rewrite`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from safefilter.io import DOCUMENT_HASH_FIELD, document_sha256


def rewrite(path: Path, document: dict[str, Any]) -> None:
    """Write ``document`` to ``path`` with a ``document_sha256`` that matches it."""
    sealed = {**document, DOCUMENT_HASH_FIELD: document_sha256(document)}
    path.write_text(json.dumps(sealed))


def read(path: Path) -> dict[str, Any]:
    """The JSON document in ``path``."""
    return json.loads(path.read_text())
