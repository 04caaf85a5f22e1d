"""Progress bars that suit where they are written.

On a terminal a progress bar is tqdm's live bar. Written to a file or a pipe (``make demo >
log 2>&1``, a batch job's log), tqdm's redraws are carriage returns on one ever-growing line;
there :func:`progress_bar` writes a line when the bar starts, at most one a minute after that
and one with the final state, ASCII and at most 100 characters wide.

Examples:
    >>> import io
    >>> log = io.StringIO()  # not a terminal
    >>> for _ in progress_bar(range(1000), desc="train", file=log):
    ...     pass
    >>> lines = log.getvalue().splitlines()
    >>> len(lines), "\\r" in log.getvalue(), lines[-1].startswith("train: 100%")
    (2, False, True)
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import IO

from tqdm import tqdm

__all__ = ["progress_bar"]

#: Seconds between two lines of a bar written to a file or a pipe.
LOG_INTERVAL_S = 60.0
#: The width of those lines.
LOG_COLUMNS = 100


def progress_bar(
    iterable: Iterable | None = None,
    *,
    desc: str,
    enabled: bool = True,
    file: IO[str] | None = None,
    **kwargs,
) -> tqdm:
    """A ``tqdm`` over ``iterable`` (or of ``total=``) that writes to ``file`` (standard
    error by default) as suits it: tqdm's own bar on a terminal; on anything else a line a
    minute (``LOG_INTERVAL_S``) plus the first and the last, each kept (``leave``), so the
    log ends with where the bar got to. ``enabled=False``: no output at all.

    Keyword arguments go to ``tqdm`` (``total``, ``leave``, ...). Postfixes set with
    ``set_postfix(..., refresh=False)`` show at the next line instead of forcing one.
    """
    file = sys.stderr if file is None else file
    if not enabled:
        return tqdm(iterable, desc=desc, disable=True, **kwargs)
    if file.isatty():
        return tqdm(iterable, desc=desc, file=file, **kwargs)
    # maxinterval: tqdm's monitor thread redraws a bar that has not drawn for that long
    kwargs.update(
        mininterval=LOG_INTERVAL_S, maxinterval=LOG_INTERVAL_S, ascii=True, ncols=LOG_COLUMNS,
        leave=True,
    )  # fmt: skip
    return tqdm(iterable, desc=desc, file=_Lines(file), **kwargs)


class _Lines:
    """A text stream that writes each of tqdm's redraws as a line of its own: tqdm draws
    ``"\\r" + status`` and clears with blanks, which a file keeps as one growing line."""

    def __init__(self, stream: IO[str]):
        self._stream = stream

    def write(self, text: str) -> int:
        line = text.replace("\r", "").rstrip()
        if line:
            self._stream.write(line + "\n")
        return len(text)

    def flush(self) -> None:
        self._stream.flush()

    def __getattr__(self, name: str):  # encoding, isatty, ...: the stream's own
        return getattr(self._stream, name)
