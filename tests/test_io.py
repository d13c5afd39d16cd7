"""drnerf.io: EXR named channels (half/float), PNG, sRGB curves, atomic writes, bad files."""
import os

import numpy as np
import OpenEXR
import pytest

from drnerf.errors import UserError
from drnerf.io import (atomic_output, linear_to_srgb, read_exr, read_image, srgb_to_linear,
                       write_exr, write_png)


def test_exr_float_round_trip_is_exact_with_any_channel_names(tmp_path, rng):
    chans = {"view.R": rng.random((5, 7)), "view.G": rng.random((5, 7)),
             "Z": rng.random((5, 7)) * 9,
             "depth": np.arange(35.0).reshape(5, 7)}
    write_exr(tmp_path / "a.exr", chans, half=False)
    back = read_exr(tmp_path / "a.exr")
    assert sorted(back) == sorted(chans)
    for k, v in chans.items():
        assert back[k].dtype == np.float32 and back[k].shape == (5, 7)
        np.testing.assert_array_equal(back[k], v.astype(np.float32))


def test_exr_half_stores_half_pixels_rounded_like_numpy_float16(tmp_path, rng):
    x = rng.random((4, 6)) * 100
    write_exr(tmp_path / "h.exr", {"R": x, "G": x, "B": x}, half=True)
    # the file itself holds HALF channels (read with the OpenEXR package directly)
    with OpenEXR.File(str(tmp_path / "h.exr"), separate_channels=True) as f:
        assert f.channels()["R"].pixels.dtype == np.float16
    back = read_exr(tmp_path / "h.exr")["R"]
    np.testing.assert_array_equal(back, x.astype(np.float16).astype(np.float32))
    # half keeps 11 significant bits: relative rounding error <= 2^-11
    assert np.max(np.abs(back - x) / x) <= 2.0 ** -11


def test_read_image_exr_orders_rgba_by_name(tmp_path):
    one = np.ones((2, 3))
    write_exr(tmp_path / "c.exr", {"A": 4 * one, "B": 3 * one, "Z": 9 * one, "G": 2 * one,
                                   "R": 1 * one}, half=False)
    img = read_image(tmp_path / "c.exr")
    assert img.shape == (2, 3, 4)
    np.testing.assert_array_equal(img[0, 0], [1, 2, 3, 4])


def test_png_round_trip_and_value_scaling(tmp_path):
    img = np.array([[[0.0, 0.5, 1.0], [0.2, 1.7, -1.0]]])  # 1 x 2 x 3, out of range clipped
    write_png(tmp_path / "p.png", img)
    back = read_image(tmp_path / "p.png")
    # round(255 x) / 255: 0.5 -> 128/255 (127.5 rounds to even 128), 0.2 -> 51/255
    np.testing.assert_array_equal(back * 255, [[[0, 128, 255], [51, 255, 0]]])
    gray = np.array([[0, 10], [200, 255]], dtype=np.uint8)
    write_png(tmp_path / "g.png", gray)
    g = read_image(tmp_path / "g.png")
    assert g.shape == (2, 2, 1)
    np.testing.assert_array_equal(g[..., 0] * 255, gray)


def test_jpeg_is_read_as_stored_values(tmp_path):
    import imageio.v3 as iio

    iio.imwrite(tmp_path / "c.jpg", np.full((16, 16, 3), 128, np.uint8), quality=95)
    img = read_image(tmp_path / "c.jpg")
    assert img.shape == (16, 16, 3)
    np.testing.assert_allclose(img, 128 / 255, atol=2 / 255)  # lossy, flat area: +-2 levels


def test_srgb_curves_hand_values_and_inverse():
    # ((0.5 + 0.055) / 1.055) ** 2.4 = 0.5260663507 ** 2.4 = 0.2140411
    assert srgb_to_linear(np.float64(0.5)) == pytest.approx(0.2140411, abs=1e-7)
    assert srgb_to_linear(np.float64(0.04045)) == pytest.approx(0.04045 / 12.92, rel=1e-12)
    assert linear_to_srgb(np.float64(1.0)) == pytest.approx(1.0, abs=1e-12)
    assert linear_to_srgb(np.float64(0.001)) == pytest.approx(0.01292, rel=1e-12)
    x = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-12)
    # continuous at the knee (0.0031308 linear <-> 0.04045 encoded)
    assert 1.055 * 0.0031308 ** (1 / 2.4) - 0.055 == pytest.approx(12.92 * 0.0031308, abs=1e-6)


def test_atomic_output_leaves_nothing_on_error(tmp_path):
    target = tmp_path / "out.png"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_output(target) as tmp:
            tmp.write_bytes(b"half-written")
            raise RuntimeError("interrupted")
    assert target.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["out.png"]
    with atomic_output(target) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".png"
        tmp.write_bytes(b"new")
    assert target.read_bytes() == b"new" and os.listdir(tmp_path) == ["out.png"]


@pytest.mark.parametrize("name, content", [("bad.exr", b"not an exr"), ("bad.png", b"\x89PNG junk"),
                                           ("text.jpg", b"hello"), ("x.tiff", b"II*\x00")])
def test_unreadable_files_raise_user_error_naming_the_path(tmp_path, name, content):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(UserError, match=name):
        read_image(tmp_path / name)


def test_missing_file_and_missing_folder(tmp_path):
    with pytest.raises(UserError, match="nope.exr"):
        read_exr(tmp_path / "nope.exr")
    with pytest.raises(UserError, match="does not exist"):
        write_exr(tmp_path / "no_dir" / "a.exr", {"R": np.zeros((2, 2))})
