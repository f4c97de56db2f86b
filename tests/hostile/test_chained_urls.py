"""fsspec's chained URLs (``simplecache::...``, ``filecache::file://...``) are opened nowhere: their
cache layers copy what they read into folders outside the output folder (a manifest's
``storage_options`` one, or the system's temporary folder, left behind by a killed run). A
manifest naming one is refused by key before anything is read, and the storage layer opens none
(an index row's or an option's)."""

from __future__ import annotations

import re

import pytest

from mfsgen.common import storage
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.manifest import ManifestError
from tests.helpers.manifests import folder_run


@pytest.mark.parametrize(
    ("section", "url"),
    [
        ("inputs", "filecache::file://{images}"),
        ("inputs", "simplecache::{images}"),
        ("output", "simplecache::file://{out}"),
        ("depth", "blockcache::file://{out}/cache"),
    ],
)
def test_a_manifest_naming_a_chained_url_is_refused_by_key(tmp_path, section, url):
    images, out = tmp_path / "images", tmp_path / "out"
    images.mkdir()
    raw = folder_run(images, out, 4, depth={"model": "builtin"})
    location = url.format(images=images, out=out)
    if section == "inputs":
        raw["inputs"][0]["path"], key = location, "inputs[0].path"
    elif section == "output":
        raw["output"]["dir"], key = location, "output.dir"
    else:
        raw["depth"]["cache_dir"], key = location, "depth.cache_dir"
    with pytest.raises(ManifestError, match=re.escape(key) + ": .*chained fsspec URL"):
        manifest_module.validate(raw)
    assert not out.exists()


@pytest.mark.parametrize("url", ["simplecache::file:///tmp/x", "zip://a.txt::file:///tmp/a.zip"])
def test_the_storage_layer_opens_no_chained_url(url):
    with pytest.raises(storage.StorageError, match="chained fsspec URL"):
        storage.DEFAULT.filesystem(url)


def test_an_ipv6_host_is_no_chain():
    assert storage.chained_url_problem("http://[::1]:8000/images/") is None
