"""A progress bar (tqdm) that can be switched off, and :func:`advance`, which keeps a bar
within its total."""

from __future__ import annotations

import sys


class NoBar:
    """The do-nothing stand-in for a tqdm bar (``write`` prints, as tqdm's does)."""

    def update(self, n=1):
        pass

    def write(self, s, file=None):
        print(s, file=file or sys.stdout)

    def set_postfix_str(self, s):
        pass

    def close(self):
        pass


def advance(bar, n: int = 1) -> None:
    """``bar.update(n)``, first growing the bar's total to where the update takes it when
    that is past it: a training run's last episode ends past ``total_steps``, and a bar
    ends at its total (tqdm shows "301it" and no total past it)."""
    total = getattr(bar, "total", None)        # NoBar has none
    if total is not None and bar.n + n > total:
        bar.total = bar.n + n
    bar.update(n)


def progress_bar(total: int, enabled: bool = True, **kwargs):
    """``tqdm(total=total, **kwargs)`` if ``enabled``, else a :class:`NoBar`."""
    if not enabled:
        return NoBar()
    from tqdm.auto import tqdm

    return tqdm(total=total, dynamic_ncols=True, **kwargs)
