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


def _png16_by_hand(path, a, filters=(0,)):
    """A 16-bit PNG of uint16 ``a`` [H, W, C] (C 1-4), written without pypng or Pillow: rows
    filtered with type 0 (none) or 1 (sub: each byte minus the byte one pixel to its left,
    mod 256), cycling through ``filters``."""
    import struct
    import zlib

    h, w, c = a.shape
    raw = b""
    for y in range(h):
        row = np.frombuffer(a[y].astype(">u2").tobytes(), np.uint8).astype(np.int64)
        kind = filters[y % len(filters)]
        if kind == 1:
            bpp = 2 * c
            row = (row - np.concatenate([np.zeros(bpp, np.int64), row[:-bpp]])) % 256
        raw += bytes([kind]) + row.astype(np.uint8).tobytes()

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(
            ">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 16, {1: 0, 2: 4, 3: 2, 4: 6}[c], 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
                     + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


@pytest.mark.parametrize("channels", [1, 2, 3, 4])
def test_16_bit_pngs_keep_their_16_bits(tmp_path, rng, channels):
    """Pillow reads 16-bit colour PNGs at 8 bits (each value's high byte); drnerf reads every
    16-bit PNG at its full precision: values / 65535, exactly as written."""
    a = rng.integers(0, 65536, size=(5, 7, channels)).astype(np.uint16)
    path = tmp_path / "a.png"
    _png16_by_hand(path, a, filters=(0, 1))
    got = read_image(path)
    assert got.shape == (5, 7, channels)
    np.testing.assert_array_equal(got, a.astype(np.float32) / np.float32(65535))
    assert np.any(np.round(got * 65535) % 257 != 0)          # not 8-bit values scaled


def test_compare_of_16_bit_pngs_is_the_numpy_psnr(tmp_path, rng, capsys):
    """Two 16-bit RGBA images 100/65535 apart: drnerf compare's PSNR is numpy's on the 16-bit
    values (56.33 dB), not that of their high bytes."""
    import json

    from drnerf.cli import main

    a = rng.integers(2000, 60000, size=(6, 8, 4)).astype(np.uint16)
    a[..., 3] = 65535
    b = a.copy()
    b[..., :3] += 100
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _png16_by_hand(tmp_path / "a" / "x.png", a)
    _png16_by_hand(tmp_path / "b" / "x.png", b)
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--metrics", "psnr",
                 "--json", str(tmp_path / "c.json")]) == 0
    psnr = json.loads((tmp_path / "c.json").read_text())["pairs"][0]["values"]["psnr"]
    expect = 10 * np.log10(1.0 / (100 / 65535) ** 2)
    assert psnr == pytest.approx(expect, abs=0.01) and expect == pytest.approx(56.33, abs=0.01)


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


def test_palette_and_colour_keyed_transparency_is_alpha(tmp_path):
    """A palette PNG with transparent entries (tRNS) and a grey PNG with a transparent colour
    key read as RGBA: alpha 0 exactly where the file says transparent, the colours as the
    palette gives them; a palette PNG without transparency stays RGB."""
    from PIL import Image

    idx = np.zeros((6, 5), np.uint8)
    idx[2:4, 1:4] = 1
    idx[0, 0] = 2
    im = Image.fromarray(idx, mode="P")
    im.putpalette([10, 20, 30, 200, 100, 50, 0, 0, 255] + [0] * (256 * 3 - 9))
    im.save(tmp_path / "p.png", transparency=0)              # entry 0 transparent
    got = read_image(tmp_path / "p.png")
    assert got.shape == (6, 5, 4)
    np.testing.assert_array_equal(got[..., 3], (idx != 0).astype(np.float32))
    np.testing.assert_allclose(got[2, 1, :3], np.array([200, 100, 50]) / 255, atol=1e-7)
    np.testing.assert_allclose(got[0, 0, :3], np.array([0, 0, 255]) / 255, atol=1e-7)
    im.save(tmp_path / "opaque.png")
    assert read_image(tmp_path / "opaque.png").shape == (6, 5, 3)
    grey = (idx * 100).astype(np.uint8)
    Image.fromarray(grey, mode="L").save(tmp_path / "l.png", transparency=100)
    got = read_image(tmp_path / "l.png")
    np.testing.assert_array_equal(got[..., 3], (grey != 100).astype(np.float32))
    np.testing.assert_allclose(got[..., 0], grey / 255, atol=1e-7)


