"""Building instances of frozen dataclasses cheaply, for objects made on every control tick.

A frozen dataclass's generated ``__init__`` sets each field with ``object.__setattr__``: about
0.3 us per field, 5 us for the sixteen fields of a runner snapshot, on a 300 Hz loop whose own
work is a few tens of microseconds. :func:`frozen_instance` fills the instance dictionary in one
call instead. The result is an ordinary instance (``repr``, ``==``, ``dataclasses.replace`` and
pickling work as usual, and it stays frozen); only for classes without ``__post_init__``.

:class:`lazy_attribute` is the cached property of such objects: ``functools.cached_property``
without its lock (Python 3.11's takes an ``RLock`` on every first read: 0.66 us against
0.24 us, measured, on values a control tick converts only when read).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Generic, TypeVar, overload

__all__ = ["frozen_instance", "lazy_attribute"]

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


class lazy_attribute(Generic[T]):  # noqa: N801 - used as a decorator, like cached_property
    """A property computed on first read and then kept in the instance dictionary (so later
    reads are plain attribute reads), for frozen dataclasses too.

    Unlike ``functools.cached_property`` in Python 3.11 there is no lock: two threads reading
    an attribute for the first time at once may each compute it, so the function must return
    equal values every time (a conversion of immutable readings).
    """

    def __init__(self, func: Callable[[Any], T]) -> None:
        self.func = func
        self.name = func.__name__
        self.__doc__ = func.__doc__

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    @overload
    def __get__(self, instance: None, owner: type | None = None) -> lazy_attribute[T]: ...

    @overload
    def __get__(self, instance: object, owner: type | None = None) -> T: ...

    def __get__(self, instance: object | None, owner: type | None = None) -> Any:
        if instance is None:
            return self
        value = instance.__dict__[self.name] = self.func(instance)
        return value
