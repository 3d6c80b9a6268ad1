"""images.py: files and arrays as (H, W) uint8 gray, each rule against a float64 NumPy reference written here."""

import logging
import shutil

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from PIL import Image

from sensorimotor_jax import images
from sensorimotor_jax.images import (
    IMAGE_SUFFIXES,
    NATURAL_IMAGES,
    TEXTURE_IMAGES,
    ImageFolder,
    load_images,
    rgb_to_gray,
    skimage_images,
    to_gray8,
)


# ------------------------------------------------------------------------------------------ references
def ref_luma(rgb) -> np.ndarray:
    """BT.601 luma in float64, unrounded."""
    rgb = np.asarray(rgb, dtype=np.float64)
    return 0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]


def ref_u8_from_u16(x) -> np.ndarray:
    return np.array([round(v / 257) for v in np.asarray(x, dtype=np.float64).ravel()],
                    dtype=np.uint8).reshape(np.shape(x))


def ref_u8_from_float(x) -> np.ndarray:
    return np.array([round(v * 255) for v in np.asarray(x, dtype=np.float64).ravel()],
                    dtype=np.uint8).reshape(np.shape(x))


def ref_u8_from_luma(rgb) -> np.ndarray:
    return np.array([round(v) for v in ref_luma(rgb).ravel()], dtype=np.uint8).reshape(np.shape(rgb)[:2])


def _u16_spanning(rng, shape) -> np.ndarray:
    x = rng.integers(0, 65536, size=shape).astype(np.uint16)
    x.flat[:4] = (0, 65535, 128, 129)  # the ends and the first rounding step (128 -> 0, 129 -> 1)
    return x


def _save(path, array, mode=None, **kw):
    im = Image.fromarray(array) if mode is None else Image.fromarray(array).convert(mode)
    im.save(path, **kw)
    return path


# ------------------------------------------------------------------------------------------- to_gray8
def test_uint8_is_returned_without_copy(rng):
    x = rng.integers(0, 256, size=(7, 9), dtype=np.uint8)
    assert to_gray8(x) is x


def test_uint16_rule(rng):
    x = _u16_spanning(rng, (11, 13))
    y = to_gray8(x)
    assert y.dtype == np.uint8 and y.shape == x.shape
    np.testing.assert_array_equal(y, ref_u8_from_u16(x))
    np.testing.assert_array_equal(to_gray8(np.arange(65536, dtype=np.uint16)[None]),
                                  ref_u8_from_u16(np.arange(65536)[None]))  # every value


def test_uint16_of_either_byte_order(rng):
    x = _u16_spanning(rng, (3, 5))
    np.testing.assert_array_equal(to_gray8(x.astype(">u2")), ref_u8_from_u16(x))
    np.testing.assert_array_equal(rgb_to_gray(np.stack([x, x, x], -1).astype(">u2")), x)


def test_bool_rule(rng):
    x = rng.random((5, 8)) < 0.5
    np.testing.assert_array_equal(to_gray8(x), np.where(x, 255, 0).astype(np.uint8))


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_float_rule(rng, dtype):
    x = rng.random((6, 10)).astype(dtype)
    x[0, :2] = (0.0, 1.0)
    np.testing.assert_array_equal(to_gray8(x), ref_u8_from_float(x))


@settings(max_examples=40, deadline=None)
@given(arrays(np.uint8, st.tuples(st.integers(1, 12), st.integers(1, 12))),
       st.sampled_from([np.float16, np.float32, np.float64]))
def test_float_scaled_uint8_gives_back_the_uint8(u8, dtype):
    np.testing.assert_array_equal(to_gray8((u8 / 255).astype(dtype)), u8)


@pytest.mark.parametrize("bad, needle", [
    (np.zeros((4, 4), np.int64), "int64"),
    (np.zeros((4, 4), np.int8), "int8"),
    (np.zeros((4, 4), np.uint32), "uint32"),
    (np.zeros((4, 4), np.complex64), "complex64"),
    (np.zeros((4, 4), object), "object"),
    (np.full((4, 4), 1.5), "outside [0, 1]"),
    (np.full((4, 4), -0.1), "outside [0, 1]"),
    (np.array([[0.5, np.nan]]), "not finite"),
    (np.array([[0.5, np.inf]]), "not finite"),
    (np.zeros((4, 4, 3), np.uint8), "rgb_to_gray"),
    (np.zeros((4, 4, 4), np.uint8), "rgb_to_gray"),
    (np.zeros((2, 4, 4), np.uint8), "2-D"),
    (np.zeros(4, np.uint8), "2-D"),
    (np.zeros((0, 4), np.uint8), "empty"),
    ([[1, 2], [3]], "2-D"),
])
def test_to_gray8_refusals_name_the_image_and_the_problem(bad, needle):
    with pytest.raises(ValueError) as e:
        to_gray8(bad, name="my_image")
    assert "my_image" in str(e.value) and needle in str(e.value)


