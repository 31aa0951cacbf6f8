"""The schema engine: typed, range-checked TOML tables read into frozen dataclasses (stdlib only).

One engine checks every file and run-time change of the project: ``edge.toml``
and ``cloud.toml`` (:mod:`common.config`), the operator's ``set-params``
(:meth:`common.config.NodeConfig.with_changes`), plant files and the WAN
profile files of the lab. So every key is checked the same way and every
refusal reads the same::

    <file>: <dotted key>: got <TOML type and value>; allowed: <what is allowed>

A schema is a frozen dataclass whose fields carry a :class:`Spec` in their
metadata (:func:`meta`). :func:`build` reads one TOML table into it: an unknown
key, a wrong type, an out-of-range value or a missing required key raises one
:class:`ConfigError` naming the file, the dotted key (``nodes[2].horizon``,
array indices counted from 0 in file order) and what is allowed. Rules across
keys live in the schema class as a method ``_check(self)`` yielding
``(key, problem)`` pairs; the engine calls it after the keys are read, and
:func:`apply_changes` after a change. Paths are relative to the directory of the file
they are read from.

Readers of files that are not one dataclass per table (the WAN profiles) use
the same pieces one at a time: :func:`load_toml`, :func:`expect_table`,
:func:`check_keys`, each spec's :meth:`Spec.parse` and :func:`construct`.
:func:`reference_rows` renders a schema as the rows of a Markdown key reference.
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import ipaddress
import math
import os
import re
import tomllib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import MISSING, dataclass, fields
from pathlib import Path
from typing import Any, ClassVar, Protocol, TypeVar

from common.errors import DpccsError


class DataclassInstance(Protocol):
    """Any dataclass instance (as ``_typeshed``'s, which exists only for type checkers)."""

    __dataclass_fields__: ClassVar[dict[str, dataclasses.Field[Any]]]


_D = TypeVar("_D", bound=DataclassInstance)
_T = TypeVar("_T")


class ConfigError(DpccsError, ValueError):
    """A configuration, key, plant or profile file, or a change to one, is unusable.

    Attributes
    ----------
    file
        The file at fault (or what stands for it: ``set-params``).
    key
        Dotted key inside it (``nodes[2].horizon``), empty for the whole file.
    problem
        What is wrong and what is allowed.
    """

    def __init__(self, file: str | os.PathLike[str], key: str, problem: str) -> None:
        self.file = os.fspath(file)
        self.key = key
        self.problem = problem
        super().__init__(f"{self.file}: {key}: {problem}" if key else f"{self.file}: {problem}")


@dataclass(frozen=True, slots=True)
class Source:
    """Where values come from: the file named in messages, whose directory anchors paths.

    Parameters
    ----------
    file
        The file, or a name that stands for the origin of the values (``set-params``).
    """

    file: Path

    def error(self, key: str, problem: str) -> ConfigError:
        """The error naming this source, ``key`` and ``problem`` (to raise)."""
        return ConfigError(self.file, key, problem)


def load_toml(path: str | os.PathLike[str]) -> tuple[Source, dict[str, Any]]:
    """Read a TOML file: its source (absolute path) and its top-level table.

    Raises
    ------
    ConfigError
        The file cannot be read or is not valid TOML.
    """
    source = Source(Path(path).absolute())
    try:
        with open(source.file, "rb") as handle:
            return source, tomllib.load(handle)
    except OSError as err:
        raise source.error("", f"cannot read: {err.strerror}") from None
    except tomllib.TOMLDecodeError as err:
        raise source.error("", f"not valid TOML: {err}") from None


def join(where: str, name: str) -> str:
    """The dotted key of ``name`` inside the table at ``where``."""
    return f"{where}.{name}" if where else name


def kind_of(value: object) -> str:
    """How a TOML value is named in messages: its TOML type, and the value if scalar."""
    scalars: dict[type, str] = {bool: "boolean", int: "integer", float: "number", str: "string"}
    name = scalars.get(type(value))
    if name is not None:
        return f"{name} {value!r}"
    compound: dict[type, str] = {dict: "table", list: "array"}
    return compound.get(type(value), type(value).__name__)


# --- specs -----------------------------------------------------------------------------------


class Spec(abc.ABC):
    """A field spec: checks one TOML value and converts it to the field's type."""

    __slots__ = ()

    @abc.abstractmethod
    def describe(self) -> str:
        """Type and allowed range, for messages and the docs."""

    @abc.abstractmethod
    def parse(self, value: object, source: Source, key: str) -> object:
        """The converted value, or raise :class:`ConfigError` naming ``key``."""

    def wrong(self, value: object, source: Source, key: str) -> ConfigError:
        """The uniform refusal: what was given and what is allowed."""
        return source.error(key, f"got {kind_of(value)}; allowed: {self.describe()}")


def _interval(lo: float, hi: float, lo_open: bool, hi_open: bool) -> str:
    def fmt(x: float) -> str:
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return str(int(x)) if x.is_integer() else f"{x:g}"

    return f"{'(' if lo_open else '['}{fmt(lo)}, {fmt(hi)}{')' if hi_open else ']'}"


@dataclass(frozen=True, slots=True)
class Int(Spec):
    """An integer in ``[lo, hi]``; ``check`` adds a rule (raising :class:`ValueError`)."""

    lo: int
    hi: int
    check: Callable[[int], None] | None = None

    def describe(self) -> str:
        return f"integer in [{self.lo}, {self.hi}]"

    def parse(self, value: object, source: Source, key: str) -> object:
        if not isinstance(value, int) or isinstance(value, bool):
            raise self.wrong(value, source, key)
        if self.check is not None:
            try:
                self.check(value)
            except ValueError as err:
                raise source.error(key, str(err)) from None
        if not self.lo <= value <= self.hi:
            raise self.wrong(value, source, key)
        return value


@dataclass(frozen=True, slots=True)
class Float(Spec):
    """A finite number in an interval (an integer is accepted and converted).

    ``allow_inf`` lets ``+inf`` pass where ``hi`` is infinite ("no limit");
    ``text`` replaces the printed interval where its bounds print badly
    (multiples of π).
    """

    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False
    allow_inf: bool = False
    text: str = ""

    def describe(self) -> str:
        if self.text:
            return self.text
        if self.lo == -math.inf and self.hi == math.inf and not self.allow_inf:
            return "finite number"
        hi_open = self.hi_open or (self.hi == math.inf and not self.allow_inf)
        return "number in " + _interval(self.lo, self.hi, self.lo_open, hi_open)

    def parse(self, value: object, source: Source, key: str) -> object:
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise self.wrong(value, source, key)
        x = float(value)
        finite_ok = math.isfinite(x) or (self.allow_inf and x == self.hi == math.inf)
        above = x > self.lo or (x == self.lo and not self.lo_open)
        below = x < self.hi or (x == self.hi and not self.hi_open)
        if not (finite_ok and above and below):  # NaN fails every comparison
            raise self.wrong(value, source, key)
        return x

    def number(self, value: object, source: Source, key: str) -> float:
        """:meth:`parse`, typed: for readers that check values one at a time."""
        return float(self.parse(value, source, key))  # type: ignore[arg-type]


@dataclass(frozen=True, slots=True)
class Bool(Spec):
    """``true`` or ``false``."""

    def describe(self) -> str:
        return "boolean"

    def parse(self, value: object, source: Source, key: str) -> object:
        if not isinstance(value, bool):
            raise self.wrong(value, source, key)
        return value


@dataclass(frozen=True, slots=True)
class Str(Spec):
    """A non-empty string without NUL."""

    def describe(self) -> str:
        return "non-empty string"

    def parse(self, value: object, source: Source, key: str) -> object:
        if not isinstance(value, str) or value == "" or "\0" in value:
            raise self.wrong(value, source, key)
        return value


@dataclass(frozen=True, slots=True)
class Url(Spec):
    """A URL with a scheme, or ``""`` for none (read as ``None``)."""

    def describe(self) -> str:
        return 'URL with a scheme (e.g. "rerun+http://127.0.0.1:9876/proxy"), "" for none'

    def parse(self, value: object, source: Source, key: str) -> object:
        if not isinstance(value, str):
            raise self.wrong(value, source, key)
        if value == "":
            return None
        if re.fullmatch(r"[A-Za-z][A-Za-z0-9+.-]*://\S+", value) is None:
            raise self.wrong(value, source, key)
        return value


@dataclass(frozen=True, slots=True)
class Address(Spec):
    """A literal IP address (bind addresses: no name resolution at start)."""

    def describe(self) -> str:
        return "IPv4 or IPv6 address"

    def parse(self, value: object, source: Source, key: str) -> object:
        if not isinstance(value, str):
            raise self.wrong(value, source, key)
        try:
            ipaddress.ip_address(value)
        except ValueError:
            raise self.wrong(value, source, key) from None
        return value


_HOSTNAME = r"(?=.{1,253}\Z)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?\.?)+"


@dataclass(frozen=True, slots=True)
class Host(Spec):
    """An IP address or a DNS host name."""

    def describe(self) -> str:
        return "IP address or DNS host name"

    def parse(self, value: object, source: Source, key: str) -> object:
        if not isinstance(value, str):
            raise self.wrong(value, source, key)
        try:
            ipaddress.ip_address(value)
        except ValueError:
            if re.fullmatch(_HOSTNAME, value) is None:
                raise self.wrong(value, source, key) from None
        return value


@dataclass(frozen=True, slots=True)
class OneOf(Spec):
    """One of the listed values (an integer passes where a float is listed, a bool never)."""

    choices: tuple[int | float | str, ...]

    def describe(self) -> str:
        return "one of " + ", ".join(
            f'"{c}"' if isinstance(c, str) else f"{c:g}" for c in self.choices
        )

    def parse(self, value: object, source: Source, key: str) -> object:
        for choice in self.choices:
            # Same type, or an integer where a float is listed (`stopbits = 1`); a bool
            # never passes for a number although Python has `True == 1`.
            same_type = type(value) is type(choice) or (
                type(value) is int and type(choice) is float
            )
            if same_type and value == choice:
                return choice
        raise self.wrong(value, source, key)


@dataclass(frozen=True, slots=True)
class EnumOf(Spec):
    """The member of an :class:`enum.Enum` whose value the TOML value is."""

    cls: type[enum.Enum]

    def describe(self) -> str:
        return "one of " + ", ".join(f'"{member.value}"' for member in self.cls)

    def parse(self, value: object, source: Source, key: str) -> object:
        try:
            return self.cls(value)
        except ValueError:
            raise self.wrong(value, source, key) from None


@dataclass(frozen=True, slots=True)
class FilePath(Spec):
    """A file path, relative to the directory of the file it is read from.

    ``optional``: ``""`` means none (read as ``None``).
    """

    optional: bool = False

    def describe(self) -> str:
        return 'path ("" for none)' if self.optional else "path"

    def parse(self, value: object, source: Source, key: str) -> object:
        if not isinstance(value, str) or (value == "" and not self.optional) or "\0" in value:
            raise self.wrong(value, source, key)
        if value == "":
            return None
        return source.file.parent / Path(value).expanduser()


@dataclass(frozen=True, slots=True)
class Table(Spec):
    """A sub-table read into the schema dataclass ``cls``."""

    cls: type[DataclassInstance]

    def describe(self) -> str:
        return "table"

    def parse(self, value: object, source: Source, key: str) -> object:
        return build(self.cls, value, source, key)


@dataclass(frozen=True, slots=True)
class Tables(Spec):
    """An array of at least ``min_len`` tables, each read into ``cls`` (a tuple)."""

    cls: type[DataclassInstance]
    min_len: int = 1

    def describe(self) -> str:
        return f"array of at least {self.min_len} tables"

    def parse(self, value: object, source: Source, key: str) -> object:
        if not isinstance(value, list) or len(value) < self.min_len:
            raise self.wrong(value, source, key)
        return tuple(build(self.cls, item, source, f"{key}[{i}]") for i, item in enumerate(value))


# --- schemas ---------------------------------------------------------------------------------


def meta(spec: Spec, doc: str, *, toml: str | None = None) -> dict[str, object]:
    """Field metadata declaring a key: its spec, its meaning, its TOML name if not the field's."""
    return {"spec": spec, "doc": doc, "toml": toml}


def toml_name(f: dataclasses.Field[Any]) -> str:
    """The key a schema field is written as in TOML."""
    name = f.metadata.get("toml") or f.name
    assert isinstance(name, str)
    return name


def keys_of(cls: type[DataclassInstance]) -> dict[str, dataclasses.Field[Any]]:
    """A schema's keys (TOML names) and their fields, in declaration order."""
    return {toml_name(f): f for f in fields(cls) if "spec" in f.metadata}


def _spec(f: dataclasses.Field[Any]) -> Spec:
    spec = f.metadata["spec"]
    assert isinstance(spec, Spec)
    return spec


def expect_table(value: object, source: Source, key: str) -> dict[str, Any]:
    """``value`` if it is a table, else the uniform refusal naming ``key``."""
    if not isinstance(value, dict):
        raise source.error(key or "(top level)", f"got {kind_of(value)}; allowed: table")
    return value


def check_keys(
    table: Mapping[str, object],
    source: Source,
    where: str,
    required: tuple[str, ...],
    optional: tuple[str, ...] = (),
) -> None:
    """Refuse a key of ``table`` outside ``required + optional``, and a missing required one."""
    allowed = required + optional
    unknown = [name for name in table if name not in allowed]
    if unknown:
        raise source.error(
            join(where, unknown[0]), f"unknown key; allowed keys: {', '.join(sorted(allowed))}"
        )
    for name in required:
        if name not in table:
            raise source.error(join(where, name), "required key missing")


def construct(source: Source, where: str, make: Callable[..., _T], *args: Any, **kwargs: Any) -> _T:
    """``make(*args, **kwargs)``, its refusal re-raised under the key of the table at ``where``.

    A constructor that checks relations between its arguments (min < mean < max)
    raises :class:`ValueError`; a schema dataclass that checks itself raises
    :class:`ConfigError` naming its own key. Both become errors of ``source``.
    """
    try:
        return make(*args, **kwargs)
    except ConfigError as err:
        raise source.error(join(where, err.key), err.problem) from None
    except ValueError as err:
        raise source.error(where, str(err)) from None


def _first_problem(obj: object, source: Source, where: str) -> None:
    check: Callable[[], Iterator[tuple[str, str]]] | None = getattr(obj, "_check", None)
    first = None if check is None else next(check(), None)
    if first is not None:
        raise source.error(join(where, first[0]), first[1])


def build(cls: type[_D], table: object, source: Source, where: str = "") -> _D:
    """Read one TOML table into the schema dataclass ``cls``, checking every key.

    Parameters
    ----------
    cls
        The schema.
    table
        The parsed TOML table.
    source
        Where the table comes from.
    where
        Dotted key of the table inside its file (``""``: the top level).

    Raises
    ------
    ConfigError
        The first unusable key: unknown, missing, of a wrong type, out of range,
        or breaking a rule across keys.
    """
    table = expect_table(table, source, where)
    names = keys_of(cls)
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise source.error(
            join(where, unknown[0]), f"unknown key; allowed keys: {', '.join(sorted(names))}"
        )
    values: dict[str, object] = {}
    for name, f in names.items():
        spec = _spec(f)
        dotted = join(where, name)
        if name in table:
            values[f.name] = spec.parse(table[name], source, dotted)
        elif f.default is MISSING:
            if isinstance(spec, Table) and not _required_keys(spec.cls):
                values[f.name] = spec.parse({}, source, dotted)
            else:
                raise source.error(dotted, f"required key missing; allowed: {spec.describe()}")
    obj = construct(source, where, cls, **values)
    _first_problem(obj, source, where)
    return obj


def _required_keys(cls: type[DataclassInstance]) -> list[str]:
    return [name for name, f in keys_of(cls).items() if f.default is MISSING]


def apply_changes(
    obj: _D,
    changes: Mapping[str, object],
    source: Source,
    *,
    fixed: frozenset[str] = frozenset(),
) -> _D:
    """``obj`` with the keys ``changes`` names (TOML names) set, checked as :func:`build` does.

    Parameters
    ----------
    obj
        A schema dataclass instance; it is not modified.
    changes
        TOML key names and TOML values.
    source
        What the values come from, named in errors.
    fixed
        Keys of the schema that cannot change this way.

    Raises
    ------
    ConfigError
        An unknown or fixed key, a wrong value or a broken rule across keys;
        nothing is applied then.
    """
    names = keys_of(type(obj))
    settable = sorted(set(names) - fixed)
    updates: dict[str, object] = {}
    for key, value in changes.items():
        f = names.get(key)
        if f is None or key in fixed:
            why = "cannot change at run time" if key in fixed else "unknown key"
            raise source.error(key, f"{why}; allowed keys: {', '.join(settable)}")
        updates[f.name] = _spec(f).parse(value, source, key)
    updated: _D = construct(source, "", dataclasses.replace, obj, **updates)
    _first_problem(updated, source, "")
    return updated


def validate(obj: object, source: Source) -> None:
    """Check a schema dataclass built in code (not read from TOML) as :func:`build` would.

    Only for schemas whose fields hold their TOML values unconverted (numbers,
    strings, booleans); call it from ``__post_init__``.

    Raises
    ------
    ConfigError
        Naming ``source``, the field's key and what is allowed.
    """
    assert dataclasses.is_dataclass(obj) and not isinstance(obj, type)
    for name, f in keys_of(type(obj)).items():
        _spec(f).parse(getattr(obj, f.name), source, name)
    _first_problem(obj, source, "")


# --- reference documentation -----------------------------------------------------------------


def _format_default(value: object) -> str:
    if value is MISSING:
        return "required"
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "`true`" if value else "`false`"
    if isinstance(value, float) and value == math.inf:
        return "`inf`"
    if isinstance(value, enum.Enum):
        return f'`"{value.value}"`'
    if isinstance(value, str | Path):
        return f'`"{value}"`'
    return f"`{value}`"


def reference_rows(
    cls: type[DataclassInstance], where: str = ""
) -> Iterator[tuple[str, list[str]]]:
    """The key reference of a schema: ``(table, Markdown rows)`` for it and each sub-table.

    ``table`` is the dotted key of the table (``""``: top level; ending in
    ``[]`` for an array of tables); each row is ``| key | type and range |
    default | meaning |``.
    """
    rows = []
    nested: list[tuple[str, type[DataclassInstance]]] = []
    for name, f in keys_of(cls).items():
        spec = _spec(f)
        if isinstance(spec, Table):
            nested.append((join(where, name), spec.cls))
            continue
        if isinstance(spec, Tables):
            nested.append((join(where, name) + "[]", spec.cls))
            continue
        default = _format_default(f.default)
        rows.append(f"| `{name}` | {spec.describe()} | {default} | {f.metadata['doc']} |")
    yield where, rows
    for sub, sub_cls in nested:
        yield from reference_rows(sub_cls, sub)
