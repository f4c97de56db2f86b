"""ISA-L's deflate at one stream address (mfsgen.common.isal_deflate): isal_zlib.compress's bytes,
whatever the stream held, wherever the input lies, from threads and forked processes alike.
(isal_zlib.compress keeps its stream on the stack, so for an input whose first bytes use the hash
slot its address picks, about one process in 8,192, it gives other bytes: see the module; the
photo rows here do not start with a run of one byte, the commonest such input.)"""

import ctypes
import hashlib
import multiprocessing
import threading
import zlib

import numpy as np
import pytest
import skimage.data
from isal import isal_zlib

from mfsgen.common import isal_deflate
from tests.helpers.isal import printed_with_the_stream_address_taken


def up_filtered_rows() -> np.ndarray:
    """A photo's rows as the PNG writer deflates them: (H, 1 + W * 3) uint8, filter byte 2 first."""
    rows = skimage.data.astronaut()[:200].reshape(200, -1)
    filtered = np.empty((200, rows.shape[1] + 1), np.uint8)
    filtered[:, 0] = 2
    filtered[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=filtered[1:, 1:])
    return filtered


@pytest.mark.parametrize("level", isal_deflate.LEVELS)
def test_the_bytes_of_isal_zlib_compress_at_every_level(level):
    rows = up_filtered_rows()
    for data in (rows[:4], b"", b"x", np.random.default_rng(level).integers(0, 256, 300_000, dtype=np.uint8)):
        assert isal_deflate.zlib_compress(data, level) == isal_zlib.compress(data, level)
    for data in (rows, np.zeros(3_000_000, np.uint8)):  # level 0's static codes: an output larger than the first buffers
        assert zlib.decompress(isal_deflate.zlib_compress(data, level)) == data.tobytes()


def test_the_same_bytes_whatever_the_stream_held_or_where_the_input_lies():
    rows = up_filtered_rows()
    expected = isal_deflate.zlib_compress(rows)
    ctypes.memset(isal_deflate.STREAM_ADDRESS, 0xAB, 1 << 18)  # the stream mapped by the first call
    shifted = np.empty(rows.nbytes + 3, np.uint8)[3:]  # another address, not 4-byte aligned
    shifted[:] = rows.reshape(-1)
    assert isal_deflate.zlib_compress(shifted) == expected
    isal_deflate.zlib_compress(np.zeros(5_000_000, np.uint8))  # a larger output buffer in between
    assert isal_deflate.zlib_compress(rows) == expected


def test_threads_share_the_one_stream():
    rows = up_filtered_rows()
    inputs = [np.roll(rows, shift, axis=1) for shift in range(8)]
    expected = [isal_deflate.zlib_compress(data) for data in inputs]
    results: dict[int, bytes] = {}

    def compress(index: int) -> None:
        results[index] = isal_deflate.zlib_compress(inputs[index])

    threads = [threading.Thread(target=compress, args=(index,)) for index in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert [results[index] for index in range(8)] == expected


def _digest(data: np.ndarray) -> str:
    return hashlib.sha256(isal_deflate.zlib_compress(data)).hexdigest()


def test_a_forked_process_keeps_the_mapping_and_the_bytes():
    rows = up_filtered_rows()
    isal_deflate.zlib_compress(rows)  # mapped before the fork
    with multiprocessing.get_context("fork").Pool(1) as pool:
        assert pool.apply(_digest, (rows,)) == _digest(rows)


def test_an_address_in_use_is_a_clear_error():
    printed = printed_with_the_stream_address_taken("""
from mfsgen.common import isal_deflate
try:
    isal_deflate.zlib_compress(b"abc")
except RuntimeError as error:
    print(error)
""")
    assert f"at {isal_deflate.STREAM_ADDRESS:#x}, which this process has in use" in printed
    assert "png_encoder: libdeflate" in printed


def test_another_stream_layout_is_refused_before_any_byte():
    buffer = ctypes.create_string_buffer(64)
    with pytest.raises(RuntimeError, match="another isal_zstream layout"):
        isal_deflate._check_layout(lambda address: None, ctypes.addressof(buffer))  # an init that sets nothing


def test_levels_outside_isa_l_s_are_refused():
    with pytest.raises(ValueError, match="levels are 0-3, got 4"):
        isal_deflate.zlib_compress(b"abc", 4)


def _crc32c_of_word(word: int) -> int:
    """What x86's ``crc32 r32, r32`` gives from 0: the CRC-32C of the word's 4 bytes, no inversions."""
    crc = 0
    for byte in word.to_bytes(4, "little"):
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc


LEVEL_1_HASH_MASK = 8191  # level 1's hash table (8 K entries), for inputs of 4 KiB and more


def _garbage_slot(address: int) -> int:
    """The hash slot ISA-L's level-1 body gives the stream's third byte (the module's docstring)."""
    return _crc32c_of_word((address >> 16) & 0xFFFF_FFFF) & LEVEL_1_HASH_MASK


def _compress_with_stream_at(address: int, data: np.ndarray) -> bytes:
    """``zlib_compress``'s bytes with the stream mapped at ``address`` instead of STREAM_ADDRESS."""
    opened = isal_deflate._open_stream()
    isal_deflate._map_stream(address)
    try:
        stream = isal_deflate._Stream(address, (ctypes.c_char * 64).from_address(address), opened.deflate_init, opened.deflate)
        return isal_deflate._deflate(stream, data, 1)
    finally:
        libc = ctypes.CDLL(None)
        libc.munmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t]
        libc.munmap(address, isal_deflate._MAPPING_BYTES)


def _block_with_slot(slot: int) -> int:
    """A 64 KiB-aligned address beyond the module's own mapping whose garbage slot is ``slot``."""
    for block in range(isal_deflate._MAPPING_BYTES // (1 << 16) + 1, 1 << 20):
        address = isal_deflate.STREAM_ADDRESS + (block << 16)
        if _garbage_slot(address) == slot:
            return address
    raise AssertionError(f"no block with slot {slot}")


def test_the_stream_address_matters_only_through_the_third_byte_s_hash_slot():
    # A row that starts with a run of one byte: the third byte's slot decides whether it matches
    # the second (distance 1) or is a literal before a match at distance 2.
    data = up_filtered_rows().reshape(-1).copy()
    data[1:41] = 0x42
    run_slot = _crc32c_of_word(0x4242_4242) & LEVEL_1_HASH_MASK
    fixed = isal_deflate.zlib_compress(data)
    assert _garbage_slot(isal_deflate.STREAM_ADDRESS) != run_slot
    same_slot = _block_with_slot(_garbage_slot(isal_deflate.STREAM_ADDRESS))
    assert _compress_with_stream_at(same_slot, data) == fixed
    hit = _compress_with_stream_at(_block_with_slot(run_slot), data)
    assert hit != fixed, "ISA-L no longer hashes the stream's address: update isal_deflate's docstring"
    assert zlib.decompress(hit) == zlib.decompress(fixed) == data.tobytes()
