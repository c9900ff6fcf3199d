"""Teardown helpers shared by the classes that hold resources: the `with` protocol of anything with a
`close()`, and releasing resources held in optional attributes."""

from __future__ import annotations

from typing import TypeVar

_C = TypeVar("_C", bound="Closing")


class Closing:
    """`with obj:` for a class with `close()`: enters as the object itself, closes it on the way out."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self: _C) -> _C:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def release(owner: object, *steps: tuple[str, str]) -> None:
    """For each `(attribute, method)` in order: if `owner.attribute` is not None, call its `method` and set
    the attribute to None. An exception from a method stops there: the attributes of that step and of the
    steps after it keep their resources."""
    for attr, method in steps:
        resource = getattr(owner, attr)
        if resource is not None:
            getattr(resource, method)()
            setattr(owner, attr, None)
