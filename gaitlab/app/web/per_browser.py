"""A registry of each browser's own widgets (viser's per-client GUI), safe across threads.

viser removes a browser's widgets when it leaves, possibly before the app's disconnect hook
runs: :meth:`BrowserForms.each` forgets a browser whose widgets are gone instead of failing.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Generic, TypeVar

__all__ = ["BrowserForms"]

F = TypeVar("F")


class BrowserForms(Generic[F]):
    """Client id -> that browser's widgets (a form object)."""

    def __init__(self) -> None:
        self._forms: dict[int, F] = {}
        self._lock = threading.Lock()

    def add(self, client_id: int, form: F) -> F:
        with self._lock:
            self._forms[client_id] = form
        return form

    def remove(self, client_id: int) -> None:
        with self._lock:
            self._forms.pop(client_id, None)

    def copy(self) -> dict[int, F]:
        """Each connected browser's form, by client id (a copy)."""
        with self._lock:
            return dict(self._forms)

    def each(self, action: Callable[[F], None]) -> None:
        """Apply ``action`` to every browser's form; a browser that has left (viser removed
        its widgets: "Cannot assign to ... on a removed ...") is forgotten."""
        for client_id, form in self.copy().items():
            try:
                action(form)
            except RuntimeError:
                self.remove(client_id)
