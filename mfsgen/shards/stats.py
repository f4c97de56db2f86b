"""The shard marker: what a complete shard records, read by resume, verify and the run summary
(docs/ARCHITECTURE.md, "What the marker guarantees").

A shard's stats JSON (``shards/NNNNNN_stats.json``) is written last, after its tar and its
parquet: its presence, with this run's identity, says both are complete. (A service's own
per-shard markers, such as the depth pass's ``shards/NNNNNN_depth.json``, are its own.)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from mfsgen.common.jsonio import load_json
from mfsgen.common.steps import ShardIdentity


@dataclass(frozen=True)
class ShardStats(ShardIdentity):
    """A complete shard: its counts, failures by reason and code, seconds per step (and the
    writer's), wall time and the tar's size in bytes."""

    ok: int = 0
    failed: int = 0
    failures: dict[str, int] = field(default_factory=dict)
    failure_codes: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)
    wall_seconds: float = 0.0
    tar_bytes: int = 0

    def to_json(self) -> bytes:
        return ShardIdentity.marker_bytes(asdict(self))

    @classmethod
    def from_json(cls, data: str | bytes) -> ShardStats:
        """Raises ValueError for a file that is not a shard's stats (truncated, edited, older)."""
        return cls.from_mapping(load_json(data))

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> ShardStats:
        """The stats of their JSON form; ValueError for a mapping that is not one."""
        try:
            return cls(**ShardIdentity.marker_fields(dict(values)))
        except (TypeError, KeyError, AttributeError, ValueError) as error:
            raise ValueError(f"not a shard stats file: {error}") from error
