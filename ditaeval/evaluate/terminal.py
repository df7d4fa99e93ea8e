"""Plain-text tables that fit the terminal's width, never splitting a number.

``text_table`` lays out one table of single-line cells: the first column (labels) on the
left, the others right-aligned; columns that do not fit beside each other go to another
block that repeats the labels (as pandas wraps a wide frame). Only a label is ever
shortened (with "…", and only when even one column does not fit beside it); a number
is never cut. ``markdown_table`` writes the same headers and cells as markdown (files may be
wide). Prose is folded with ``formatting.fold``, to ``formatting.terminal_width()``.
"""

from __future__ import annotations

GAP = "  "
MIN_LABEL = 8


def _shortened(label: str, width: int) -> str:
    return label if len(label) <= width else label[:width - 1] + "…"


def _column_blocks(widths: list[int], room: int) -> list[list[int]]:
    """The indices of the columns after the first, packed greedily into blocks of at most
    ``room`` characters (each column costs its width + the gap); a column wider than the
    room gets a block of its own."""
    blocks: list[list[int]] = [[]]
    used = 0
    for index, width in enumerate(widths[1:], start=1):
        if blocks[-1] and used + len(GAP) + width > room:
            blocks.append([])
            used = 0
        blocks[-1].append(index)
        used += len(GAP) + width
    return blocks


def text_table(headers: list[str], rows: list[list[str]], width: int) -> str:
    """``rows`` (cells as strings, one line each) under ``headers`` in lines of at most
    ``width`` characters whenever a label of ``MIN_LABEL`` characters and the widest other
    column fit in it."""
    widths = [max(len(cell) for cell in column) for column in zip(headers, *rows, strict=True)]
    widest_other = max(widths[1:], default=0)
    label_width = max(min(widths[0], width - len(GAP) - widest_other), MIN_LABEL)
    blocks = _column_blocks(widths, width - label_width)
    text_blocks = []
    for block in blocks:
        lines = []
        for cells in [headers, None, *rows]:
            if cells is None:
                lines.append(GAP.join(["-" * label_width, *("-" * widths[i] for i in block)]))
                continue
            label = _shortened(cells[0], label_width).ljust(label_width)
            lines.append(GAP.join([label, *(cells[i].rjust(widths[i]) for i in block)]).rstrip())
        text_blocks.append("\n".join(lines))
    return "\n\n".join(text_blocks)


def markdown_table(headers: list[str], rows: list[list[str]]) -> str:
    """The same table as markdown: the first column left-aligned, the others right-aligned."""
    lines = ["| " + " | ".join(headers) + " |", "|---|" + "---:|" * (len(headers) - 1)]
    lines += ["| " + " | ".join(cells) + " |" for cells in rows]
    return "\n".join(lines) + "\n"
