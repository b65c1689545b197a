"""The README's two figures, copied from a ``grmc demo`` run directory and shrunk to at most 200 KB each.

Usage::

    python benchmarks/readme_figures.py runs/demo                 # writes docs/figures/readme-*.png
    python benchmarks/readme_figures.py runs/demo --out-dir DIR --max-kb 200

``grmc demo --out RUN`` writes its report figures to ``RUN/report/``. This
script takes two of them:

* ``RUN/report/label_efficiency_d1.png`` -> ``docs/figures/readme-label-efficiency.png``
* ``RUN/report/fig4_predictions.png``    -> ``docs/figures/readme-predictions.png``

Each is flattened onto white, stored as an optimized 256-colour palette PNG
(no dithering, so the flat colours of a plot stay flat) and, while it is still
larger than ``--max-kb``, scaled down in steps of 0.8. Nothing is drawn by hand:
the pixels are the report's. RUN may also be the report folder itself. Prints
one line per file written.
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parents[1]

#: report file name -> README figure name
FIGURES = {
    "label_efficiency_d1.png": "readme-label-efficiency.png",
    "fig4_predictions.png": "readme-predictions.png",
}


def find_figure(run: Path, name: str) -> Path:
    """``RUN/report/NAME`` (or ``RUN/NAME`` when RUN is the report folder); a one-line error otherwise."""
    for candidate in (run / "report" / name, run / name):
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(f"{run}: no {name} in {run / 'report'} (is this a finished `grmc demo --out RUN`?)")


def _encode(image: Image.Image) -> bytes:
    palette = image.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    buffer = io.BytesIO()
    palette.save(buffer, format="PNG", optimize=True)
    return buffer.getvalue()


def shrink_png(src: Path, max_bytes: int) -> tuple[bytes, tuple[int, int]]:
    """``src`` as palette PNG bytes of at most ``max_bytes``, and the size it ended at."""
    with Image.open(src) as opened:
        rgba = opened.convert("RGBA")
    image = Image.new("RGB", rgba.size, "white")
    image.paste(rgba, mask=rgba.getchannel("A"))
    data = _encode(image)
    while len(data) > max_bytes:
        width, height = image.size
        if min(width, height) < 64:
            raise ValueError(f"{src}: cannot get below {max_bytes} bytes without shrinking it under 64 px")
        image = image.resize((max(1, round(width * 0.8)), max(1, round(height * 0.8))), Image.Resampling.LANCZOS)
        data = _encode(image)
    return data, image.size


def write_readme_figures(run: Path, out_dir: Path, max_kb: float = 200) -> list[str]:
    """Write both README figures from ``run``; return one line per file written."""
    sources = {name: find_figure(run, name) for name in FIGURES}  # both found before anything is written
    out_dir.mkdir(parents=True, exist_ok=True)
    lines = []
    for name, target in FIGURES.items():
        data, (width, height) = shrink_png(sources[name], int(max_kb * 1024))
        out = out_dir / target
        tmp = out.with_suffix(".png.tmp")
        tmp.write_bytes(data)
        tmp.replace(out)
        lines.append(f"{out}: {width}x{height}, {len(data) / 1024:.0f} KB (from {sources[name]})")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Copy the README's figures from a grmc demo run, each <= --max-kb.")
    parser.add_argument("run", type=Path, help="a `grmc demo --out RUN` directory (or its report/ folder)")
    parser.add_argument("--out-dir", type=Path, default=ROOT / "docs" / "figures",
                        help="where the README's figures go (default: docs/figures)")
    parser.add_argument("--max-kb", type=float, default=200, help="largest file size in KB (default: 200)")
    args = parser.parse_args(argv)
    try:
        lines = write_readme_figures(args.run, args.out_dir, args.max_kb)
    except (FileNotFoundError, ValueError) as err:
        print(f"readme_figures: {err}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
