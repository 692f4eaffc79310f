"""UI callbacks that never take the app down."""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from typing import Any

__all__ = ["guarded"]

log = logging.getLogger("gaitlab.app.web.app")


def guarded(fn: Callable[..., None]) -> Callable[..., None]:
    """Wrap a UI callback (a method of the app): an exception is logged and shown through the
    app's ``_show_error``, never propagated into viser's thread pool."""

    @functools.wraps(fn)
    def wrapper(self: Any, *args: Any, **kwargs: Any) -> None:
        try:
            fn(self, *args, **kwargs)
        except Exception as exc:  # a callback must never take anything down
            log.exception("UI callback %s failed", fn.__name__)
            self._show_error(f"{type(exc).__name__}: {exc}")

    return wrapper
