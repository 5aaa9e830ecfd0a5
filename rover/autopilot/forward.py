"""A facade method that is one of its services' methods: declared once, typed, never rewritten.

    class Autopilot:
        set_mode = Forward("commands", Commands.set_mode)

makes ``ap.set_mode(...)`` the bound ``ap.commands.set_mode`` (looked up on each access, so a
service replaced or patched on the instance is the one called). The service's method brings
its own signature, docstring and, through `ParamSpec`, its static types: a type checker sees
``ap.set_mode`` as ``Commands.set_mode`` without its ``self``. O(1) per access.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Concatenate, Generic, ParamSpec, TypeVar, overload

P = ParamSpec("P")
R = TypeVar("R")


class Forward(Generic[P, R]):
    """The facade's attribute `name` is `method` of the service in the facade's attribute `service`."""

    def __init__(self, service: str, method: Callable[Concatenate[Any, P], R]) -> None:
        self.service = service
        self.method = method
        self.name = method.__name__
        self.__doc__ = method.__doc__
        self.__wrapped__ = method  # inspect.signature and help() show the service's own

    def __set_name__(self, owner: type, name: str) -> None:
        self.owner_name = f"{owner.__name__}.{name}"

    @overload
    def __get__(self, obj: None, owner: type | None = None) -> Forward[P, R]: ...

    @overload
    def __get__(self, obj: object, owner: type | None = None) -> Callable[P, R]: ...

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        return getattr(getattr(obj, self.service), self.name)

    def __call__(self, facade: Any, /, *args: P.args, **kwargs: P.kwargs) -> R:
        """Called on the class (``Autopilot.set_mode(ap, mode)``), as a plain method would be."""
        return self.__get__(facade)(*args, **kwargs)

    def __repr__(self) -> str:
        return f"<{getattr(self, 'owner_name', self.name)}: {self.service}.{self.name}>"
