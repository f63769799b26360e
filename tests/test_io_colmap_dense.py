from __future__ import annotations

import struct

import numpy as np
import pytest

from mvsrecon.errors import FormatError, InputError
from mvsrecon.io.colmap_dense import read_colmap_array, write_colmap_array


def _hand_built(width: int, height: int, channels: int, values) -> bytes:
    """COLMAP layout written out by hand: header, then values in file order."""
    return f"{width}&{height}&{channels}&".encode() + struct.pack(f"<{len(values)}f", *values)


def test_depth_bytes_match_hand_built_fixture(tmp_path):
    depth = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]], dtype=np.float32)  # H=2, W=3
    write_colmap_array(tmp_path / "d.bin", depth)
    assert (tmp_path / "d.bin").read_bytes() == _hand_built(3, 2, 1, [1, 2, 3, 4, 5, 6.5])


def test_normal_bytes_match_hand_built_fixture(tmp_path):
    # normal at (y, x) = (100*y + 10*x + c) for channel c: file order is channel, row, column
    normals = np.array([[[100 * y + 10 * x + c for c in range(3)] for x in range(2)] for y in range(2)],
                       dtype=np.float32)  # H=2, W=2, C=3
    expected = _hand_built(2, 2, 3, [0, 10, 100, 110, 1, 11, 101, 111, 2, 12, 102, 112])
    write_colmap_array(tmp_path / "n.bin", normals)
    assert (tmp_path / "n.bin").read_bytes() == expected
    (tmp_path / "hand.bin").write_bytes(expected)
    back = read_colmap_array(tmp_path / "hand.bin")
    assert back.shape == (2, 2, 3) and back.dtype == np.float32
    np.testing.assert_array_equal(back, normals)


def test_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    depth = rng.uniform(1, 5, size=(7, 9)).astype(np.float32)
    normals = rng.normal(size=(7, 9, 3)).astype(np.float32)
    write_colmap_array(tmp_path / "d.bin", depth)
    write_colmap_array(tmp_path / "n.bin", normals)
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "d.bin"), depth)
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "n.bin"), normals)


def test_agrees_with_pycolmap_depth_map(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    depth = np.arange(20, dtype=np.float32).reshape(4, 5) + 0.25
    pycolmap.DepthMap.from_array(depth, 0.0, 30.0).write(str(tmp_path / "theirs.bin"))
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "theirs.bin"), depth)
    write_colmap_array(tmp_path / "ours.bin", depth)
    assert (tmp_path / "ours.bin").read_bytes() == (tmp_path / "theirs.bin").read_bytes()
    theirs = pycolmap.DepthMap()
    theirs.read(str(tmp_path / "ours.bin"))
    assert (theirs.width, theirs.height) == (5, 4)
    np.testing.assert_array_equal(theirs.to_array(), depth)


@pytest.mark.parametrize("content, what", [
    (b"3&2&1&" + b"\0" * 20, "header says 3x2x1"),            # 5 floats for 6
    (b"3&2&1&" + b"\0" * 28, "header says 3x2x1"),            # 7 floats for 6
    (b"\x89PNG\r\n\x1a\n" + b"\0" * 24, "not 'W&H&C&'"),
    (b"3&2&" + b"\0" * 24, "not 'W&H&C&'"),
    (b"0&2&1&", "header says 0x2x1"),
])
def test_inconsistent_header_raises_format_error(tmp_path, content, what):
    path = tmp_path / "bad.bin"
    path.write_bytes(content)
    with pytest.raises(FormatError, match=what) as e:
        read_colmap_array(path)
    assert e.value.path == path and str(path) in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_colmap_array(tmp_path / "nope.bin")
