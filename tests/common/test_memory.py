import resource
import sys

import numpy as np
import pytest

from mfsgen.common.memory import keep_freed_memory
from mfsgen.shards.members import encode_sample
from mfsgen.synthesis.mfs import synthesize


def _page_faults_per_sample(count: int) -> float:
    """Minor page faults of making and encoding a 640x480 sample, per sample."""
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    depth = np.add.outer(np.linspace(1, 3, 480), np.linspace(0, 1, 640)).astype(np.float32)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for seed in range(count):
        result = synthesize(image, depth, image[::-1], rng=seed)
        encode_sample(image, result.right, result.disparity, result.covered, {})
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / count


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_sample_reuses_the_memory_the_last_one_freed():
    assert keep_freed_memory() is True
    assert keep_freed_memory() is True  # once per process, then cached
    _page_faults_per_sample(2)  # the heap grows to the working set once
    # Given back to the system, its megabyte arrays fault in fresh pages every time: ~730 a sample
    # here without the setting, ~75 with it (small blocks that Python itself maps and unmaps).
    assert _page_faults_per_sample(6) < 250
