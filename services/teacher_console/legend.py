"""What the picture of a state draws: a legend for each environment's text drawing.

The console is not told which environment a robot runs, so the legend is chosen by the drawing
itself (`legend_for`): each environment's text render has its own symbols. The help screen lists
every legend (`LEGENDS`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from rich.text import Text

ANSI = re.compile(r"\x1b\[[0-9;]*m")


@dataclass(frozen=True)
class Legend:
    """The symbols of one environment's drawing, most useful first."""

    name: str
    """The environments it is for."""
    symbols: tuple[tuple[str, str], ...]
    """(symbol as drawn, what it is)."""

    def line(self, width: int | None = None) -> Text:
        """The legend on one line of at most `width` cells: the symbols two cells apart, else
        one, else the first symbols only (the help screen has them all)."""
        symbols = list(self.symbols)
        while True:
            for sep in ("  ", " "):
                text = Text()
                for i, (symbol, meaning) in enumerate(symbols):
                    if i:
                        text.append(sep)
                    text.append(symbol, style="bold")
                    text.append(f" {meaning}")
                if width is None or text.cell_len <= width or len(symbols) == 1:
                    return text
            symbols.pop()


GRID = Legend(
    "amps/CautiousGrid-v0",
    (
        ("@", "robot"),
        ("H", "pit"),
        ("G", "goal"),
        ("S", "start"),
        ("#", "wall"),
        (".", "floor"),
        ("(up)", "last move"),
    ),
)
CLIFF = Legend(
    "CliffWalking",
    (("x", "robot"), ("C", "cliff"), ("T", "goal"), ("o", "floor")),
)
FROZEN_LAKE = Legend(
    "FrozenLake",
    (
        ("red cell", "robot"),
        ("H", "hole"),
        ("G", "goal"),
        ("S", "start"),
        ("F", "ice"),
        ("(Down)", "last move"),
    ),
)
TAXI = Legend(
    "Taxi",
    (
        ("yellow cell", "taxi (green: with passenger)"),
        ("blue letter", "passenger"),
        ("magenta", "destination"),
        ("R G Y B", "stops"),
        ("|", "wall"),
    ),
)
BLOCKS = Legend(
    "amps/Blocks-v0, amps/BlocksSymbolic-v0",
    (
        ("[R] [G] [B]", "red, green, blue block"),
        ("0 1 2", "slots"),
        ("P", "pad"),
        ("|", "table's edge"),
        ("hand:", "block held"),
    ),
)
BLOCKS_IMAGE = Legend(
    "amps/Blocks-v0 (image)",
    (("grey", "gripper"), ("yellow", "pad"), ("goal:", "red on green on blue on the pad")),
)
LEGENDS: tuple[Legend, ...] = (GRID, CLIFF, FROZEN_LAKE, TAXI, BLOCKS, BLOCKS_IMAGE)


def plain(drawing: str) -> str:
    """A drawing without its terminal colour codes."""
    return ANSI.sub("", drawing)


def legend_for(drawing: str, image: bool = False) -> Legend | None:
    """The legend of an environment's text drawing (`image`: a picture was drawn instead of the
    text); None for a drawing this console does not know."""
    text = plain(drawing)
    lines = [line for line in text.splitlines() if line.strip()]
    if not lines:
        return None
    if "hand:" in text or "FELL OFF THE TABLE" in text:
        return BLOCKS_IMAGE if image else BLOCKS
    if lines[0].startswith("+-") and all(stop in text for stop in "RGYB"):
        return TAXI
    if lines[0].lstrip().startswith("("):  # the last move, above the map
        lines = lines[1:]
    body = "".join(lines)
    if not body:
        return None
    if set(" ".join(lines).split()) <= set("oxCT") and "x" in body:
        return CLIFF
    if set(body) <= set("SFHG") and "F" in body:
        return FROZEN_LAKE
    if set(body) <= set(".#SGH@") and "@" in body:
        return GRID
    return None
