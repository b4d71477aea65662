"""Save a matplotlib figure atomically as PNG (headless: the Agg backend, never a display)."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

from chi0.utils.atomic import atomic_write_bytes


def pyplot() -> Any:
    """`matplotlib.pyplot` on the Agg backend, so plotting works on machines without a display."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save_png(fig: Any, path: str | os.PathLike[str], *, dpi: int = 110) -> Path:
    """Render `fig` to PNG, write it atomically to `path`, and close the figure."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    pyplot().close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)
