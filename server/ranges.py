"""HTTP byte ranges and entity-tag preconditions (RFC 9110 §13 and §14), as pure functions.

The server's rules, each from the RFC:

* ``Range`` whose unit is not ``bytes`` or whose value does not parse is **ignored** (§14.2: the
  server "MAY ignore the Range header field"; it then sends 200 and the whole object). So is a
  range-spec whose last-pos is below its first-pos (§14.1.1: that makes the ranges-specifier
  invalid), and a header with more than :data:`MAX_RANGES` parts or longer than
  :data:`MAX_RANGE_HEADER` characters (§14.2 allows ignoring requests that look like denial of service).
* Positions are decimal numerals of any length (§14.1.1 asks recipients to "anticipate potentially
  large decimal numerals and prevent parse errors due to integer conversion overflows"): a numeral of
  more than :data:`MAX_POSITION_DIGITS` significant digits exceeds any object's size and is read as
  :data:`HUGE`, without ever converting the long string (Python's ``int()`` refuses numerals over
  4,300 digits with a ``ValueError``). A huge first-pos is past the object (416 if no other range
  overlaps), a huge last-pos or suffix-length takes the object to its end.
* A valid header none of whose ranges overlaps the object is **unsatisfiable**: 416 with
  ``Content-Range: bytes */<length>`` (§15.5.17). A zero-length object satisfies no range.
* Satisfiable ranges are clipped to the object; overlapping or touching ranges are merged (§14.2
  permits coalescing), which also bounds the response to the object's size. One range: a plain
  206 with ``Content-Range``; several: ``multipart/byteranges`` (§14.6).
* ``If-None-Match`` uses weak comparison and ``*`` matches any existing object (§13.1.2); a match
  on GET or HEAD is 304. ``If-Range`` needs a strong match of the entity tag, else the Range is
  ignored (§13.1.5); dates are never a match (the server sends no ``Last-Modified``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = [
    "HUGE",
    "MAX_POSITION_DIGITS",
    "MAX_RANGES",
    "MAX_RANGE_HEADER",
    "ByteRange",
    "Unsatisfiable",
    "etag_matches_if_none_match",
    "if_range_allows",
    "multipart_layout",
    "parse_range",
    "satisfiable_ranges",
]

MAX_RANGES = 64
#: Longest Range value parsed (64 ranges of two 19-digit positions fit with room to spare); longer: ignored.
MAX_RANGE_HEADER = 4096
#: Significant digits of the largest position read as written (objects are < 2**63 bytes).
MAX_POSITION_DIGITS = 18
#: What a longer numeral stands for: larger than any object's size.
HUGE = 2**63 - 1
_SPEC = re.compile(r"(?:([0-9]+)-([0-9]*)|-([0-9]+))")  # ASCII digits only: \d would also match other scripts' digits


def _position(digits: str) -> int:
    """A decimal numeral as an int, saturating at :data:`HUGE` without converting long strings."""
    significant = digits.lstrip("0")
    return HUGE if len(significant) > MAX_POSITION_DIGITS else int(significant or "0")


@dataclass(frozen=True)
class ByteRange:
    """Bytes ``[start, stop)`` of an object (``stop`` exclusive, unlike the header's last-pos)."""

    start: int
    stop: int

    @property
    def length(self) -> int:
        """Number of bytes."""
        return self.stop - self.start

    def content_range(self, size: int) -> str:
        """The ``Content-Range`` value for this range of an object of ``size`` bytes."""
        return f"bytes {self.start}-{self.stop - 1}/{size}"


class Unsatisfiable(Exception):
    """A valid Range header none of whose ranges overlaps the object (the server answers 416)."""


Spec = tuple[int | None, int | None]
"""``(first, last)`` inclusive positions as written; ``(None, n)`` is the suffix range ``-n``."""


def parse_range(header: str | None) -> list[Spec] | None:
    """The range-specs of a ``Range`` value, or None when the header is absent or must be ignored."""
    if header is None:
        return None
    if len(header) > MAX_RANGE_HEADER:
        return None
    unit, sep, rest = header.partition("=")
    if not sep or unit.strip().lower() != "bytes":
        return None
    specs: list[Spec] = []
    parts = rest.split(",")
    if len(parts) > MAX_RANGES:
        return None
    for part in parts:
        part = part.strip(" \t")
        if not part:  # RFC 9110's #rule allows empty list elements; they carry nothing
            continue
        m = _SPEC.fullmatch(part)
        if m is None:
            return None
        first, last, suffix = m.groups()
        if suffix is not None:
            specs.append((None, _position(suffix)))
            continue
        lo = _position(first)
        hi = _position(last) if last else None
        if hi is not None and hi < lo:
            return None
        specs.append((lo, hi))
    return specs or None


def satisfiable_ranges(specs: list[Spec], size: int) -> list[ByteRange]:
    """The ranges of ``specs`` within an object of ``size`` bytes, clipped, sorted and merged.

    Raises :class:`Unsatisfiable` when none overlaps the object.
    """
    out: list[ByteRange] = []
    for first, last in specs:
        if first is None:  # suffix: the last `last` bytes
            n = min(int(last or 0), size)
            if n > 0:
                out.append(ByteRange(size - n, size))
            continue
        if first >= size:
            continue
        stop = size if last is None else min(last + 1, size)
        out.append(ByteRange(first, stop))
    if not out:
        raise Unsatisfiable(f"no range overlaps the object's {size} bytes")
    out.sort(key=lambda r: r.start)
    merged = [out[0]]
    for r in out[1:]:
        top = merged[-1]
        if r.start <= top.stop:
            merged[-1] = ByteRange(top.start, max(top.stop, r.stop))
        else:
            merged.append(r)
    return merged


def _tags(header: str) -> list[str]:
    """Opaque tags of an entity-tag list (weak prefixes dropped), ``*`` kept as is."""
    return [t.strip().removeprefix("W/") for t in header.split(",") if t.strip()]


def etag_matches_if_none_match(header: str | None, etag: str) -> bool:
    """True when ``If-None-Match`` matches ``etag`` (weak comparison; ``*`` matches)."""
    if header is None:
        return False
    tags = _tags(header)
    return "*" in tags or etag.removeprefix("W/") in tags


def if_range_allows(header: str | None, etag: str) -> bool:
    """True when the Range may be honoured: no ``If-Range``, or one that strongly matches ``etag``."""
    if header is None:
        return True
    value = header.strip()
    return not value.startswith("W/") and not etag.startswith("W/") and value == etag


def multipart_layout(
    ranges: list[ByteRange], size: int, boundary: str, content_type: str
) -> tuple[list[bytes], bytes, int]:
    """Part headers (one per range), the closing delimiter and the body's total length."""
    heads = []
    for i, r in enumerate(ranges):
        lead = "" if i == 0 else "\r\n"  # the CRLF before a delimiter belongs to the delimiter (RFC 2046 §5.1.1)
        heads.append(
            f"{lead}--{boundary}\r\nContent-Type: {content_type}\r\nContent-Range: "
            f"{r.content_range(size)}\r\n\r\n".encode()
        )
    tail = f"\r\n--{boundary}--\r\n".encode()
    total = sum(len(h) for h in heads) + sum(r.length for r in ranges) + len(tail)
    return heads, tail, total