# ----------------------------------------------------------------------------------------- rgb_to_gray
@pytest.mark.parametrize("channels", [3, 4])
def test_rgb_to_gray_uint8(rng, channels):
    x = rng.integers(0, 256, size=(5, 7, channels), dtype=np.uint8)
    x[0, 0] = 255
    y = rgb_to_gray(x)
    assert y.dtype == np.uint8
    np.testing.assert_array_equal(y, ref_u8_from_luma(x))
    assert y[0, 0] == 255


def test_rgb_to_gray_uint16(rng):
    x = _u16_spanning(rng, (4, 6, 3))
    x[1, 1] = 65535
    y = rgb_to_gray(x)
    assert y.dtype == np.uint16 and y[1, 1] == 65535
    np.testing.assert_array_equal(y, np.rint(ref_luma(x)).astype(np.uint16))


def test_rgb_to_gray_float_keeps_white_white(rng):
    x = rng.random((5, 5, 3))
    x[0, 0] = 1.0
    y = rgb_to_gray(x)
    assert y.dtype == np.float64 and y[0, 0] == 1.0
    np.testing.assert_allclose(y, ref_luma(x), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(to_gray8(y), ref_u8_from_float(ref_luma(x).clip(0, 1)))


@pytest.mark.parametrize("bad, needle", [
    (np.zeros((4, 4, 3), bool), "bool"),
    (np.zeros((4, 4, 3), np.int64), "int64"),
    (np.zeros((4, 4, 2), np.uint8), "shape"),
    (np.zeros((4, 4), np.uint8), "shape"),
])
def test_rgb_to_gray_refusals(bad, needle):
    with pytest.raises(ValueError, match=needle):
        rgb_to_gray(bad)


# --------------------------------------------------------------------------------------------- files
def _folder_of(tmp_path, arrays_by_name):
    for name, (array, mode) in arrays_by_name.items():
        _save(tmp_path / name, array, mode)
    return ImageFolder(tmp_path)


def test_gray_png_and_pgm(tmp_path, rng):
    x = rng.integers(0, 256, size=(9, 14), dtype=np.uint8)  # non-square
    folder = _folder_of(tmp_path, {"a.png": (x, None), "b.pgm": (x, None)})
    for i in range(2):
        np.testing.assert_array_equal(folder[i], x)
    np.testing.assert_array_equal(folder.shapes, [[9, 14], [9, 14]])


@pytest.mark.parametrize("mode", ["RGB", "RGBA"])
def test_colour_png(tmp_path, rng, mode):
    x = rng.integers(0, 256, size=(8, 13, len(mode)), dtype=np.uint8)
    _save(tmp_path / "c.png", x)
    np.testing.assert_array_equal(ImageFolder(tmp_path)[0], ref_u8_from_luma(x))


@pytest.mark.parametrize("name", ["d.png", "d.tif", "d.tiff", "d.pgm"])
def test_16_bit_files(tmp_path, rng, name):
    x = _u16_spanning(rng, (10, 7))
    _save(tmp_path / name, x)  # PNG and TIFF: mode I;16; PGM reads back as mode I
    assert np.array_equal(np.asarray(Image.open(tmp_path / name)).astype(np.int64), x)  # the file holds x
    np.testing.assert_array_equal(ImageFolder(tmp_path)[0], ref_u8_from_u16(x))


def test_float_tiff_takes_the_float_rule(tmp_path, rng):
    x = rng.random((6, 9)).astype(np.float32)
    _save(tmp_path / "f.tif", x)
    np.testing.assert_array_equal(ImageFolder(tmp_path)[0], ref_u8_from_float(x))


def test_jpeg_matches_pillows_decode_by_the_reference_luma(tmp_path, rng):
    x = rng.integers(0, 256, size=(16, 24, 3), dtype=np.uint8)
    _save(tmp_path / "e.JPG", x, quality=90)  # upper-case suffix
    decoded = np.asarray(Image.open(tmp_path / "e.JPG").convert("RGB"))
    np.testing.assert_array_equal(ImageFolder(tmp_path)[0], ref_u8_from_luma(decoded))


def test_palette_png(tmp_path, rng):
    x = rng.integers(0, 256, size=(12, 10, 3), dtype=np.uint8)
    Image.fromarray(x).quantize(16).save(tmp_path / "p.png")
    assert Image.open(tmp_path / "p.png").mode == "P"
    rgb = np.asarray(Image.open(tmp_path / "p.png").convert("RGB"))
    np.testing.assert_array_equal(ImageFolder(tmp_path)[0], ref_u8_from_luma(rgb))


def test_bilevel_gray_alpha_and_cmyk(tmp_path, rng):
    b = rng.random((5, 11)) < 0.5
    la = rng.integers(0, 256, size=(6, 4, 2), dtype=np.uint8)
    rgb = rng.integers(0, 256, size=(7, 5, 3), dtype=np.uint8)
    _save(tmp_path / "a.png", b)
    Image.fromarray(la, mode="LA").save(tmp_path / "b.png")
    Image.fromarray(rgb).convert("CMYK").save(tmp_path / "c.tif")
    folder = ImageFolder(tmp_path)
    np.testing.assert_array_equal(folder[0], np.where(b, 255, 0))
    np.testing.assert_array_equal(folder[1], la[..., 0])
    cmyk_rgb = np.asarray(Image.open(tmp_path / "c.tif").convert("RGB"))
    np.testing.assert_array_equal(folder[2], ref_u8_from_luma(cmyk_rgb))


def test_multipage_tiff_reads_the_first_frame(tmp_path, rng):
    frames = [rng.integers(0, 256, size=(5, 6), dtype=np.uint8) for _ in range(3)]
    Image.fromarray(frames[0]).save(tmp_path / "m.tif", save_all=True,
                                    append_images=[Image.fromarray(f) for f in frames[1:]])
    np.testing.assert_array_equal(ImageFolder(tmp_path)[0], frames[0])


def test_32_bit_integer_outside_16_bits_is_refused(tmp_path):
    x = np.array([[0, 70000]], dtype=np.int32)
    _save(tmp_path / "i.tif", x)
    with pytest.raises(ValueError, match=r"i\.tif.*0\.\.65535"):
        ImageFolder(tmp_path)[0]


def test_float_file_outside_0_1_is_refused_naming_it(tmp_path):
    _save(tmp_path / "f.tif", np.full((3, 3), 2.0, np.float32))
    with pytest.raises(ValueError, match=r"f\.tif.*outside \[0, 1\]"):
        ImageFolder(tmp_path)[0]


def test_unreadable_file_is_refused_naming_it(tmp_path, rng):
    _save(tmp_path / "a.png", rng.integers(0, 256, size=(4, 4), dtype=np.uint8))
    (tmp_path / "b.png").write_bytes(b"not an image at all")
    folder = ImageFolder(tmp_path)
    with pytest.raises(ValueError, match=r"b\.png.*not a readable image"):
        folder[1]
    with pytest.raises(ValueError, match=r"b\.png"):
        _ = folder.shapes


def test_decompression_bomb_is_a_value_error_naming_the_file(tmp_path, monkeypatch):
    _save(tmp_path / "bomb.png", np.zeros((40, 40), np.uint8))
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 100)  # 1600 > 2 x 100 pixels: Pillow refuses
    folder = ImageFolder(tmp_path)
    for read in (lambda: folder[0], lambda: folder.shapes):
        with pytest.raises(ValueError, match=r"bomb\.png.*MAX_IMAGE_PIXELS"):
            read()


