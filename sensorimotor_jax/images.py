"""Images from files or arrays as the (H, W) uint8 gray images the model explores.

The rules, the same for arrays, files and scikit-image's bundled images:

- uint8 as is; uint16 -> round(x / 257) (0..65535 onto 0..255); bool -> 0 / 255; float in [0, 1] ->
  round(x * 255), so that ``u8 / 255`` gives back ``u8`` exactly (:func:`to_gray8`);
- colour (RGB, or RGBA with the alpha dropped) -> gray by the ITU-R BT.601 luma rule
  Y = 0.299 R + 0.587 G + 0.114 B (:func:`rgb_to_gray`).

Files are read with Pillow, one at a time when asked for (:class:`ImageFolder`, :func:`load_images`).
"""

from __future__ import annotations

import collections.abc
import hashlib
import logging
import operator
import threading
from pathlib import Path

import numpy as np

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES: tuple[str, ...] = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".pgm")
NATURAL_IMAGES: tuple[str, ...] = ("astronaut", "camera", "cell", "chelsea", "clock", "coffee", "coins",
                                   "hubble_deep_field", "moon", "rocket")
TEXTURE_IMAGES: tuple[str, ...] = ("brick", "grass", "gravel")

_LUMA = (0.299, 0.587, 0.114)  # ITU-R BT.601
_DTYPES = "uint8, uint16, bool, or float in [0, 1]"
_BLOCK = 1 << 20  # digest() reads files in 1 MiB blocks


