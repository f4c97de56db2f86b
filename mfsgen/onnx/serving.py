"""A step's network in the executor's own servers (Ray actors, one per GPU) instead of each worker.

The service opens the network's session there once, at start-up; each worker gets the network
with ``served`` set (:attr:`mfsgen.onnx.network.OnnxNetwork.served`), so its inference calls go
to those servers and it never opens the model file. Every call is the one an inline worker makes
on the same batch, on the same provider: the bytes are the inline run's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

from mfsgen.common.steps import NetworkHost, SameForEveryShard, Service, ServiceRun
from mfsgen.onnx.network import OnnxNetwork


class NetworkService(Service):
    """``network`` served by ``host`` for the step's workers; ``hand`` makes what the step is
    handed from the served network (the depth step's source, the model fill itself)."""

    def __init__(self, name: str, network: OnnxNetwork[Any], host: NetworkHost, hand: Callable[[Any], Any]) -> None:
        super().__init__(name, "pass")
        self.network, self.host, self.hand = network, host, hand

    def start(self, run: ServiceRun) -> SameForEveryShard:
        served = self.host.serve(self.name, self.network)
        return SameForEveryShard(self.hand(replace(self.network, served=served, _session=None)))

    def summary(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "served_by": type(self.host).__name__,
            "model": self.network.name,
            "model_sha256": self.network.sha256,
        }
