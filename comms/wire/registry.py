"""One table from a frame's type code to its message class, encoder and decoder.

Each message family (`comms.wire.states`, `orders`, `validity`, `auction`) declares its rows
as a `CODECS` tuple of `BodyCodec`; `comms.codec` builds the one `Registry` from them and
dispatches `encode`/`decode` through it. Building refuses a code or a class given twice, so
two families cannot claim one code. Look-ups are O(1).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from comms.wire.fields import Rejection


@dataclass(frozen=True)
class BodyCodec:
    """How the body of message type `code` (class `cls`) is written and read."""

    code: int
    cls: type
    encode: Callable[[Any], bytes]                 # raises CodecError for a value out of range
    decode: Callable[[bytes], Any | Rejection]     # never raises: a message or a Rejection


class Registry:
    """The body codecs of every message type, by code and by class."""

    def __init__(self, *families: Iterable[BodyCodec]) -> None:
        self._by_code: dict[int, BodyCodec] = {}
        self._by_class: dict[type, BodyCodec] = {}
        for row in (row for family in families for row in family):
            if not 0 < row.code < 256:
                raise ValueError(f"type code {row.code} of {row.cls.__name__} does not fit the header's byte")
            if row.code in self._by_code:
                raise ValueError(f"type code {row.code} given to both {self._by_code[row.code].cls.__name__} "
                                 f"and {row.cls.__name__}")
            if row.cls in self._by_class:
                raise ValueError(f"{row.cls.__name__} has two type codes ({self._by_class[row.cls].code}, {row.code})")
            self._by_code[row.code] = row
            self._by_class[row.cls] = row

    def __iter__(self) -> Iterator[BodyCodec]:
        return iter(self._by_code.values())

    def __len__(self) -> int:
        return len(self._by_code)

    def of_code(self, code: int) -> BodyCodec | None:
        return self._by_code.get(code)

    def of_class(self, cls: type) -> BodyCodec | None:
        return self._by_class.get(cls)

    def codes(self) -> dict[type, int]:
        """class -> code of every registered message type."""
        return {row.cls: row.code for row in self}
