from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from mvsrecon.errors import ImageReadError, InputError
from mvsrecon.io.images import image_size, list_images, read_image, write_image


def _pattern(h=6, w=8) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 30, y * 40, (x + y) * 10], axis=-1).astype(np.uint8)  # H,W,3


def test_png_round_trip_is_exact(tmp_path):
    rgb = _pattern()
    write_image(tmp_path / "a.png", rgb)
    out = read_image(tmp_path / "a.png")
    assert out.dtype == np.uint8 and out.shape == (6, 8, 3)
    np.testing.assert_array_equal(out, rgb)
    assert image_size(tmp_path / "a.png") == (8, 6)
    assert not list(tmp_path.glob(".tmp*"))


def test_jpeg_round_trip_is_close(tmp_path):
    rgb = np.full((16, 16, 3), (200, 100, 50), np.uint8)
    write_image(tmp_path / "a.JPG", rgb)
    assert Image.open(tmp_path / "a.JPG").format == "JPEG"
    assert np.abs(read_image(tmp_path / "a.JPG").astype(int) - rgb).max() <= 3


def test_exif_orientation_is_applied(tmp_path):
    rgb = np.zeros((4, 10, 3), np.uint8)  # stored 10 wide, 4 high
    rgb[0, 0] = 255  # stored top-left corner white
    exif = Image.Exif()
    exif[0x0112] = 6  # display = stored rotated 90 degrees clockwise
    Image.fromarray(rgb).save(tmp_path / "r.png", exif=exif)
    out = read_image(tmp_path / "r.png")
    assert out.shape == (10, 4, 3)
    assert image_size(tmp_path / "r.png") == (4, 10)
    # rotating clockwise moves the stored top-left corner to the top-right
    assert out[0, 3].min() == 255 and out[0, 0].max() == 0


def test_gray_rgba_and_16bit_become_rgb8(tmp_path):
    gray = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20
    Image.fromarray(gray, "L").save(tmp_path / "g.png")
    np.testing.assert_array_equal(read_image(tmp_path / "g.png"), np.repeat(gray[..., None], 3, 2))

    rgba = np.dstack([_pattern(3, 4), np.full((3, 4), 7, np.uint8)])
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), rgba[..., :3])

    g16 = (np.arange(12, dtype=np.uint16).reshape(3, 4) * 5000)
    Image.fromarray(g16).save(tmp_path / "g16.png")
    out = read_image(tmp_path / "g16.png")
    assert out.dtype == np.uint8 and out.shape == (3, 4, 3)
    np.testing.assert_array_equal(out[..., 1], (g16 >> 8).astype(np.uint8))

    import cv2
    rng = np.random.default_rng(0)
    rgb16 = rng.integers(0, 65536, (3, 4, 3)).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "c16.tif"), rgb16[..., ::-1])  # cv2 writes BGR
    np.testing.assert_array_equal(read_image(tmp_path / "c16.tif"), (rgb16 >> 8).astype(np.uint8))


def test_truncated_and_garbage_files_raise_image_read_error(tmp_path):
    rng = np.random.default_rng(0)
    write_image(tmp_path / "full.jpg", rng.integers(0, 255, (64, 64, 3)).astype(np.uint8))
    data = (tmp_path / "full.jpg").read_bytes()
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(ImageReadError) as e:
        read_image(tmp_path / "cut.jpg")
    assert e.value.path == tmp_path / "cut.jpg" and "cut.jpg" in str(e.value)
    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(ImageReadError):
        read_image(tmp_path / "text.png")
    with pytest.raises(ImageReadError):
        image_size(tmp_path / "text.png")
    with pytest.raises(InputError, match="not found"):
        read_image(tmp_path / "missing.png")


def test_write_rejects_unknown_suffix(tmp_path):
    with pytest.raises(InputError, match="suffix"):
        write_image(tmp_path / "a.gif", _pattern())


def test_list_images_sorted_case_insensitive_with_skips(tmp_path):
    for name in ["b.JPG", "a.png", "c.TiFf", "d.webp", "e.bmp", "f.jpeg", "notes.txt", "._b.JPG"]:
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "sub.png").mkdir()
    images, skipped = list_images(tmp_path)
    assert [p.name for p in images] == ["a.png", "b.JPG", "c.TiFf", "d.webp", "e.bmp", "f.jpeg"]
    assert [p.name for p in skipped] == ["._b.JPG", "notes.txt"]


def test_list_images_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        list_images(tmp_path / "nope")
    (tmp_path / "readme.md").write_text("x")
    with pytest.raises(InputError, match="no images") as e:
        list_images(tmp_path)
    assert e.value.fix and ".jpg" in e.value.fix
    with pytest.raises(InputError, match="got a file"):
        list_images(tmp_path / "readme.md")


def test_real_photo_header_size_matches_decode(shared_dir):
    photo = shared_dir / "data" / "fox" / "images" / "0001.jpg"
    if not photo.is_file():
        pytest.skip("fox sample missing")
    w, h = image_size(photo)
    assert read_image(photo).shape == (h, w, 3)