def test_a_multi_part_exr_gives_the_channels_of_every_part(tmp_path, rng):
    """A two-part EXR (depth in the first part, colour in the second, as compositing tools
    write them) reads as one set of channels; a name that two parts share keeps the first
    part's under its name and the second's under '<part>.<name>'; read_image takes the
    colour."""
    def part(name, channels):
        return OpenEXR.Part({"compression": OpenEXR.ZIP_COMPRESSION,
                             "type": OpenEXR.scanlineimage, "name": name}, channels)

    z, rgb = rng.random((3, 4)).astype(np.float32), rng.random((3, 4, 3)).astype(np.float32)
    colour = {c: np.ascontiguousarray(rgb[..., k]) for k, c in enumerate("RGB")}
    OpenEXR.File([part("aux", {"depth": z, "G": z}), part("beauty", colour)]).write(
        str(tmp_path / "m.exr"))
    got = read_exr(tmp_path / "m.exr")
    assert sorted(got) == ["B", "G", "R", "beauty.G", "depth"]
    np.testing.assert_array_equal(got["depth"], z)
    np.testing.assert_array_equal(got["G"], z)
    np.testing.assert_array_equal(got["beauty.G"], rgb[..., 1])
    OpenEXR.File([part("aux", {"depth": z}), part("beauty", colour)]).write(
        str(tmp_path / "n.exr"))
    np.testing.assert_array_equal(read_image(tmp_path / "n.exr"), rgb)


def test_a_cmyk_jpeg_reads_as_rgb_not_as_rgba(tmp_path):
    """A CMYK JPEG (print software writes them) has four planes that are not R, G, B, A: it
    reads as the RGB image Pillow converts it to (its own conversion of the same file), never
    with K as alpha. A flat colour round-trips through CMYK to within JPEG's rounding."""
    from PIL import Image

    rgb = np.zeros((16, 16, 3), np.uint8)
    rgb[...] = (200, 120, 40)
    Image.fromarray(rgb).convert("CMYK").save(tmp_path / "c.jpg", quality=95)
    got = read_image(tmp_path / "c.jpg")
    with Image.open(tmp_path / "c.jpg") as im:
        assert im.mode == "CMYK"
        want = np.asarray(im.convert("RGB"), np.float32) / 255
    assert got.shape == (16, 16, 3)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_allclose(got.mean(axis=(0, 1)), np.array([200, 120, 40]) / 255, atol=0.02)


def test_an_output_file_whose_folder_is_a_file_is_named_so(tmp_path):
    """check_output_file: 'x/m.ply' where x is a file says x is a file (not that a folder is
    missing); a missing folder, a folder given as the file, and a good path as before."""
    from drnerf.io import check_output_file

    (tmp_path / "afile").write_text("x")
    with pytest.raises(UserError, match=r"'.*afile' is a file, not a folder"):
        check_output_file(tmp_path / "afile" / "m.ply", "--mesh")
    with pytest.raises(UserError, match=r"'.*afile' is a file, not a folder"):
        check_output_file(tmp_path / "afile" / "sub" / "m.ply", "--mesh")
    with pytest.raises(UserError, match="does not exist"):
        check_output_file(tmp_path / "no_dir" / "m.ply", "--mesh")
    with pytest.raises(UserError, match="it is a folder"):
        check_output_file(tmp_path, "--mesh")
    check_output_file(tmp_path / "m.ply", "--mesh")
