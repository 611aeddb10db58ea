"""A PNG drawn in the terminal with half blocks: each character cell shows two pixels, the upper
as the foreground of "▀" and the lower as its background."""

from __future__ import annotations

import base64
import io

from rich.color import Color
from rich.style import Style
from rich.text import Text


def png_to_text(png_base64: str, width: int, height: int) -> Text | None:
    """The image fitted into `width` x `height` cells (aspect kept), or None if it cannot be
    read (no Pillow, or not a PNG)."""
    try:
        from PIL import Image
    except ImportError:
        return None
    try:
        image = Image.open(io.BytesIO(base64.b64decode(png_base64))).convert("RGB")
    except Exception:
        return None
    width, height = max(1, width), max(1, height)
    scale = min(width / image.width, 2 * height / image.height)
    size = (max(1, int(image.width * scale)), max(2, int(image.height * scale) // 2 * 2))
    data = image.resize(size).tobytes()
    row = 3 * size[0]
    text = Text(no_wrap=True, overflow="crop")
    for y in range(0, size[1], 2):
        for x in range(size[0]):
            top = data[y * row + 3 * x : y * row + 3 * x + 3]
            bottom = data[(y + 1) * row + 3 * x : (y + 1) * row + 3 * x + 3]
            text.append("▀", Style(color=Color.from_rgb(*top), bgcolor=Color.from_rgb(*bottom)))
        if y + 2 < size[1]:
            text.append("\n")
    return text
