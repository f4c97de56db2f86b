"""JSON reading of text mfsgen may not have written (an output folder's records, an export's, a
sample's provenance): Python's parser raises RecursionError, not ValueError, for arrays nested a
few thousand deep, so a small file would end a command with a traceback past every reader's
``except ValueError``."""

from __future__ import annotations

import json
from typing import Any


def load_json(text: str | bytes) -> Any:
    """``json.loads(text)``; ValueError for text that is not JSON, nested too deeply included."""
    try:
        return json.loads(text)
    except RecursionError as error:
        raise ValueError("JSON nested too deeply") from error
