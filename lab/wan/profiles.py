"""Named WAN profiles: the paper's Table "Internet delay test", harsher links, TOML files.

The figures of every profile (:data:`PROFILES`, :func:`load_profiles`) are
**round-trip** network delays, edge to cloud to edge, split **half per
direction**; loss rates are per packet and per direction. See ``docs/wan.md``
for the table, the reasoning and the keys of a profile file.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NoReturn, TypeVar

from common.config import ConfigError
from lab.wan.impairments import (
    TAIL_QUANTILE,
    Bernoulli,
    Delay,
    FixedDelay,
    GilbertElliott,
    JitterDelay,
    Link,
    Loss,
    Outage,
    PeriodicOutage,
    Reorder,
    TraceDelay,
    UniformDelay,
)

_T = TypeVar("_T")


@dataclass(frozen=True, slots=True)
class Profile:
    """A named pair of directions.

    Parameters
    ----------
    name
        Registry name (``--profile``).
    description
        One line for ``dpccs-wan --list-profiles`` and the docs.
    uplink
        Edge to cloud.
    downlink
        Cloud to edge.
    """

    name: str
    description: str
    uplink: Link
    downlink: Link


@dataclass(frozen=True, slots=True)
class PaperRow:
    """One row of the paper's Table "Internet delay test" (figures in seconds, as printed)."""

    region: str
    hour: int  # start of the measuring window, local time
    window: str
    max_s: float
    min_s: float
    mean_s: float

    @property
    def profile_name(self) -> str:
        """Name of the profile built from this row."""
        return f"paper-{self.region}-{self.hour}h"


#: The paper's Table "Internet delay test", row by row.
PAPER_TABLE: tuple[PaperRow, ...] = (
    PaperRow("beijing", 8, "8:00-10:00", 0.0255, 0.0055, 0.0062),
    PaperRow("guangzhou", 8, "8:00-10:00", 0.0235, 0.0185, 0.0218),
    PaperRow("beijing", 11, "11:00-13:00", 0.0235, 0.0075, 0.0149),
    PaperRow("guangzhou", 11, "11:00-13:00", 0.0255, 0.0190, 0.0234),
    PaperRow("beijing", 14, "14:00-16:00", 0.0460, 0.0025, 0.0054),
    PaperRow("guangzhou", 14, "14:00-16:00", 0.0375, 0.0185, 0.0209),
    PaperRow("beijing", 17, "17:00-19:00", 0.0620, 0.0025, 0.0211),
    PaperRow("guangzhou", 17, "17:00-19:00", 0.0700, 0.0175, 0.0225),
)

#: The paper's range of packet loss rates, over all its measurements.
PAPER_LOSS_RANGE = (0.002, 0.006)


def paper_loss_rate(row: PaperRow) -> float:
    """Per-packet loss rate given to a paper row, within :data:`PAPER_LOSS_RANGE`.

    The paper reports only the range 0.2-0.6 % for all rows together. Loss and
    delay spread both grow with queueing, so the rate is interpolated linearly
    in the row's spread (max - min) between the narrowest row (0.2 %) and the
    widest (0.6 %), rounded to 0.05 %.
    """
    spreads = [r.max_s - r.min_s for r in PAPER_TABLE]
    lo, hi = PAPER_LOSS_RANGE
    where = (row.max_s - row.min_s - min(spreads)) / (max(spreads) - min(spreads))
    return round((lo + (hi - lo) * where) * 2000) / 2000


def _paper_link(row: PaperRow) -> Link:
    # The table's figures are round trips; each direction gets half of each.
    return Link(
        delay=JitterDelay(row.min_s / 2, row.mean_s / 2, row.max_s / 2),
        loss=Bernoulli(paper_loss_rate(row)),
    )


def _builtin_profiles() -> dict[str, Profile]:
    profiles: dict[str, Profile] = {}
    for row in PAPER_TABLE:
        link = _paper_link(row)
        profiles[row.profile_name] = Profile(
            row.profile_name,
            f"paper, cloud in {row.region.capitalize()}, {row.window}: round trip "
            f"min {row.min_s * 1e3:g} / mean {row.mean_s * 1e3:g} / max {row.max_s * 1e3:g} ms, "
            f"loss {paper_loss_rate(row) * 100:g} %",
            link,
            link,
        )
    evening = _paper_link(next(r for r in PAPER_TABLE if r.profile_name == "paper-beijing-17h"))
    lossy = replace(evening, loss=GilbertElliott.from_rate(0.05, 3.0))
    outage = replace(evening, outages=(Outage(20.0, 5.0),))
    slow = Link(delay=UniformDelay(0.035, 0.065))
    for profile in (
        Profile(
            "lossy",
            "paper-beijing-17h delays, 5 % bursty loss each way (Gilbert, mean burst 3)",
            lossy,
            lossy,
        ),
        Profile(
            "slow", "round trip 100 ms +- 30 ms (35-65 ms uniform each way), no loss", slow, slow
        ),
        Profile(
            "outage",
            "paper-beijing-17h, plus a 5 s blackout both ways starting 20 s after start",
            outage,
            outage,
        ),
        Profile("clean", "no delay, no loss: the relay only translates addresses", Link(), Link()),
    ):
        profiles[profile.name] = profile
    return profiles


