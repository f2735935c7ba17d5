"""One-dimensional PostgreSQL arrays encoded by hand in the binary wire format, for the array parameters of
the hot path's raw statements (statements.py: many-row writes over one array per column, probes, ids).

psycopg finds an array's dumper in Python for every list it is given: it scans the list for its element
type (for ints, the largest value, to pick int2/int4/int8/numeric) and dumps it element by element. With
50-70 arrays in one batch's commit that was about a sixth of a worker's database time (bench_store). The
statement already says each array's element type (``CAST(%(x)s AS INTEGER[])``), so the encoding is chosen
once, when the statement is built (:func:`encoder_for`), and a list becomes its bytes in one pass.
"""

from __future__ import annotations

import re
import struct

from psycopg.adapt import Dumper
from psycopg.pq import Format

_HEADER = struct.Struct(">iiiii")  # ndim, has NULLs, element oid, length, lower bound
_NULL = struct.pack(">i", -1)
_LENGTH = struct.Struct(">i")


class _Encoded(bytes):
    """An array already in PostgreSQL's binary format; ``oid`` is the array type's (subclasses)."""

    oid = 0


def _encoded_class(type_name: str, array_oid: int):
    """A bytes subclass for arrays of ``type_name`` and its psycopg dumper (binary, sends the bytes as they are)."""
    encoded = type(f"Encoded{type_name.title()}Array", (_Encoded,), {"oid": array_oid})
    dumper = type(f"Encoded{type_name.title()}ArrayDumper", (Dumper,),
                  {"format": Format.BINARY, "oid": array_oid, "dump": lambda self, obj: obj})
    return encoded, dumper


def _fixed(fmt: str):
    """The encoders of a fixed-size type (``struct`` code ``fmt``), each element its length then its value:
    ``(one element, a whole array without NULLs)``. The whole array is packed in one call (the usual case:
    packing element by element cost about a tenth of a batch's database time, bench_store)."""
    element = struct.Struct(">i" + fmt)
    size = element.size - 4

    def whole(values: list) -> bytes:
        args = [size] * (2 * len(values))
        args[1::2] = values
        return struct.pack(">" + ("i" + fmt) * len(values), *args)

    return (lambda v: element.pack(size, v)), whole


def _varlen(to_bytes):
    """The encoders of a variable-length type: ``(one element, None)`` (its arrays go element by element)."""
    return (lambda v: (lambda b: _LENGTH.pack(len(b)) + b)(to_bytes(v))), None


# element type -> (oid, array oid, its encoders); the names are those the statements cast to
_TYPES = {
    "int4": (23, 1007, _fixed("i")),
    "int8": (20, 1016, _fixed("q")),
    "float8": (701, 1022, _fixed("d")),
    "text": (25, 1009, _varlen(lambda v: v.encode())),
    "bytea": (17, 1001, _varlen(bytes)),
}
_SQL_TYPES = {"INTEGER": "int4", "BIGINT": "int8", "FLOAT8": "float8", "FLOAT": "float8", "TEXT": "text",
              "VARCHAR": "text", "BYTEA": "bytea"}
_CLASSES = {name: _encoded_class(name, array_oid) for name, (_, array_oid, _) in _TYPES.items()}


def encoder_for(sql_type: str):
    """The function that encodes a list (None: NULL) as an array of SQL type ``sql_type[]`` (``INTEGER``,
    ``VARCHAR(16)``, ...; the server casts a text array to varchar as it would psycopg's)."""
    base = re.sub(r"\(.*\)$", "", sql_type.strip()).upper()
    if base not in _SQL_TYPES:
        raise ValueError(f"pg_arrays: no binary encoding for arrays of {sql_type!r}")
    name = _SQL_TYPES[base]
    oid, _, (element, whole) = _TYPES[name]
    encoded = _CLASSES[name][0]

    def encode(values) -> _Encoded:
        values = list(values)
        has_null = None in values
        try:
            if has_null or whole is None:
                body = b"".join(_NULL if v is None else element(v) for v in values)
            else:
                body = whole(values)
        except (struct.error, TypeError, AttributeError) as exc:
            raise ValueError(f"pg_arrays: {values!r} is not an array of {sql_type} ({exc})") from None
        return encoded(_HEADER.pack(1, int(has_null), oid, len(values), 1) + body)
    return encode


def register(adapters) -> None:
    """Let a psycopg connection (its ``adapters``) send the encoded arrays."""
    for encoded, dumper in _CLASSES.values():
        adapters.register_dumper(encoded, dumper)


# a parameter cast to an array in raw psycopg SQL: CAST(%(name)s AS TYPE[]) or %(name)s::TYPE[]
_ARRAY_PARAM = re.compile(r"CAST\(%\((\w+)\)[sb] AS ([A-Z0-9 ]+(?:\(\d+\))?)\[\]\)|%\((\w+)\)[sb]::([A-Z0-9 ]+(?:\(\d+\))?)\[\]")


def array_params(sql: str) -> dict:
    """``{parameter: encoder}`` for the parameters ``sql`` casts to an array (one element type each)."""
    found: dict[str, str] = {}
    for m in _ARRAY_PARAM.finditer(sql):
        name, sql_type = (m.group(1), m.group(2)) if m.group(1) else (m.group(3), m.group(4))
        if found.setdefault(name, sql_type) != sql_type:
            raise ValueError(f"pg_arrays: parameter {name!r} is cast to {found[name]}[] and to {sql_type}[]")
    return {name: encoder_for(t) for name, t in found.items()}
