"""One codec for the JSON control messages: field specs, and reading and writing by them.

A message (``dbmc.messages``) is a frozen dataclass deriving from
``Message`` whose fields carry their spec: ``x0: Annotated[float, Float()]``,
``skip: Annotated[tuple[int, ...], List(Int(0)), OMIT] = ()``: the value's
type and bounds, and (``Wire``) its wire name and whether the wire may leave
it out.
``Message`` does ``to_obj``/``from_obj``/``encode``/``decode`` for every
such class from those specs alone. Reading checks every value (type, range,
finite, size) and the exact field set, and raises ``MessageError(field,
problem)`` — the only exception malformed input can raise — with the field
named by its path (``agents.weight[1]``). What specs cannot say
(one field bounded by another) a class checks in its ``check``.

Writing passes numbers and strings through as they are (no ``float()``):
the JSON bytes of a message are the wire form recordings keep.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import json
import math
import typing
from collections.abc import Callable, Container, Iterable, Mapping
from typing import Any, ClassVar, Self

import numpy as np

from dbmc.errors import DbmcError

#: Bounds on what a message may hold: beyond them it is malformed, not big.
MAX_BYTES = 256 << 20
MAX_ITEMS = 1 << 24
MAX_STR = 256
MAX_INT = 1 << 53
MAX_JSON_DEPTH = 16


class MessageError(DbmcError):
    """A control message that does not parse; ``field`` names where (dotted path)."""

    def __init__(self, field_: str, problem: str) -> None:
        super().__init__(f"{field_}: {problem}")
        self.field = field_
        self.problem = problem


def join(path: str, name: str | int) -> str:
    """The path of item or field ``name`` inside ``path``."""
    if isinstance(name, int):
        return f"{path}[{name}]"
    return f"{path}.{name}" if path else name


def _keys(obj: dict[str, Any], path: str, required: Iterable[str], allowed: Container[str]) -> None:
    """``obj`` holds every ``required`` key and none but the ``allowed``: else
    the first missing one, or the first unknown one, named."""
    for key in required:
        if key not in obj:
            raise MessageError(join(path, key), "missing")
    for key in obj:
        if key not in allowed:
            raise MessageError(join(path, str(key)), "unknown field")


# -- specs: one kind of value each, written to JSON and read back with checks ----
class Spec:
    """How one value goes to JSON (``write``) and comes back checked (``read``)."""

    def read(self, v: Any, path: str) -> Any:
        raise NotImplementedError

    def write(self, v: Any) -> Any:
        return v

    @property
    def as_is(self) -> bool:
        """Written as it is (the writes of big lists skip the call)."""
        return type(self).write is Spec.write


@dataclasses.dataclass(frozen=True)
class Int(Spec):
    lo: int = -MAX_INT
    hi: int = MAX_INT

    def read(self, v: Any, path: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise MessageError(path, f"{v!r:.40} is not an integer")
        if not self.lo <= v <= self.hi:
            raise MessageError(path, f"{v} is outside [{self.lo}, {self.hi}]")
        return v


@dataclasses.dataclass(frozen=True)
class Float(Spec):
    """A finite number in [lo, hi]; with ``nan``, null stands for NaN (a killed
    agent's state: JSON has no NaN)."""

    lo: float = -math.inf
    hi: float = math.inf
    nan: bool = False

    def read(self, v: Any, path: str) -> float:
        if self.nan and v is None:
            return math.nan
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise MessageError(path, f"{v!r:.40} is not a number")
        if isinstance(v, int) and abs(v) > MAX_INT:
            raise MessageError(path, f"{v} is too large")
        x = float(v)
        if not math.isfinite(x):
            raise MessageError(path, f"{x} is not finite")
        if not self.lo <= x <= self.hi:
            raise MessageError(path, f"{x} is outside [{self.lo}, {self.hi}]")
        return x

    def write(self, v: Any) -> Any:
        return None if self.nan and v != v else v

    @property
    def as_is(self) -> bool:
        return not self.nan


class Bool(Spec):
    def read(self, v: Any, path: str) -> bool:
        if not isinstance(v, bool):
            raise MessageError(path, f"{v!r:.40} is not true or false")
        return v


@dataclasses.dataclass(frozen=True)
class Str(Spec):
    choices: tuple[str, ...] = ()
    max_len: int = MAX_STR

    def read(self, v: Any, path: str) -> str:
        if not isinstance(v, str):
            raise MessageError(path, f"{v!r:.40} is not a string")
        if len(v) > self.max_len:
            raise MessageError(path, f"a string of {len(v)} characters, more than {self.max_len}")
        if self.choices and v not in self.choices:
            raise MessageError(path, f"{v!r} is not one of {', '.join(self.choices)}")
        return v


@dataclasses.dataclass(frozen=True)
class Opt(Spec):
    """``item`` or null (None)."""

    item: Spec

    def read(self, v: Any, path: str) -> Any:
        return None if v is None else self.item.read(v, path)

    def write(self, v: Any) -> Any:
        return None if v is None else self.item.write(v)


@dataclasses.dataclass(frozen=True)
class List(Spec):
    """A JSON list of ``item``s, at most ``max_len``; a tuple in Python."""

    item: Spec
    max_len: int = MAX_ITEMS

    def read(self, v: Any, path: str) -> tuple[Any, ...]:
        if not isinstance(v, list):
            raise MessageError(path, f"{v!r:.40} is not a list")
        if len(v) > self.max_len:
            raise MessageError(path, f"{len(v)} items, more than {self.max_len}")
        if isinstance(self.item, Row) and len(v) >= _BULK_ROWS:
            rows = _number_rows(self.item, v)
            if rows is not None:
                return rows
        read = self.item.read
        return tuple([read(x, f"{path}[{i}]") for i, x in enumerate(v)])

    def write(self, v: Any) -> list[Any]:
        if self.item.as_is:
            return list(v)
        if isinstance(self.item, Row) and all(s.as_is for s in self.item.items):
            return [list(x) for x in v]  # what Row.write makes of each, without a call per item
        return [self.item.write(x) for x in v]


#: From this many rows on, a list of number rows is checked a column at a time.
_BULK_ROWS = 256


def _number_rows(row: Row, v: list[Any]) -> tuple[tuple[Any, ...], ...] | None:
    """The rows of ``v`` as tuples when every one is what ``row`` reads (each
    of its items an ``Int`` or a ``Float`` without NaN), checked a column at a
    time with numpy (the 1.1 million edges of a 100,000-node description took
    6 s row by row); None when ``row`` is not such a row or some row is not
    right, for the row-by-row read to name the first that is not."""
    k = len(row.items)
    if not all(type(s) is Int or (type(s) is Float and not s.nan) for s in row.items):
        return None
    if not all(type(x) is list and len(x) == k for x in v):
        return None
    cols = list(zip(*v, strict=True))
    for c, (s, col) in enumerate(zip(row.items, cols, strict=True)):
        kinds = set(map(type, col))
        if type(s) is Int:
            if kinds != {int}:
                return None
            try:
                a = np.array(col, dtype=np.int64)
            except OverflowError:  # past int64, so past any Int's bounds
                return None
            if a.min() < s.lo or a.max() > s.hi:
                return None
        else:
            if not kinds <= {int, float}:
                return None
            if int in kinds and any(type(x) is int and abs(x) > MAX_INT for x in col):
                return None
            a = np.asarray(col, dtype=np.float64)
            if not np.isfinite(a).all() or a.min() < s.lo or a.max() > s.hi:
                return None
            if int in kinds:
                cols[c] = tuple(map(float, col))  # as Float.read returns them
    return tuple(zip(*cols, strict=True))


@dataclasses.dataclass(frozen=True)
class Floats(Spec):
    """Many finite numbers (NaN too) as one base64 string of little-endian
    float64 (about 11 characters a number against JSON's 18-20, and written
    and read by numpy instead of number by number); a tuple in Python. A
    JSON list of numbers (null for NaN), what was written before, still reads."""

    max_len: int = MAX_ITEMS
    lo: float = -math.inf
    hi: float = math.inf
    nan: bool = True  # NaN allowed (a killed agent's state)

    def read(self, v: Any, path: str) -> tuple[float, ...]:
        if isinstance(v, list):
            return List(Float(self.lo, self.hi, nan=self.nan), self.max_len).read(v, path)
        if not isinstance(v, str):
            raise MessageError(path, f"{v!r:.40} is neither a base64 string nor a list")
        x = _packed(v, path, "<f8", self.max_len)
        if np.isinf(x).any():
            raise MessageError(path, "holds an infinite number")
        if not self.nan and np.isnan(x).any():
            raise MessageError(path, "holds NaN")
        _within(x[~np.isnan(x)], self.lo, self.hi, path)
        return tuple(x.tolist())

    def write(self, v: Any) -> str:
        return base64.b64encode(np.asarray(v, dtype="<f8").tobytes()).decode("ascii")


@dataclasses.dataclass(frozen=True)
class Ints(Spec):
    """Many integers in [lo, hi] as one base64 string of little-endian
    int64 (uint64 when ``lo`` >= 0 and ``hi`` needs it), read by numpy; a
    tuple in Python (the columns of a host's slice)."""

    lo: int = -MAX_INT
    hi: int = MAX_INT
    max_len: int = MAX_ITEMS

    @property
    def dtype(self) -> str:
        return "<u8" if self.hi >= 1 << 63 else "<i8"

    def read(self, v: Any, path: str) -> tuple[int, ...]:
        x = _packed(v, path, self.dtype, self.max_len)
        _within(x, self.lo, self.hi, path)
        return tuple(x.tolist())

    def write(self, v: Any) -> str:
        return base64.b64encode(np.asarray(v, dtype=self.dtype).tobytes()).decode("ascii")


def _packed(v: Any, path: str, dtype: str, max_len: int) -> np.ndarray:
    """The numbers of one base64 string of 8-byte ``dtype`` values."""
    if not isinstance(v, str):
        raise MessageError(path, f"{v!r:.40} is not a base64 string")
    try:
        raw = base64.b64decode(v, validate=True)
    except (binascii.Error, ValueError):
        raise MessageError(path, "not base64") from None
    if len(raw) % 8 or len(raw) // 8 > max_len:
        raise MessageError(path, f"{len(raw)} bytes: not a multiple of 8, or more than {max_len} numbers")
    return np.frombuffer(raw, dtype=dtype)


def _within(x: np.ndarray, lo: float, hi: float, path: str) -> None:
    """Every one of ``x`` in [lo, hi], else the first outside named."""
    bad = np.flatnonzero((x < lo) | (x > hi))
    if len(bad):
        i = int(bad[0])
        raise MessageError(join(path, i), f"{x[i]} is outside [{lo}, {hi}]")


@dataclasses.dataclass(frozen=True)
class Row(Spec):
    """A JSON list of exactly ``len(items)`` values, ``what`` it stands for
    (``[i, j, weight]``); a tuple in Python."""

    items: tuple[Spec, ...]
    what: str

    def read(self, v: Any, path: str) -> tuple[Any, ...]:
        if not isinstance(v, list) or len(v) != len(self.items):
            raise MessageError(path, f"{v!r:.40} is not {self.what}")
        return tuple(s.read(x, join(path, i)) for i, (s, x) in enumerate(zip(self.items, v, strict=True)))

    def write(self, v: Any) -> list[Any]:
        return [s.write(x) for s, x in zip(self.items, v, strict=True)]


class Counts(Spec):
    """An object of at most 64 names to counts (>= 0)."""

    def read(self, v: Any, path: str) -> dict[str, int]:
        if not isinstance(v, dict) or len(v) > 64:
            raise MessageError(path, "not an object of at most 64 counts")
        return {Str().read(k, path): Int(0).read(x, join(path, k)) for k, x in v.items()}

    def write(self, v: Any) -> dict[str, int]:
        return dict(v)


@dataclasses.dataclass(frozen=True)
class Params(Spec):
    """A flat object of names to numbers or strings (gain and perturbation
    parameters), at most 64; ``check`` (if given) builds what they describe
    and raises on a bad set, reported as not ``what``."""

    what: str = ""
    check: Callable[[dict[str, float | int | str]], object] | None = None

    def read(self, v: Any, path: str) -> dict[str, float | int | str]:
        if not isinstance(v, dict):
            raise MessageError(path, f"{v!r:.40} is not an object")
        if len(v) > 64:
            raise MessageError(path, f"{len(v)} entries, more than 64")
        out: dict[str, float | int | str] = {}
        for k, x in v.items():
            p = join(path, k)
            Str().read(k, p)
            if isinstance(x, str):
                out[k] = Str(max_len=4096).read(x, p)
            elif isinstance(x, int) and not isinstance(x, bool):
                out[k] = Int().read(x, p)
            else:
                out[k] = Float().read(x, p)
        if self.check is not None:
            try:
                self.check(out)
            except Exception as exc:  # a gain's 'expr:' TBG is evaluated while checked: it may fail any way
                raise MessageError(path, f"not {self.what} ({exc})") from None
        return out

    def write(self, v: Any) -> dict[str, Any]:
        return dict(v)


@dataclasses.dataclass(frozen=True)
class Json(Spec):
    """Any JSON value (an object, with ``obj``), nested at most
    ``MAX_JSON_DEPTH`` deep and free of non-finite numbers: plain data such
    as the scenario or a fault's timeline table."""

    obj: bool = False

    def read(self, v: Any, path: str) -> Any:
        if self.obj and not isinstance(v, dict):
            raise MessageError(path, "not an object")
        _plain(v, path, 0)
        return v


def _plain(v: Any, path: str, depth: int) -> None:
    if depth > MAX_JSON_DEPTH:
        raise MessageError(path, f"nested deeper than {MAX_JSON_DEPTH}")
    if isinstance(v, dict):
        for k, x in v.items():
            _plain(x, join(path, k), depth + 1)
    elif isinstance(v, list):
        for i, x in enumerate(v):
            _plain(x, join(path, i), depth + 1)
    elif isinstance(v, float) and not math.isfinite(v):
        raise MessageError(path, f"{v} is not finite")


@dataclasses.dataclass(frozen=True)
class Table(Spec):
    """A JSON object holding every ``required`` key, maybe some ``optional``,
    nothing else, its values plain JSON (``Json``)."""

    required: tuple[str, ...]
    optional: tuple[str, ...] = ()

    def read(self, v: Any, path: str) -> dict[str, Any]:
        if not isinstance(v, dict):
            raise MessageError(path, f"a {type(v).__name__}, not an object")
        _keys(v, path, self.required, (*self.required, *self.optional))
        return Json().read(v, path)


@dataclasses.dataclass(frozen=True)
class Nested(Spec):
    """A message of class ``cls`` inside this one (its fields named by path)."""

    cls: type[Message]

    def read(self, v: Any, path: str) -> Message:
        return self.cls.from_obj(v, path)

    def write(self, v: Any) -> dict[str, Any]:
        return v.to_obj()


@dataclasses.dataclass(frozen=True)
class Variant:
    """A dict of fields written into the message itself, which ones by the
    value of the message's field ``tag``: exactly those ``table[tag]``
    names, each read by its spec in ``specs`` (an event's fields by its kind)."""

    tag: str
    table: Mapping[str, tuple[str, ...]]
    specs: Mapping[str, Spec]

    def read(self, obj: dict[str, Any], path: str, tag: str, fixed: frozenset[str]) -> dict[str, Any]:
        want = self.table[tag]
        _keys(obj, path, want, fixed | set(want))
        return {key: self.specs[key].read(obj[key], join(path, key)) for key in want}

    def write(self, v: dict[str, Any]) -> dict[str, Any]:
        return {k: self.specs[k].write(x) for k, x in v.items()}


# -- messages: dataclasses of specced fields -----------------------------------------
@dataclasses.dataclass(frozen=True)
class Wire:
    """Beside a field's spec in its ``Annotated``: its name on the wire
    (``key``, default its own), and with ``omit`` that the wire leaves it out
    when it is its default (None; or zero or empty) — its absence reads as
    the default."""

    key: str = ""
    omit: bool = False


OMIT = Wire(omit=True)


@dataclasses.dataclass(frozen=True)
class _Field:
    name: str
    key: str
    spec: Spec
    omit: bool
    default: Any  # its value when the wire leaves it out (with omit)
    factory: Callable[[], Any] | None

    def read(self) -> tuple[str, str, Callable[[Any, str], Any], Any, Callable[[], Any] | None]:
        return self.name, self.key, self.spec.read, self.default, self.factory

    def write(self) -> tuple[str, str, Callable[[Any], Any] | None, bool, bool]:
        """Name, key, how to write it (None: as it is), omitted when absent,
        absent meaning None (else zero or empty)."""
        none = self.default is None and self.factory is None
        return self.name, self.key, None if self.spec.as_is else self.spec.write, self.omit, none


@dataclasses.dataclass(frozen=True)
class _Layout:
    """A message class as the codec sees it, its fields as plain tuples
    (read and written per object: a host slice has one per agent and link)."""

    reads: tuple[tuple[str, str, Callable[[Any, str], Any], Any, Callable[[], Any] | None], ...]
    writes: tuple[tuple[str, str, Callable[[Any], Any] | None, bool, bool], ...]
    variant: tuple[str, Variant] | None  # the attribute holding the variant fields, and how
    required: tuple[str, ...]  # wire keys, head first
    need: frozenset[str]  # the same, as a set
    fixed: frozenset[str]  # every wire key but the variant's
    allowed: frozenset[str]
    checked: bool  # the class has a check

    @staticmethod
    def of(cls: type[Message]) -> _Layout:
        hints = typing.get_type_hints(cls, include_extras=True)
        fields, variant = [], None
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            extras = hints[f.name].__metadata__
            spec = extras[0]
            if isinstance(spec, Variant):
                variant = (f.name, spec)
                continue
            wire = next((x for x in extras if isinstance(x, Wire)), Wire())
            factory = None if f.default_factory is dataclasses.MISSING else f.default_factory
            default = None if f.default is dataclasses.MISSING else f.default
            fields.append(_Field(f.name, wire.key or f.name, spec, wire.omit, default, factory))
        required = (*cls.head, *(f.key for f in fields if not f.omit))
        fixed = frozenset((*cls.head, *(f.key for f in fields)))
        allowed = fixed | set(variant[1].specs if variant else ())
        reads, writes = tuple(f.read() for f in fields), tuple(f.write() for f in fields)
        checked = cls.check is not Message.check
        return _Layout(reads, writes, variant, required, frozenset(required), fixed, allowed, checked)


#: Message class -> its layout, made on first use (the dataclass exists by then).
_LAYOUTS: dict[type[Message], _Layout] = {}


def _layout(cls: type[Message]) -> _Layout:
    out = _LAYOUTS.get(cls)
    if out is None:
        out = _LAYOUTS[cls] = _Layout.of(cls)
    return out


class Message:
    """The codec of a message class: a frozen dataclass whose every field is
    ``Annotated[type, spec]`` (and maybe a ``Wire``).

    ``what`` names the payload when it is no JSON object at all; ``head``
    holds constant fields the wire carries first (``format``), a reader
    insists on.
    """

    what: ClassVar[str] = "message"
    head: ClassVar[dict[str, int]] = {}

    def __init_subclass__(cls, what: str = "", head: dict[str, int] | None = None, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.what = what or cls.__name__
        cls.head = head or {}

    def check(self, path: str) -> None:
        """What the field specs cannot say (one field bounded by another):
        raise ``MessageError`` naming the field under ``path``."""

    def to_obj(self) -> dict[str, Any]:
        layout = _layout(type(self))
        out: dict[str, Any] = dict(self.head)
        for name, key, write, omit, none in layout.writes:
            v = getattr(self, name)
            if omit and (v is None if none else not v):
                continue
            out[key] = v if write is None else write(v)
        if layout.variant is not None:
            name, variant = layout.variant
            out.update(variant.write(getattr(self, name)))
        return out

    def encode(self) -> bytes:
        return json.dumps(self.to_obj(), allow_nan=False).encode()

    @classmethod
    def decode(cls, data: bytes) -> Self:
        return cls.from_obj(load(data, cls.what))

    @classmethod
    def from_obj(cls, obj: Any, path: str = "") -> Self:
        layout = _layout(cls)
        if not isinstance(obj, dict):
            raise MessageError(path or "message", f"a {type(obj).__name__}, not an object")
        if not (obj.keys() >= layout.need and layout.allowed.issuperset(obj)):  # the quick test first
            _keys(obj, path, layout.required, layout.allowed)
        for key, value in cls.head.items():
            Int(value, value).read(obj[key], join(path, key))
        prefix = f"{path}." if path else ""
        values: dict[str, Any] = {}
        for name, key, read, default, factory in layout.reads:
            if key in obj:
                values[name] = read(obj[key], prefix + key)
            else:  # an omitted field (the required ones are there)
                values[name] = default if factory is None else factory()
        if layout.variant is not None:
            name, variant = layout.variant
            values[name] = variant.read(obj, path, values[variant.tag], layout.fixed)
        msg = cls(**values)
        if layout.checked:
            msg.check(path)
        return msg


def load(data: bytes, what: str) -> dict[str, Any]:
    """The JSON object in a payload, or ``MessageError(what, ...)``."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MessageError(what, f"payload is {type(data).__name__}, not bytes")
    if len(data) > MAX_BYTES:
        raise MessageError(what, f"{len(data)} bytes, more than {MAX_BYTES}")
    try:
        obj = json.loads(bytes(data))  # NaN and Infinity parse; the field checks refuse them by name
    except (ValueError, RecursionError) as exc:
        raise MessageError(what, f"not JSON ({exc})") from None
    if not isinstance(obj, dict):
        raise MessageError(what, f"a JSON {type(obj).__name__}, not an object")
    return obj
