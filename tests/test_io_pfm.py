from __future__ import annotations

import numpy as np
import pytest

from mvsrecon.errors import FormatError, InputError
from mvsrecon.io.pfm import read_pfm, write_pfm


def test_round_trip_gray_and_colour(tmp_path):
    rng = np.random.default_rng(0)
    gray = rng.normal(size=(5, 7)).astype(np.float32)
    colour = rng.normal(size=(4, 6, 3)).astype(np.float32)
    write_pfm(tmp_path / "g.pfm", gray)
    write_pfm(tmp_path / "c.pfm", colour)
    g, c = read_pfm(tmp_path / "g.pfm"), read_pfm(tmp_path / "c.pfm")
    assert g.dtype == np.float32 and g.shape == (5, 7)
    np.testing.assert_array_equal(g, gray)
    assert c.shape == (4, 6, 3)
    np.testing.assert_array_equal(c, colour)


def test_written_bytes_follow_the_format(tmp_path):
    a = np.array([[1, 2, 3], [4, 5, 6]], dtype=np.float32)
    write_pfm(tmp_path / "a.pfm", a)
    data = (tmp_path / "a.pfm").read_bytes()
    header = b"Pf\n3 2\n-1.0\n"
    assert data.startswith(header)
    # bottom row first, little-endian
    np.testing.assert_array_equal(np.frombuffer(data[len(header):], "<f4"), [4, 5, 6, 1, 2, 3])


def test_reads_big_endian_colour(tmp_path):
    a = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3)
    body = np.ascontiguousarray(a[::-1]).astype(">f4").tobytes()
    (tmp_path / "be.pfm").write_bytes(b"PF\n3 2\n1.0\n" + body)
    np.testing.assert_array_equal(read_pfm(tmp_path / "be.pfm"), a)


def test_header_on_one_line_is_accepted(tmp_path):
    body = np.array([7.0, 8.0], "<f4").tobytes()
    (tmp_path / "x.pfm").write_bytes(b"Pf 2 1 -1\n" + body)
    np.testing.assert_array_equal(read_pfm(tmp_path / "x.pfm"), [[7.0, 8.0]])


def test_bad_inputs(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_pfm(tmp_path / "missing.pfm")
    (tmp_path / "junk.pfm").write_bytes(b"P6\n1 1\n255\nabc")
    with pytest.raises(FormatError, match="not a PFM") as e:
        read_pfm(tmp_path / "junk.pfm")
    assert e.value.path == tmp_path / "junk.pfm"
    (tmp_path / "short.pfm").write_bytes(b"Pf\n4 4\n-1\n" + b"\0" * 12)
    with pytest.raises(FormatError, match="truncated"):
        read_pfm(tmp_path / "short.pfm")
    (tmp_path / "nan.pfm").write_bytes(b"Pf\nfour 4\n-1\n")
    with pytest.raises(FormatError):
        read_pfm(tmp_path / "nan.pfm")
    with pytest.raises(ValueError):
        write_pfm(tmp_path / "bad.pfm", np.zeros((2, 2, 2), np.float32))
