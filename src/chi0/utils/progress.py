"""One progress-bar style for every long job (tqdm), silenced when asked or not a TTY in CI."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable
from typing import Any, TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")


def progress_disabled() -> bool:
    return os.environ.get("CHI0_NO_PROGRESS", "") not in ("", "0")


def progress(iterable: Iterable[T] | None = None, *, desc: str = "", total: int | None = None,
             unit: str = "it", leave: bool = True, **kwargs: Any) -> tqdm:
    """A tqdm bar on stderr; `CHI0_NO_PROGRESS=1` turns every bar off."""
    return tqdm(iterable, desc=desc, total=total, unit=unit, leave=leave, file=sys.stderr,
                disable=progress_disabled(), dynamic_ncols=True, **kwargs)