#: Every built-in profile by name.
PROFILES: dict[str, Profile] = _builtin_profiles()


# --- profiles from TOML -------------------------------------------------------------

_LINK_KEYS = (
    "delay",
    "loss",
    "reorder",
    "duplicate",
    "outages",
    "periodic_outage",
    "preserve_order",
)
_PROFILE_KEYS = ("base", "description", "uplink", "downlink", *_LINK_KEYS)
# Each delay form is told apart by the one key only it has.
_DELAY_FORMS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # marker: (required keys, optional keys)
    "fixed_ms": (("fixed_ms",), ()),
    "low_ms": (("low_ms", "high_ms"), ()),
    "min_ms": (("min_ms", "mean_ms", "max_ms"), ("tail_quantile",)),
    "trace_ms": (("trace_ms",), ("replay",)),
    "trace_file": (("trace_file",), ("replay",)),
}


class _Reader:
    """Type- and range-checked reads from one TOML file; every error names file and key."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, key: str, problem: str) -> NoReturn:
        raise ConfigError(self.path, key, problem)

    def table(self, value: object, key: str) -> dict[str, object]:
        if not isinstance(value, dict):
            self.fail(key, f"must be a table, got {type(value).__name__}")
        return value

    def keys(
        self,
        table: dict[str, object],
        key: str,
        required: tuple[str, ...],
        optional: tuple[str, ...] = (),
    ) -> None:
        allowed = required + optional
        for name in table:
            if name not in allowed:
                self.fail(_join(key, name), f"unknown key; allowed here: {', '.join(allowed)}")
        for name in required:
            if name not in table:
                self.fail(key, f"missing key {name!r}")

    def number(
        self,
        value: object,
        key: str,
        *,
        lo: float = 0.0,
        hi: float = math.inf,
        lo_open: bool = False,
        hi_open: bool = False,
    ) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(key, f"must be a number, got {type(value).__name__}")
        number = float(value)
        above = number > lo if lo_open else number >= lo
        below = number < hi if hi_open else number <= hi
        if not (math.isfinite(number) and above and below):
            interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
            self.fail(key, f"must be in {interval}, got {value!r}")
        return number

    def ms(self, table: dict[str, object], name: str, key: str) -> float:
        """A delay in ms, returned in seconds."""
        return self.number(table[name], _join(key, name)) / 1000

    def fraction(self, table: dict[str, object], name: str, key: str) -> float:
        return self.number(table[name], _join(key, name), hi=1.0)

    def seconds(self, table: dict[str, object], name: str, key: str) -> float:
        return self.number(table[name], _join(key, name))

    def boolean(self, value: object, key: str) -> bool:
        if not isinstance(value, bool):
            self.fail(key, f"must be true or false, got {value!r}")
        return value

    def build(self, key: str, make: Callable[..., _T], *args: object, **kwargs: object) -> _T:
        # The dataclasses check relations between fields (min < mean < max, ...);
        # re-raise their message under the key of the offending table.
        try:
            return make(*args, **kwargs)
        except ValueError as err:
            self.fail(key, str(err))


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _read_delay(r: _Reader, value: object, key: str) -> Delay:
    table = r.table(value, key)
    markers = [m for m in _DELAY_FORMS if m in table]
    if len(markers) != 1:
        forms = "; ".join(" + ".join(req) for req, _ in _DELAY_FORMS.values())
        r.fail(key, f"give exactly one form of delay: {forms}")
    r.keys(table, key, *_DELAY_FORMS[markers[0]])
    if "fixed_ms" in table:
        return FixedDelay(r.ms(table, "fixed_ms", key))
    if "low_ms" in table:
        return r.build(key, UniformDelay, r.ms(table, "low_ms", key), r.ms(table, "high_ms", key))
    if "min_ms" in table:
        figures = [r.ms(table, name, key) for name in ("min_ms", "mean_ms", "max_ms")]
        tail = TAIL_QUANTILE
        if "tail_quantile" in table:
            tail = r.number(
                table["tail_quantile"],
                _join(key, "tail_quantile"),
                lo=0.5,
                hi=1.0,
                lo_open=True,
                hi_open=True,
            )
        return r.build(key, JitterDelay, *figures, tail)
    replay = r.boolean(table["replay"], _join(key, "replay")) if "replay" in table else False
    if "trace_ms" in table:
        trace = table["trace_ms"]
        where = _join(key, "trace_ms")
        if not isinstance(trace, list) or not trace:
            r.fail(where, "must be a non-empty array of delays in ms")
        delays = [r.number(v, f"{where}[{i}]") / 1000 for i, v in enumerate(trace)]
        return TraceDelay(tuple(delays), replay)
    return TraceDelay(_read_trace_file(r, table["trace_file"], _join(key, "trace_file")), replay)


def _read_trace_file(r: _Reader, value: object, key: str) -> tuple[float, ...]:
    if not isinstance(value, str):
        r.fail(key, f"must be a path string, got {type(value).__name__}")
    # Relative to the profile file, as every path in this project's TOML files.
    path = r.path.parent / value
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as err:
        r.fail(key, f"cannot read {path}: {err.strerror}")
    delays = []
    for number, line in enumerate(lines, start=1):
        text = line.partition("#")[0].strip()
        if not text:
            continue
        try:
            delay_ms = float(text)
        except ValueError:
            r.fail(key, f"{path}:{number}: expected one delay in ms per line, got {text!r}")
        if not (math.isfinite(delay_ms) and delay_ms >= 0.0):
            r.fail(key, f"{path}:{number}: delay must be >= 0 ms, got {text!r}")
        delays.append(delay_ms / 1000)
    if not delays:
        r.fail(key, f"{path} holds no delays")
    return tuple(delays)


def _read_loss(r: _Reader, value: object, key: str) -> Loss:
    table = r.table(value, key)
    if "p_good_bad" in table or "p_bad_good" in table:
        r.keys(table, key, ("p_good_bad", "p_bad_good"), ("loss_good", "loss_bad"))
        figures = {name: r.fraction(table, name, key) for name in table}
        return r.build(key, GilbertElliott, **figures)
    r.keys(table, key, ("rate",), ("mean_burst",))
    if "mean_burst" not in table:
        return Bernoulli(r.fraction(table, "rate", key))
    rate = r.number(table["rate"], _join(key, "rate"), hi=1.0, hi_open=True)
    burst = r.number(table["mean_burst"], _join(key, "mean_burst"), lo=1.0)
    return r.build(key, GilbertElliott.from_rate, rate, burst)


def _read_outages(r: _Reader, value: object, key: str) -> tuple[Outage, ...]:
    if not isinstance(value, list):
        r.fail(key, "must be an array of tables { start_s = ..., length_s = ... }")
    outages = []
    for i, item in enumerate(value):
        where = f"{key}[{i}]"
        table = r.table(item, where)
        r.keys(table, where, ("start_s", "length_s"))
        outages.append(
            Outage(r.seconds(table, "start_s", where), r.seconds(table, "length_s", where))
        )
    return tuple(outages)


def _read_periodic(r: _Reader, value: object, key: str) -> PeriodicOutage:
    table = r.table(value, key)
    r.keys(table, key, ("period_s", "length_s"), ("first_s",))
    period = r.number(table["period_s"], _join(key, "period_s"), lo_open=True)
    length = r.seconds(table, "length_s", key)
    first = r.seconds(table, "first_s", key) if "first_s" in table else 0.0
    return r.build(key, PeriodicOutage, period, length, first)


def _read_reorder(r: _Reader, value: object, key: str) -> Reorder:
    table = r.table(value, key)
    r.keys(table, key, ("fraction", "extra_ms"))
    return Reorder(r.fraction(table, "fraction", key), r.ms(table, "extra_ms", key))


def _read_link(r: _Reader, link: Link, table: dict[str, object], key: str) -> Link:
    """``link`` with the keys of ``table`` that describe a direction replaced."""

    def has(name: str) -> bool:
        return name in table

    return Link(
        delay=_read_delay(r, table["delay"], _join(key, "delay")) if has("delay") else link.delay,
        loss=_read_loss(r, table["loss"], _join(key, "loss")) if has("loss") else link.loss,
        reorder=(
            _read_reorder(r, table["reorder"], _join(key, "reorder"))
            if has("reorder")
            else link.reorder
        ),
        duplicate=r.fraction(table, "duplicate", key) if has("duplicate") else link.duplicate,
        outages=(
            _read_outages(r, table["outages"], _join(key, "outages"))
            if has("outages")
            else link.outages
        ),
        periodic_outage=(
            _read_periodic(r, table["periodic_outage"], _join(key, "periodic_outage"))
            if has("periodic_outage")
            else link.periodic_outage
        ),
        preserve_order=(
            r.boolean(table["preserve_order"], _join(key, "preserve_order"))
            if has("preserve_order")
            else link.preserve_order
        ),
    )


def _read_profile(r: _Reader, name: str, value: object, known: dict[str, Profile]) -> Profile:
    key = f"profile.{name}"
    table = r.table(value, key)
    r.keys(table, key, (), _PROFILE_KEYS)
    base = Profile(name, "", Link(), Link())
    if "base" in table:
        base_name = table["base"]
        if not isinstance(base_name, str) or base_name not in known:
            r.fail(f"{key}.base", f"unknown profile {base_name!r}; known: {', '.join(known)}")
        base = known[base_name]
    description = table.get("description", base.description)
    if not isinstance(description, str):
        r.fail(f"{key}.description", "must be a string")
    # Keys directly in the profile's table apply to both directions, then the
    # direction's own table overrides them.
    links = {}
    for direction, base_link in (("uplink", base.uplink), ("downlink", base.downlink)):
        link = _read_link(r, base_link, table, key)
        if direction in table:
            where = f"{key}.{direction}"
            sub = r.table(table[direction], where)
            r.keys(sub, where, (), _LINK_KEYS)
            link = _read_link(r, link, sub, where)
        links[direction] = link
    return Profile(name, description, links["uplink"], links["downlink"])


def load_profiles(path: str | os.PathLike[str]) -> dict[str, Profile]:
    """Read the profiles a TOML file defines.

    Each ``[profile.NAME]`` table defines one profile (see ``docs/wan.md`` for
    the keys). ``base = "OTHER"`` starts it from a built-in profile or one
    defined earlier in the same file; keys directly in the table apply to both
    directions, keys in ``[profile.NAME.uplink]`` / ``[profile.NAME.downlink]``
    to one. Figures are one-way, in ms (``*_ms``) or s (``*_s``).

    Returns
    -------
    dict of str to Profile
        The file's profiles in file order.

    Raises
    ------
    ConfigError
        Naming the file, the dotted key and what is allowed.
    """
    r = _Reader(Path(path))
    try:
        with open(path, "rb") as handle:
            data = tomllib.load(handle)
    except OSError as err:
        r.fail("", f"cannot read: {err.strerror}")
    except tomllib.TOMLDecodeError as err:
        r.fail("", f"not valid TOML: {err}")
    r.keys(data, "", (), ("profile",))
    tables = r.table(data.get("profile", {}), "profile")
    if not tables:
        r.fail("", "defines no profile; add a [profile.NAME] table")
    known = dict(PROFILES)
    defined: dict[str, Profile] = {}
    for name, value in tables.items():
        defined[name] = known[name] = _read_profile(r, name, value, known)
    return defined


def load_profile(path: str | os.PathLike[str], name: str | None = None) -> Profile:
    """Read one profile from a TOML file: ``name``, or the file's only one.

    Raises
    ------
    ConfigError
        If the file is invalid, lacks ``name``, or holds several profiles and
        no ``name`` was given.
    """
    defined = load_profiles(path)
    if name is None:
        if len(defined) != 1:
            names = ", ".join(defined)
            raise ConfigError(path, "profile", f"holds {len(defined)} profiles; name one: {names}")
        return next(iter(defined.values()))
    if name not in defined:
        raise ConfigError(path, "profile", f"no profile {name!r}; defined: {', '.join(defined)}")
    return defined[name]


def get_profile(name: str, path: str | os.PathLike[str] | None = None) -> Profile:
    """The profile called ``name``: from the file if it defines one, else built in.

    Raises
    ------
    ConfigError
        If the file is invalid.
    ValueError
        If no profile has that name (the message lists the known ones).
    """
    profiles = dict(PROFILES)
    if path is not None:
        profiles.update(load_profiles(path))
    if name not in profiles:
        raise ValueError(f"unknown profile {name!r}; known: {', '.join(profiles)}")
    return profiles[name]


def select_profiles(
    names: Sequence[str] | None,
    path: str | os.PathLike[str] | None,
    default: Sequence[str],
) -> dict[str, Profile]:
    """The profiles an experiment runs, by name: built in or defined in the file at ``path``.

    Without ``names``: ``default``, then every profile the file defines.

    Raises
    ------
    ConfigError
        If the file is invalid.
    ValueError
        If a name is unknown (the message lists the known ones).
    """
    known = dict(PROFILES)
    defined = {} if path is None else load_profiles(path)
    known.update(defined)
    wanted = list(names) if names is not None else [*default, *defined]
    unknown = [n for n in wanted if n not in known]
    if unknown:
        raise ValueError(f"unknown profile {unknown[0]!r}; known: {', '.join(known)}")
    return {n: known[n] for n in dict.fromkeys(wanted)}
