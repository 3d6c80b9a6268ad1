"""Write a folder of mixed image files to try ``env=folder`` on (needs scikit-image).

    python experiments/demo_folder.py DIR
    python -m sensorimotor_jax env=folder env.path=DIR

Six of scikit-image's bundled images that ``env=natural`` does not use, each in another
format: an 8-bit gray PNG (page), an RGB JPEG (retina), an RGBA PNG (logo), a 16-bit PNG
(the retina's red channel, cropped to 600 x 800), an 8-bit PGM (text) and a bilevel PNG
(horse). All are at least 108 px on a side, what the paper's retina and saccades need.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from PIL import Image


def write_demo_folder(path: str | Path) -> list[Path]:
    """Write the six files into ``path`` (created); the paths written, sorted."""
    from skimage import data

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    retina = data.retina()
    files = {
        "page.png": Image.fromarray(data.page()),
        "retina.jpg": Image.fromarray(retina),
        "logo.png": Image.fromarray(data.logo()),
        "retina_red_16bit.png": Image.fromarray(retina[300:900, 300:1100, 0].astype(np.uint16) * 257),
        "text.pgm": Image.fromarray(data.text()),
        "horse.png": Image.fromarray(data.horse()).convert("1"),
    }
    for name, image in files.items():
        image.save(path / name)
    return sorted(path / name for name in files)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("path", help="the folder to write (created)")
    args = p.parse_args(argv)
    try:
        written = write_demo_folder(args.path)
    except ImportError:
        print('error: the demo folder needs scikit-image: pip install -e ".[images]"', file=sys.stderr)
        return 2
    for f in written:
        print(f)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
