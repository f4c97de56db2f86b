"""mfsgen export with conf.png: written where a format has a place for it, a note where not."""

from __future__ import annotations

import numpy as np

from mfsgen.common.codecs import CONFIDENCE_SCALE, decode_confidence
from mfsgen.loaders.export import export
from tests.helpers.shards import build_output


def test_confidence_is_exported_where_the_format_has_a_place(tmp_path):
    built = build_output(tmp_path / "out", 2, size=(64, 48), confidence=True)
    tolerance = 0.5 / CONFIDENCE_SCALE + 1e-6
    summary = export(built.root, tmp_path / "mb", "middlebury", progress=False)
    # the note kitti gives (below); a note's text may name the output's path, which holds this test's name
    assert not any("no place for a confidence map" in note for note in summary["notes"])
    for i, sample in built.samples.items():
        full = decode_confidence((tmp_path / f"mb/trainingF/{i:09d}/conf0.png").read_bytes())
        np.testing.assert_allclose(full, sample["confidence"], atol=tolerance)
        quarter = decode_confidence((tmp_path / f"mb/trainingQ/{i:09d}/conf0.png").read_bytes())
        assert quarter.shape == (12, 16) and 0 <= quarter.min() <= quarter.max() <= 1
    export(built.root, tmp_path / "sf", "sceneflow", progress=False)
    assert len(list((tmp_path / "sf/confidence").rglob("*.png"))) == 2
    kitti = export(built.root, tmp_path / "kitti", "kitti", progress=False)
    assert any("no place for a confidence map" in note for note in kitti["notes"])
    assert not list((tmp_path / "kitti").rglob("conf*"))
