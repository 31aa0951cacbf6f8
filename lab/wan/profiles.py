"""Named WAN profiles: the paper's Table "Internet delay test", harsher links, TOML files.

The figures of every profile (:data:`PROFILES`, :func:`load_profiles`) are
**round-trip** network delays, edge to cloud to edge, split **half per
direction**; loss rates are per packet and per direction. See ``docs/wan.md``
for the table, the reasoning and the keys of a profile file.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from common.schema import (
    Bool,
    ConfigError,
    FilePath,
    Float,
    OneOf,
    Source,
    Str,
    check_keys,
    construct,
    expect_table,
    join,
    kind_of,
    load_toml,
)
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


# The figures' specs: delays in ms and times in s are non-negative, fractions in [0, 1].
_NON_NEGATIVE = Float(0.0)
_FRACTION = Float(0.0, 1.0)
_POSITIVE = Float(0.0, lo_open=True)
_BELOW_ONE = Float(0.0, 1.0, hi_open=True)
_TAIL = Float(0.5, 1.0, lo_open=True, hi_open=True)
_BURST = Float(1.0)
_DESCRIPTION = Str()


def _figure(source: Source, table: dict[str, object], name: str, key: str, spec: Float) -> float:
    return spec.number(table[name], source, join(key, name))


def _ms(source: Source, table: dict[str, object], name: str, key: str) -> float:
    """A delay in ms, returned in seconds."""
    return _figure(source, table, name, key, _NON_NEGATIVE) / 1000


def _flag(source: Source, value: object, key: str) -> bool:
    return bool(Bool().parse(value, source, key))


def _read_delay(r: Source, value: object, key: str) -> Delay:
    table = expect_table(value, r, key)
    markers = [m for m in _DELAY_FORMS if m in table]
    if len(markers) != 1:
        forms = "; ".join(" + ".join(req) for req, _ in _DELAY_FORMS.values())
        raise r.error(key, f"give exactly one form of delay: {forms}")
    check_keys(table, r, key, *_DELAY_FORMS[markers[0]])
    if "fixed_ms" in table:
        return FixedDelay(_ms(r, table, "fixed_ms", key))
    if "low_ms" in table:
        low, high = (_ms(r, table, name, key) for name in ("low_ms", "high_ms"))
        return construct(r, key, UniformDelay, low, high)
    if "min_ms" in table:
        figures = [_ms(r, table, name, key) for name in ("min_ms", "mean_ms", "max_ms")]
        tail = TAIL_QUANTILE
        if "tail_quantile" in table:
            tail = _figure(r, table, "tail_quantile", key, _TAIL)
        return construct(r, key, JitterDelay, *figures, tail)
    replay = _flag(r, table["replay"], join(key, "replay")) if "replay" in table else False
    if "trace_ms" in table:
        trace = table["trace_ms"]
        where = join(key, "trace_ms")
        if not isinstance(trace, list) or not trace:
            raise r.error(where, f"got {kind_of(trace)}; allowed: non-empty array of delays in ms")
        delays = [_NON_NEGATIVE.number(v, r, f"{where}[{i}]") / 1000 for i, v in enumerate(trace)]
        return TraceDelay(tuple(delays), replay)
    return TraceDelay(_read_trace_file(r, table["trace_file"], join(key, "trace_file")), replay)


def _read_trace_file(r: Source, value: object, key: str) -> tuple[float, ...]:
    path = FilePath().parse(value, r, key)  # relative to the profile file
    assert isinstance(path, Path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as err:
        raise r.error(key, f"cannot read {path}: {err.strerror}") from None
    delays = []
    for number, line in enumerate(lines, start=1):
        text = line.partition("#")[0].strip()
        if not text:
            continue
        try:
            delay_ms = float(text)
        except ValueError:
            raise r.error(
                key, f"{path}:{number}: expected one delay in ms per line, got {text!r}"
            ) from None
        if not (math.isfinite(delay_ms) and delay_ms >= 0.0):
            raise r.error(key, f"{path}:{number}: delay must be >= 0 ms, got {text!r}")
        delays.append(delay_ms / 1000)
    if not delays:
        raise r.error(key, f"{path} holds no delays")
    return tuple(delays)


def _read_loss(r: Source, value: object, key: str) -> Loss:
    table = expect_table(value, r, key)
    if "p_good_bad" in table or "p_bad_good" in table:
        check_keys(table, r, key, ("p_good_bad", "p_bad_good"), ("loss_good", "loss_bad"))
        figures = {name: _figure(r, table, name, key, _FRACTION) for name in table}
        return construct(r, key, GilbertElliott, **figures)
    check_keys(table, r, key, ("rate",), ("mean_burst",))
    if "mean_burst" not in table:
        return Bernoulli(_figure(r, table, "rate", key, _FRACTION))
    rate = _figure(r, table, "rate", key, _BELOW_ONE)
    burst = _figure(r, table, "mean_burst", key, _BURST)
    return construct(r, key, GilbertElliott.from_rate, rate, burst)


def _read_outages(r: Source, value: object, key: str) -> tuple[Outage, ...]:
    if not isinstance(value, list):
        allowed = "array of tables { start_s = ..., length_s = ... }"
        raise r.error(key, f"got {kind_of(value)}; allowed: {allowed}")
    outages = []
    for i, item in enumerate(value):
        where = f"{key}[{i}]"
        table = expect_table(item, r, where)
        check_keys(table, r, where, ("start_s", "length_s"))
        start, length = (
            _figure(r, table, name, where, _NON_NEGATIVE) for name in ("start_s", "length_s")
        )
        outages.append(construct(r, where, Outage, start, length))
    return tuple(outages)


def _read_periodic(r: Source, value: object, key: str) -> PeriodicOutage:
    table = expect_table(value, r, key)
    check_keys(table, r, key, ("period_s", "length_s"), ("first_s",))
    period = _figure(r, table, "period_s", key, _POSITIVE)
    length = _figure(r, table, "length_s", key, _NON_NEGATIVE)
    first = _figure(r, table, "first_s", key, _NON_NEGATIVE) if "first_s" in table else 0.0
    return construct(r, key, PeriodicOutage, period, length, first)


def _read_reorder(r: Source, value: object, key: str) -> Reorder:
    table = expect_table(value, r, key)
    check_keys(table, r, key, ("fraction", "extra_ms"))
    fraction = _figure(r, table, "fraction", key, _FRACTION)
    return construct(r, key, Reorder, fraction, _ms(r, table, "extra_ms", key))


def _read_link(r: Source, link: Link, table: dict[str, object], key: str) -> Link:
    """``link`` with the keys of ``table`` that describe a direction replaced."""

    def has(name: str) -> bool:
        return name in table

    return Link(
        delay=_read_delay(r, table["delay"], join(key, "delay")) if has("delay") else link.delay,
        loss=_read_loss(r, table["loss"], join(key, "loss")) if has("loss") else link.loss,
        reorder=(
            _read_reorder(r, table["reorder"], join(key, "reorder"))
            if has("reorder")
            else link.reorder
        ),
        duplicate=(
            _figure(r, table, "duplicate", key, _FRACTION) if has("duplicate") else link.duplicate
        ),
        outages=(
            _read_outages(r, table["outages"], join(key, "outages"))
            if has("outages")
            else link.outages
        ),
        periodic_outage=(
            _read_periodic(r, table["periodic_outage"], join(key, "periodic_outage"))
            if has("periodic_outage")
            else link.periodic_outage
        ),
        preserve_order=(
            _flag(r, table["preserve_order"], join(key, "preserve_order"))
            if has("preserve_order")
            else link.preserve_order
        ),
    )


def _read_profile(r: Source, name: str, value: object, known: dict[str, Profile]) -> Profile:
    key = f"profile.{name}"
    table = expect_table(value, r, key)
    check_keys(table, r, key, (), _PROFILE_KEYS)
    base = Profile(name, "", Link(), Link())
    if "base" in table:
        base_name = OneOf(tuple(known)).parse(table["base"], r, f"{key}.base")
        assert isinstance(base_name, str)
        base = known[base_name]
    description = base.description
    if "description" in table:
        description = str(_DESCRIPTION.parse(table["description"], r, f"{key}.description"))
    # Keys directly in the profile's table apply to both directions, then the
    # direction's own table overrides them.
    links = {}
    for direction, base_link in (("uplink", base.uplink), ("downlink", base.downlink)):
        link = _read_link(r, base_link, table, key)
        if direction in table:
            where = f"{key}.{direction}"
            sub = expect_table(table[direction], r, where)
            check_keys(sub, r, where, (), _LINK_KEYS)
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
    r, data = load_toml(path)
    check_keys(data, r, "", (), ("profile",))
    tables = expect_table(data.get("profile", {}), r, "profile")
    if not tables:
        raise r.error("", "defines no profile; add a [profile.NAME] table")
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
