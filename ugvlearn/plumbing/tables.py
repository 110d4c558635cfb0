"""Markdown pipe tables, padded for a terminal when asked (``evaluate``'s and ``sweep``'s)."""

from __future__ import annotations


def pipe_table(header: list, rows: list, aligned: bool = False) -> list[str]:
    """A Markdown pipe table as lines: ``| a | b |``, ``|---|---|``, then the rows.
    ``aligned``: every column padded to its widest cell (columns of numbers to the right, the
    others to the left), for a terminal; still Markdown."""
    columns = list(zip(header, *rows))
    widths = [max(len(c) for c in col) if aligned else 0 for col in columns]
    numbers = [all(c[:1] in "0123456789+-" for c in col[1:]) for col in columns]

    def line(cells) -> str:
        return "| " + " | ".join(c.rjust(w) if num else c.ljust(w)
                                 for c, w, num in zip(cells, widths, numbers)) + " |"

    return [line(header), "|" + "|".join("-" * max(3, w + 2 * aligned) for w in widths) + "|",
            *map(line, rows)]
