"""Building instances of frozen dataclasses cheaply, for objects made on every control tick.

A frozen dataclass's generated ``__init__`` sets each field with ``object.__setattr__``: about
0.3 us per field, 5 us for the sixteen fields of a runner snapshot, on a 300 Hz loop whose own
work is a few tens of microseconds. :func:`frozen_instance` fills the instance dictionary in one
call instead. The result is an ordinary instance (``repr``, ``==``, ``dataclasses.replace`` and
pickling work as usual, and it stays frozen); only for classes without ``__post_init__``.
"""

from __future__ import annotations

from typing import Any, TypeVar

__all__ = ["frozen_instance"]

T = TypeVar("T")


def frozen_instance(cls: type[T], values: dict[str, Any]) -> T:
    """An instance of the frozen dataclass ``cls`` whose attributes are ``values``, built
    without its ``__init__``.

    ``values`` must name every field of ``cls`` (a field left out is an ``AttributeError`` when
    read, or the job of a lazy property of ``cls``); nothing is validated or copied: the caller
    passes what the generated ``__init__`` would have stored.
    """
    instance = object.__new__(cls)
    instance.__dict__.update(values)
    return instance
