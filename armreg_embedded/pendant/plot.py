"""A joint's recent past as a braille plot: position against reference, in a few text rows."""

from __future__ import annotations

from collections.abc import Sequence

from rich.text import Text

#: Each braille cell is 2 dots wide and 4 high; the bit of each dot (Unicode's numbering).
_DOT_BITS = ((0x01, 0x08), (0x02, 0x10), (0x04, 0x20), (0x40, 0x80))

#: The smallest span of the vertical axis, deg: a joint at rest is a flat line, not noise.
MIN_SPAN_DEG = 0.5


def braille_plot(t: Sequence[float], series: Sequence[tuple[Sequence[float], str]],
                 width: int, height: int, window: float) -> Text:
    """Draw series over the last ``window`` s as ``height`` rows of ``width`` braille cells.

    Parameters
    ----------
    t : sequence of float
        Sample times, s, ascending, shared by every series.
    series : sequence of (values, style)
        Each series' values (deg) and its rich style; later series are drawn over earlier.
    width, height : int
        Size in character cells.
    window : float
        Time span shown, s, ending at the last sample.

    Returns
    -------
    Text
        The plot, rows joined by newlines.
    """
    dots_x, dots_y = 2 * width, 4 * height
    cells: list[list[int]] = [[0] * width for _ in range(height)]
    styles: list[list[str]] = [[""] * width for _ in range(height)]
    if t and width > 0 and height > 0:
        values = [v for ys, _ in series for v in ys]
        low, high = min(values), max(values)
        middle, span = 0.5 * (low + high), max(high - low, MIN_SPAN_DEG)
        low = middle - 0.5 * span
        start = t[-1] - window
        for ys, style in series:
            for time, value in zip(t, ys, strict=True):
                x = int((time - start) / window * (dots_x - 1))
                if x < 0:
                    continue
                y = dots_y - 1 - round((value - low) / span * (dots_y - 1))
                row, col = y // 4, x // 2
                cells[row][col] |= _DOT_BITS[y % 4][x % 2]
                styles[row][col] = style
    text = Text()
    for row in range(height):
        for col in range(width):
            text.append(chr(0x2800 + cells[row][col]), styles[row][col] or None)
        if row < height - 1:
            text.append("\n")
    return text
