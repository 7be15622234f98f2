"""Copies the demo's pictures, made smaller, to docs/images/ for the README.

    .venv/bin/python docs/make_pictures.py [outputs/inspect]

Run after `make demo` (which writes outputs/inspect/ with the trained run's predictions).
"""

from __future__ import annotations

import sys
from pathlib import Path

from PIL import Image

PICTURES = {"predictions.png": "demo_predictions.png", "instantaneous.png": "demo_instantaneous.png",
            "temporal.png": "demo_temporal.png"}
WIDTH = 560  # pixels


def main() -> None:
    source = Path(sys.argv[1] if len(sys.argv) > 1 else "outputs/inspect")
    target = Path(__file__).resolve().parent / "images"
    target.mkdir(exist_ok=True)
    for name, out in PICTURES.items():
        path = source / name
        if not path.exists():
            sys.exit(f"{path} is missing: run `make demo` first")
        image = Image.open(path).convert("RGB")
        image = image.resize((WIDTH, round(image.height * WIDTH / image.width)), Image.LANCZOS)
        image.quantize(colors=128).save(target / out, optimize=True)
        print(f"wrote {target / out} ({(target / out).stat().st_size // 1024} KB)")


if __name__ == "__main__":
    main()