def to_gray8(image, *, name: str = "image") -> np.ndarray:
    """(H, W) uint8 from a 2-D array.

    uint8 is returned as is (no copy); uint16 -> round(x / 257); bool -> 0 / 255; float in [0, 1] ->
    round(x * 255). Anything else (other dtypes, float outside [0, 1], NaN or inf, not 2-D, empty) is a
    ValueError that names ``name`` and says what to do.
    """
    try:
        x = np.asarray(image)
    except ValueError as e:  # a ragged nested list
        raise ValueError(f"{name} is not an array of pixels ({e}); give a 2-D (H, W) array.") from None
    if x.ndim == 3 and x.shape[-1] in (3, 4):
        raise ValueError(f"{name} has shape {x.shape}, an RGB or RGBA image; images must be 2-D (H, W) gray: "
                         "colour: convert it with images.rgb_to_gray.")
    if x.ndim != 2:
        raise ValueError(f"{name} has shape {x.shape}; images must be 2-D (H, W) gray arrays.")
    if x.size == 0:
        raise ValueError(f"{name} is empty (shape {x.shape}); images need at least one pixel.")
    if x.dtype == np.uint8:
        return x
    if x.dtype.kind == "u" and x.dtype.itemsize == 2:  # uint16, either byte order
        return ((x.astype(np.uint32) + 128) // 257).astype(np.uint8)  # round(x / 257): no ties (257 is odd)
    if x.dtype == np.bool_:
        return np.where(x, np.uint8(255), np.uint8(0))
    if x.dtype.kind == "f":
        if not np.isfinite(x).all():
            bad = tuple(int(i) for i in np.argwhere(~np.isfinite(x))[0])
            raise ValueError(f"{name}{list(bad)} = {x[bad]} is not finite; float images must hold values in "
                             "[0, 1], with no NaN or inf.")
        lo, hi = float(x.min()), float(x.max())
        if lo < 0 or hi > 1:
            raise ValueError(f"{name} is a float image with values in [{lo:.6g}, {hi:.6g}], outside [0, 1]; "
                             "scale it into [0, 1] (e.g. x / x.max() for values >= 0), or give it as uint8.")
        return np.rint(x.astype(np.float64) * 255).astype(np.uint8)
    raise ValueError(f"{name} has dtype {x.dtype}; images must be {_DTYPES}. Convert it first, e.g. "
                     "np.clip(x, 0, 255).astype(np.uint8) for integers in 0..255.")


def rgb_to_gray(image) -> np.ndarray:
    """(H, W) gray from (H, W, 3) RGB or (H, W, 4) RGBA (alpha dropped), by the BT.601 luma rule
    Y = 0.299 R + 0.587 G + 0.114 B computed in float64.

    uint8 / uint16 input gives Y rounded to the same dtype; float input gives float64 Y (which
    :func:`to_gray8` then takes by its float rule). bool colour, other dtypes and other shapes are a
    ValueError.
    """
    x = np.asarray(image)
    if x.ndim != 3 or x.shape[-1] not in (3, 4):
        raise ValueError(f"rgb_to_gray takes an (H, W, 3) RGB or (H, W, 4) RGBA image; got shape {x.shape}.")
    integer = x.dtype.kind == "u" and x.dtype.itemsize in (1, 2)
    if not integer and x.dtype.kind != "f":
        raise ValueError(f"rgb_to_gray takes uint8, uint16 or float colour; got dtype {x.dtype}.")
    rgb = x[..., :3].astype(np.float64)
    y = _LUMA[0] * rgb[..., 0] + _LUMA[1] * rgb[..., 1] + _LUMA[2] * rgb[..., 2]
    if x.dtype.kind == "f":
        # Y is a convex combination: keep it within its channels despite float rounding (white stays 1.0).
        with np.errstate(invalid="ignore"):
            return np.clip(y, rgb.min(axis=-1), rgb.max(axis=-1))
    return np.clip(np.rint(y), 0, np.iinfo(x.dtype).max).astype(np.uint8 if x.dtype.itemsize == 1 else np.uint16)


# ----------------------------------------------------------------------------------------------- files

# What a file's mode becomes, for the log: one line per kind per ImageFolder.
_KINDS = {
    "1": "bilevel (1-bit) -> 0 / 255",
    "I;16": "16-bit -> scaled to 8 bits (round(x / 257))",  # also mode I (a 16-bit PGM, 32-bit TIFF in 0..65535)
    "F": "float -> 8 bits (round(x * 255))",
    "RGB": "RGB -> gray (BT.601 luma)",
    "RGBA": "RGBA -> gray (BT.601 luma, alpha dropped)",
    "P": "palette -> RGB -> gray (BT.601 luma)",
    "LA": "gray with alpha -> gray (alpha dropped)",
    "CMYK": "CMYK -> RGB -> gray (BT.601 luma)",
    "RGBX": "RGBX -> gray (BT.601 luma)",
    "YCbCr": "YCbCr -> RGB -> gray (BT.601 luma)",
}


def _kind(mode: str) -> str | None:
    """The conversion kind of a Pillow mode: None for 8-bit gray (read as is), "?" for a mode not read."""
    if mode == "L":
        return None
    if mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
        return "I;16"
    return {"RGBa": "RGBA", "PA": "P", "La": "LA"}.get(mode, mode if mode in _KINDS else "?")


def _decode(file: Path) -> tuple[np.ndarray, str]:
    """The first frame of ``file`` as an array, and its Pillow mode; ValueError naming the file if Pillow
    cannot read it."""
    from PIL import Image

    try:
        with Image.open(file) as im:
            im.seek(0)  # a multi-frame file: the first frame
            mode = im.mode
            if mode in ("P", "PA"):
                im = im.convert("RGBA" if mode == "PA" or "transparency" in im.info else "RGB")
            elif mode in ("CMYK", "YCbCr"):
                im = im.convert("RGB")
            elif mode in ("La", "RGBa"):  # premultiplied alpha
                im = im.convert(mode.upper())
            return np.asarray(im), mode
    except Image.DecompressionBombError as e:
        raise ValueError(f"{file}: {e} (Pillow's guard against decompression bombs; raise "
                         "PIL.Image.MAX_IMAGE_PIXELS if the file is trusted).") from None
    except (OSError, SyntaxError, ValueError, EOFError) as e:  # UnidentifiedImageError is an OSError
        raise ValueError(f"{file} is not a readable image: {e}") from None


def _to_gray8_file(x: np.ndarray, mode: str, file: Path) -> np.ndarray:
    """(H, W) uint8 from a decoded frame of Pillow ``mode`` (see the module's rules)."""
    kind = _kind(mode)
    if kind == "?":
        raise ValueError(f"{file} has Pillow mode {mode!r}, which is not read; save it as 8- or 16-bit gray, "
                         "RGB or RGBA.")
    if kind == "I;16":
        if mode == "I" and (x.min() < 0 or x.max() > 65535):
            raise ValueError(f"{file} is a 32-bit integer image with values in [{x.min()}, {x.max()}], outside "
                             "0..65535; save it as 8- or 16-bit.")
        x = x.astype(np.uint16)  # native byte order (I;16B is big-endian)
    elif kind == "LA":
        x = x[..., 0]
    elif kind is not None and x.ndim == 3:  # RGB, RGBA, palette, CMYK, RGBX, YCbCr
        x = rgb_to_gray(x)
    return to_gray8(x, name=str(file))


def _header(file: Path) -> tuple[int, int, str]:
    """(H, W, mode) of ``file``'s first frame from its header, without decoding the pixels."""
    from PIL import Image

    try:
        with Image.open(file) as im:
            return im.size[1], im.size[0], im.mode
    except Image.DecompressionBombError as e:
        raise ValueError(f"{file}: {e} (Pillow's guard against decompression bombs; raise "
                         "PIL.Image.MAX_IMAGE_PIXELS if the file is trusted).") from None
    except (OSError, SyntaxError, ValueError, EOFError) as e:
        raise ValueError(f"{file} is not a readable image: {e}") from None


class ImageFolder(collections.abc.Sequence):
    """The images of a folder, each read (and converted to (H, W) uint8) only when asked for.

    Args:
      path: a folder; its image files (suffixes :data:`IMAGE_SUFFIXES`, any case) directly in it are
        taken, sorted by name. Other files, hidden files (".name", e.g. macOS's "._a.png") and subfolders
        are ignored.
      files: the file names (in ``path``) to take, in this order, instead of all (see :meth:`select`).

    Attributes:
      path: the folder. files: the image files, a tuple of Paths.
    Raises ValueError if ``path`` is not a folder or holds no image file.
    """

    in_memory = False  # read from disk as asked for (pipeline.estimate_memory counts one image at a time)

    def __init__(self, path, *, files=None):
        path = Path(path)
        if not path.exists():
            raise ValueError(f"image folder {path} does not exist.")
        if not path.is_dir():
            raise ValueError(f"image folder {path} is not a folder; give the folder that holds the images.")
        if files is None:
            files = sorted((p for p in path.iterdir()
                            if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".") and p.is_file()),
                           key=lambda p: p.name)
            if not files:
                raise ValueError(f"image folder {path} holds no image file; the files read are those ending in "
                                 f"{', '.join(IMAGE_SUFFIXES)} (any case).")
        else:
            files = [path / Path(f).name for f in files]
        self.path = path
        self.files: tuple[Path, ...] = tuple(files)
        self._headers: list[tuple[int, int, str]] | None = None
        self._logged: set[str] = set()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.files)

    def _index(self, i) -> int:
        i = operator.index(i)  # TypeError for floats, like a list
        if not -len(self) <= i < len(self):
            raise IndexError(f"image index {i} out of range for {len(self)} images")
        return i % len(self)

    def __getitem__(self, i):
        """(H, W) uint8 image ``i`` (a slice: an ImageFolder of those files)."""
        if isinstance(i, slice):
            return self.select(range(len(self))[i])
        file = self.files[self._index(i)]
        x, mode = _decode(file)
        image = _to_gray8_file(x, mode, file)
        self._log(_kind(mode), file)
        return image

    def _log(self, kind: str | None, file: Path) -> None:
        if kind is None:
            return
        with self._lock:
            if kind in self._logged:
                return
            self._logged.add(kind)
        try:
            n = sum(_kind(m) == kind for _, _, m in self._read_headers())
        except ValueError:
            n = None
        count = f"{n} of {len(self)}" if n is not None else "some of"
        logger.info("%s images in %s converted: %s (first: %s)", count, self.path, _KINDS[kind], file.name)

    def _read_headers(self) -> list[tuple[int, int, str]]:
        if self._headers is None:
            self._headers = [_header(f) for f in self.files]
        return self._headers

    @property
    def shapes(self) -> np.ndarray:
        """(N, 2) int64 array of each image's (H, W), read from the headers (pixels not decoded); cached."""
        return np.array([(h, w) for h, w, _ in self._read_headers()], dtype=np.int64).reshape(len(self), 2)

    def name(self, i) -> str:
        """The file name of image ``i`` (for messages)."""
        return self.files[self._index(i)].name

    def digest(self) -> str:
        """Hex sha256 over the (name, bytes) of every file, in order: a key of the images' content (the same
        for a copy of the folder elsewhere; changed by any byte or name). Reads every file, each time."""
        h = hashlib.sha256()
        for file in self.files:
            name = file.name.encode("utf-8", "surrogateescape")
            content = hashlib.sha256()
            with open(file, "rb") as f:
                while block := f.read(_BLOCK):
                    content.update(block)
            h.update(len(name).to_bytes(8, "little") + name + content.digest())
        return h.hexdigest()

    def select(self, indices) -> ImageFolder:
        """An ImageFolder of the images at ``indices`` (a sequence of ints), in that order."""
        idx = [self._index(i) for i in np.asarray(indices, dtype=object).reshape(-1)]
        if not idx:
            raise ValueError("select needs at least one index.")
        out = ImageFolder(self.path, files=[self.files[i] for i in idx])
        if self._headers is not None:
            out._headers = [self._headers[i] for i in idx]
        return out

    def __repr__(self) -> str:
        return f"ImageFolder({str(self.path)!r}, {len(self)} images)"

    def __getstate__(self):
        state = self.__dict__.copy()
        del state["_lock"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()


def load_images(path) -> ImageFolder:
    """The images of the folder ``path``, as the app reads them (:class:`ImageFolder`)."""
    return ImageFolder(path)


def skimage_images(names) -> list[np.ndarray]:
    """scikit-image's bundled images ``names`` (``skimage.data.<name>()``, no download) as (H, W) uint8, by the
    same rules as files. ValueError for a name not in NATURAL_IMAGES + TEXTURE_IMAGES; ImportError if
    scikit-image is not installed."""
    names = [names] if isinstance(names, str) else list(names)
    known = NATURAL_IMAGES + TEXTURE_IMAGES
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown scikit-image image(s) {unknown}; the known are {', '.join(known)}.")
    try:
        import skimage.data
    except ImportError:
        raise ImportError('env=natural needs scikit-image: pip install -e ".[images]"') from None
    out = []
    for n in names:
        x = np.asarray(getattr(skimage.data, n)())
        if x.ndim == 3:
            x = rgb_to_gray(x)
        out.append(to_gray8(x, name=f"skimage.data.{n}()"))
    return out
