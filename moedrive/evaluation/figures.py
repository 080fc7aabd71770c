"""Figures written like every other output: rendered in memory, then through moedrive's one atomic writer."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any


def save_figure(fig: Any, path: str | Path, **savefig: Any) -> Path:
    """Render the matplotlib ``fig`` to ``path`` (format from the suffix) atomically.

    A full disk keeps the previous image and raises :class:`moedrive.runs.FileWriteError`, one line naming the
    file; no partial PNG is ever left under the final name.
    """
    from moedrive.runs import atomic_write_bytes

    path = Path(path)
    buffer = io.BytesIO()
    fig.savefig(buffer, format=path.suffix.lstrip(".") or "png", **savefig)
    return atomic_write_bytes(path, buffer.getvalue(), what="figure")