def test_a_12_megapixel_photo_reads(tmp_path):
    x = np.tile(np.arange(256, dtype=np.uint8), (3000, 16))  # 3000 x 4096
    Image.fromarray(np.stack([x, x, x], -1)).save(tmp_path / "big.jpg", quality=50)
    folder = ImageFolder(tmp_path)
    assert folder[0].shape == (3000, 4096) and folder[0].dtype == np.uint8


def test_conversions_are_logged_once_per_kind(tmp_path, rng, caplog):
    for i in range(3):
        _save(tmp_path / f"rgb{i}.png", rng.integers(0, 256, size=(4, 4, 3), dtype=np.uint8))
    _save(tmp_path / "u16.png", _u16_spanning(rng, (4, 4)))
    _save(tmp_path / "u16.pgm", _u16_spanning(rng, (4, 4)))  # mode I: the same kind
    _save(tmp_path / "z.png", rng.integers(0, 256, size=(4, 4), dtype=np.uint8))
    folder = ImageFolder(tmp_path)
    with caplog.at_level(logging.INFO, logger="sensorimotor_jax.images"):
        for _ in range(2):
            list(folder)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2, lines
    assert "3 of 6" in lines[0] and "RGB" in lines[0] and "luma" in lines[0] and "rgb0.png" in lines[0]
    assert "2 of 6" in lines[1] and "16-bit" in lines[1] and "u16.pgm" in lines[1]


