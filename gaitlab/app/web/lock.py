"""Who may drive the robot: one browser at a time holds control, the others watch."""

from __future__ import annotations

import threading
from collections.abc import Callable

__all__ = ["ControlLock"]


class ControlLock:
    """A thread-safe, one-holder lock keyed by viser client id.

    Rules: a client takes control only when nobody holds it (no silent take-over: the holder
    releases, or disconnects); a free lock is taken by the first client that changes something;
    a disconnect of the holder frees it (the app then brings the robot to a stop in place).
    Listeners are called (outside the lock) with the new holder after every change.
    """

    def __init__(self) -> None:
        self._holder: int | None = None
        self._lock = threading.Lock()
        self._listeners: list[Callable[[int | None], None]] = []

    @property
    def holder(self) -> int | None:
        """The client id holding control, or None."""
        return self._holder

    def on_change(self, listener: Callable[[int | None], None]) -> None:
        self._listeners.append(listener)

    def _set(self, holder: int | None) -> None:
        self._holder = holder

    def _notify(self) -> None:
        for listener in self._listeners:
            listener(self._holder)

    def take(self, client_id: int) -> bool:
        """Take control if it is free (or already ours). Returns whether ``client_id`` holds it."""
        with self._lock:
            changed = self._holder is None
            if changed:
                self._set(client_id)
            result = self._holder == client_id
        if changed:
            self._notify()
        return result

    def release(self, client_id: int) -> bool:
        """Give control up. Returns False if ``client_id`` did not hold it."""
        with self._lock:
            if self._holder != client_id:
                return False
            self._set(None)
        self._notify()
        return True

    def drop(self, client_id: int) -> bool:
        """A client went away; returns True if it held control (which is now free)."""
        return self.release(client_id)

    def may_control(self, client_id: int | None) -> bool:
        """True if ``client_id`` holds control."""
        return client_id is not None and self._holder == client_id