# --------------------------------------------------------------------------------------- ImageFolder
def test_folder_order_filtering_and_indexing(tmp_path, rng):
    xs = {n: rng.integers(0, 256, size=(3 + i, 5), dtype=np.uint8) for i, n in enumerate(["c.png", "a.PNG", "b.pgm"])}
    for n, x in xs.items():
        _save(tmp_path / n, x)
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "._a.PNG").write_bytes(b"\x00\x05\x16\x07")  # macOS AppleDouble: hidden, not an image
    (tmp_path / "x.npy").write_bytes(b"")
    (tmp_path / "sub.png").mkdir()  # a folder named like an image
    _save(tmp_path / "sub.png" / "inner.png", xs["a.PNG"])
    folder = load_images(tmp_path)
    assert isinstance(folder, ImageFolder) and folder.path == tmp_path
    assert [f.name for f in folder.files] == ["a.PNG", "b.pgm", "c.png"]
    assert len(folder) == 3 and [folder.name(i) for i in range(3)] == ["a.PNG", "b.pgm", "c.png"]
    for i, n in enumerate(["a.PNG", "b.pgm", "c.png"]):
        np.testing.assert_array_equal(folder[i], xs[n])
    np.testing.assert_array_equal(folder[-1], xs["c.png"])
    assert folder.name(-3) == "a.PNG"
    with pytest.raises(IndexError):
        folder[3]
    with pytest.raises(IndexError):
        folder[-4]
    with pytest.raises(IndexError):
        folder.name(3)
    assert folder.shapes.dtype == np.int64
    np.testing.assert_array_equal(folder.shapes, [[4, 5], [5, 5], [3, 5]])
    assert str(tmp_path) in repr(folder) and "3 images" in repr(folder)


def test_select(tmp_path, rng):
    xs = [rng.integers(0, 256, size=(4, 4 + i), dtype=np.uint8) for i in range(4)]
    for i, x in enumerate(xs):
        _save(tmp_path / f"{i}.png", x)
    folder = ImageFolder(tmp_path)
    sub = folder.select([3, 0, 2])
    assert isinstance(sub, ImageFolder) and len(sub) == 3
    for j, i in enumerate([3, 0, 2]):
        np.testing.assert_array_equal(sub[j], xs[i])
    np.testing.assert_array_equal(sub.shapes, folder.shapes[[3, 0, 2]])
    np.testing.assert_array_equal(folder.select(np.array([1]))[0], xs[1])
    with pytest.raises(IndexError):
        folder.select([0, 4])


def test_shapes_do_not_decode_pixels(tmp_path, rng, monkeypatch):
    for i in range(3):
        _save(tmp_path / f"{i}.png", rng.integers(0, 256, size=(6 + i, 9), dtype=np.uint8))
    loads = []
    real_load = Image.Image.load
    monkeypatch.setattr(Image.Image, "load", lambda self: loads.append(1) or real_load(self))
    folder = ImageFolder(tmp_path)
    np.testing.assert_array_equal(folder.shapes, [[6, 9], [7, 9], [8, 9]])
    assert not loads
    folder[0]
    assert loads  # the counter does see a decode


def test_shapes_of_a_truncated_file_whose_header_is_intact(tmp_path, rng):
    _save(tmp_path / "t.png", rng.integers(0, 256, size=(40, 30), dtype=np.uint8))
    data = (tmp_path / "t.png").read_bytes()
    (tmp_path / "t.png").write_bytes(data[: len(data) // 2])
    folder = ImageFolder(tmp_path)
    np.testing.assert_array_equal(folder.shapes, [[40, 30]])
    with pytest.raises(ValueError, match=r"t\.png"):
        folder[0]


def test_digest(tmp_path, rng):
    src = tmp_path / "src"
    src.mkdir()
    x = rng.integers(0, 256, size=(8, 8), dtype=np.uint8)
    _save(src / "a.png", x)
    _save(src / "b.png", rng.integers(0, 256, size=(8, 8), dtype=np.uint8))
    d0 = ImageFolder(src).digest()
    assert len(d0) == 64 and int(d0, 16) >= 0
    assert ImageFolder(src).digest() == d0  # deterministic

    copy = shutil.copytree(src, tmp_path / "elsewhere")
    assert ImageFolder(copy).digest() == d0

    y = x.copy()
    y[3, 4] ^= 1  # one pixel of one file
    _save(copy / "a.png", y)
    assert ImageFolder(copy).digest() != d0

    shutil.rmtree(copy)
    copy = shutil.copytree(src, tmp_path / "renamed")
    (copy / "b.png").rename(copy / "c.png")
    assert ImageFolder(copy).digest() != d0

    data = bytearray((src / "b.png").read_bytes())
    data[-1] ^= 1  # one byte, pixels untouched (the IEND chunk's CRC)
    (src / "b.png").write_bytes(bytes(data))
    assert ImageFolder(src).digest() != d0


def test_digest_streams_files_larger_than_a_block(tmp_path, monkeypatch):
    big = np.random.default_rng(0).integers(0, 256, size=(1200, 1200), dtype=np.uint8)  # ~1.4 MB PNG
    _save(tmp_path / "a.png", big)
    d0 = ImageFolder(tmp_path).digest()
    monkeypatch.setattr(images, "_BLOCK", 4096)  # the block size does not change the key
    assert ImageFolder(tmp_path).digest() == d0
    data = bytearray((tmp_path / "a.png").read_bytes())
    assert len(data) > 1 << 20
    data[(1 << 20) + 10] ^= 0xFF  # a byte past the first block
    (tmp_path / "a.png").write_bytes(bytes(data))
    assert ImageFolder(tmp_path).digest() != d0


def test_folder_refusals(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        ImageFolder(tmp_path / "missing")
    (tmp_path / "f.png").write_bytes(b"")
    with pytest.raises(ValueError, match="not a folder"):
        ImageFolder(tmp_path / "f.png")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.txt").write_text("no images")
    with pytest.raises(ValueError) as e:
        load_images(empty)
    assert "no image file" in str(e.value) and all(s in str(e.value) for s in IMAGE_SUFFIXES)


def test_folder_pickles(tmp_path, rng):
    import pickle

    x = rng.integers(0, 256, size=(4, 4), dtype=np.uint8)
    _save(tmp_path / "a.png", x)
    folder = pickle.loads(pickle.dumps(ImageFolder(tmp_path)))
    np.testing.assert_array_equal(folder[0], x)


# ------------------------------------------------------------------------------------------ scikit-image
def test_skimage_images_all_gray8():
    pytest.importorskip("skimage")
    out = skimage_images(NATURAL_IMAGES + TEXTURE_IMAGES)
    assert len(out) == len(NATURAL_IMAGES) + len(TEXTURE_IMAGES)
    for name, x in zip(NATURAL_IMAGES + TEXTURE_IMAGES, out):
        assert x.ndim == 2 and x.dtype == np.uint8 and x.size > 0, name


def test_skimage_images_match_the_reference():
    data = pytest.importorskip("skimage.data")
    astronaut, camera = skimage_images(["astronaut", "camera"])
    np.testing.assert_array_equal(astronaut, ref_u8_from_luma(data.astronaut()))
    np.testing.assert_array_equal(camera, data.camera())


def test_skimage_unknown_name_is_refused():
    with pytest.raises(ValueError) as e:
        skimage_images(["camera", "lena"])
    assert "lena" in str(e.value) and all(n in str(e.value) for n in NATURAL_IMAGES + TEXTURE_IMAGES)


def test_skimage_missing_is_an_import_error_saying_what_to_install(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "skimage", None)
    monkeypatch.setitem(sys.modules, "skimage.data", None)
    with pytest.raises(ImportError, match=r'pip install -e "\.\[images\]"'):
        skimage_images(["camera"])
