"""``dpccs-analyze``: the delay table, tau histogram and control metrics of a recording.

Reads ``.rrd`` recordings back with Rerun's own reader (:class:`rerun.chunk.RrdReader`)
and reports, per node:

* the paper's delay table: max, min, mean and 99th percentile of the total
  delay the edge measured (``/nodes/<id>/delay/total``) and the loss rate
  (ticks without a fresh sequence, from ``/nodes/<id>/losses``), grouped by
  period when the run is long;
* the histogram of ``tau``, the delay in sample periods;
* control metrics (rise time, overshoot, 2 % settling time, IAE, ISE,
  steady-state error) of each segment that starts at a reference change or a
  mode switch and runs to the next one.

Several files of one run (one per process, same recording id) are merged.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from rerun.chunk import RrdReader

from common import defaults
from telemetry import layout
from telemetry.metrics import (
    DelayStats,
    StepMetrics,
    change_points,
    counter_increase,
    delay_stats,
    step_metrics,
    tau_histogram,
)

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

#: Runs longer than this are grouped by :data:`AUTO_PERIOD_S` unless ``--period`` says otherwise.
AUTO_GROUP_AFTER_S = 300.0
AUTO_PERIOD_S = 60.0

_SCALARS = "Scalars:scalars"
_STATE = "StateChange:state"
_TEXT = "TextLog:text"


@dataclass
class _Rows:
    """Rows of one entity gathered from every chunk: index columns and list values."""

    k: list[IntArray] = field(default_factory=list)
    t_ns: list[IntArray] = field(default_factory=list)
    lengths: list[IntArray] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)  # flat numpy arrays or lists of str


@dataclass(frozen=True)
class Series:
    """One entity's rows, sorted by ``k`` (or by time if it has no ``k``).

    ``values`` holds every row's values back to back; row ``i`` owns
    ``values[offsets[i]:offsets[i + 1]]`` (one value per row for plain scalars).
    """

    k: IntArray | None
    t_ns: IntArray
    offsets: IntArray
    values: Any

    def strings(self) -> list[str]:
        """One string per row (the first value of each row)."""
        return [self.values[i] for i in self.offsets[:-1]]


@dataclass(frozen=True)
class Quantity:
    """One scalar quantity over time: the rows that carry it, sorted."""

    k: IntArray | None
    t_ns: IntArray
    values: FloatArray


class Recording:
    """The entities of one run, read from one or more ``.rrd`` files.

    Parameters
    ----------
    paths
        The files; all must hold the same recording id.

    Raises
    ------
    ValueError
        If the files hold no recording, or recordings of different runs.
    """

    def __init__(self, paths: Sequence[Path]) -> None:
        rows: dict[str, _Rows] = {}
        self.files = list(paths)
        self.recording_ids: list[str] = []
        self.sample_period_s: float | None = None
        for path in paths:
            reader = RrdReader(path)
            stores = reader.recordings()
            if not stores:
                raise ValueError(f"{path}: no recording in this file")
            for store in stores:
                if store.recording_id not in self.recording_ids:
                    self.recording_ids.append(store.recording_id)
                for chunk in reader.stream(store=store):
                    self._add_chunk(chunk, rows)
        if len(self.recording_ids) > 1:
            raise ValueError(
                f"the files hold {len(self.recording_ids)} recordings "
                f"({', '.join(self.recording_ids)}); analyse one run at a time"
            )
        self._series = {path: _merge(r) for path, r in rows.items() if r.t_ns}

    def _add_chunk(self, chunk: Any, rows: dict[str, _Rows]) -> None:
        batch = chunk.to_record_batch()
        names = batch.schema.names
        path = chunk.entity_path
        if chunk.is_static:
            if path == layout.POOL_CONFIG and "sample_period_s" in names:
                self.sample_period_s = float(batch.column("sample_period_s").flatten()[0].as_py())
            return
        component = next((c for c in (_SCALARS, _STATE, _TEXT) if c in names), None)
        if component is None or layout.TIMELINE_TIME not in names:
            return
        col = batch.column(component)
        entry = rows.setdefault(path, _Rows())
        time = batch.column(layout.TIMELINE_TIME).to_numpy(zero_copy_only=False)
        entry.t_ns.append(time.astype(np.int64))
        if layout.TIMELINE_K in names:
            entry.k.append(batch.column(layout.TIMELINE_K).to_numpy().astype(np.int64))
        entry.lengths.append(col.value_lengths().to_numpy(zero_copy_only=False).astype(np.int64))
        flat = col.flatten()
        entry.values.append(flat.to_numpy() if component == _SCALARS else flat.to_pylist())

    @property
    def paths(self) -> list[str]:
        """Every entity path with temporal data."""
        return sorted(self._series)

    def get(self, path: str) -> Series | None:
        """The rows of entity ``path``, ``None`` if the recording has none."""
        return self._series.get(path)

    def quantity(self, node_id: int, name: str) -> Quantity | None:
        """One quantity of :data:`telemetry.layout.QUANTITIES`, rows carrying it only."""
        leaf, index = layout.QUANTITIES[name]
        series = self._series.get(layout.node_path(node_id, leaf))
        if series is None:
            return None
        lengths = np.diff(series.offsets)
        rows = np.flatnonzero(lengths > index)
        values = np.asarray(series.values, dtype=np.float64)[series.offsets[rows] + index]
        keep = ~np.isnan(values)
        rows, values = rows[keep], values[keep]
        k = series.k[rows] if series.k is not None else None
        return Quantity(k, series.t_ns[rows], values)

    def node_ids(self) -> list[int]:
        """Nodes with at least one row, in increasing id."""
        ids = {parsed[0] for p in self._series if (parsed := layout.parse_node_path(p))}
        return sorted(ids)


def _merge(rows: _Rows) -> Series:
    t_ns = np.concatenate(rows.t_ns)
    k = np.concatenate(rows.k) if len(rows.k) == len(rows.t_ns) else None
    lengths = np.concatenate(rows.lengths)
    if isinstance(rows.values[0], np.ndarray):
        flat: Any = np.concatenate(rows.values)
    else:
        flat = [v for part in rows.values for v in part]
    starts = np.concatenate(([0], np.cumsum(lengths)[:-1])).astype(np.int64)
    order = np.argsort(k if k is not None else t_ns, kind="stable")
    # Re-pack the rows in sorted order.
    lengths = lengths[order]
    starts = starts[order]
    take = np.concatenate([np.arange(s, s + n) for s, n in zip(starts, lengths, strict=True)])
    take = take.astype(np.int64)
    values = flat[take] if isinstance(flat, np.ndarray) else [flat[i] for i in take]
    offsets = np.concatenate(([0], np.cumsum(lengths))).astype(np.int64)
    return Series(k[order] if k is not None else None, t_ns[order], offsets, values)


# --- the report ---------------------------------------------------------------------


@dataclass(frozen=True)
class PeriodRow:
    """One line of the delay table: a node over one period (or the whole run)."""

    start_s: float
    end_s: float
    delay: DelayStats | None
    loss_rate: float | None


@dataclass(frozen=True)
class Segment:
    """Control metrics of one segment, from an event to the next."""

    k: int
    t_s: float
    events: list[str]
    mode: str | None
    samples: int
    metrics: StepMetrics


@dataclass(frozen=True)
class NodeReport:
    """Everything reported for one node."""

    node_id: int
    samples: int
    duration_s: float
    delay: DelayStats | None
    loss_rate: float | None
    periods: list[PeriodRow]
    tau_histogram: dict[int, int]
    segments: list[Segment]


@dataclass(frozen=True)
class Report:
    """The whole analysis; ``dataclasses.asdict`` of it is the ``--json`` output."""

    files: list[str]
    recording_id: str | None
    sample_period_s: float
    period_s: float | None
    nodes: list[NodeReport]
    delay_all: DelayStats | None
    tau_histogram_all: dict[int, int]


def _loss_rate(losses: Quantity | None, k_first: int, k_last: int) -> float | None:
    if losses is None or losses.k is None or k_last <= k_first:
        return None
    return counter_increase(losses.k, losses.values, k_first, k_last) / (k_last - k_first)


def _segments(rec: Recording, node: int, y: Quantity, r: Quantity, ts: float) -> list[Segment]:
    """Segments from the run's start, each reference change and each mode switch."""
    assert y.k is not None and r.k is not None  # node quantities have the k timeline
    # y and r are instances of the same rows (layout.OUTPUT), so they line up.
    k, yv, rv = y.k, y.values, r.values
    events: dict[int, list[str]] = {int(k[0]): ["start"]}
    for i in change_points(rv):
        events.setdefault(int(k[i]), []).append(f"r → {rv[i]:g}")
    mode = rec.get(layout.node_path(node, layout.MODE))
    mode_at: list[tuple[int, str]] = []
    if mode is not None and mode.k is not None:
        mode_at = list(zip(mode.k.tolist(), mode.strings(), strict=True))
        for mk, name in mode_at[1:]:
            events.setdefault(mk, []).append(f"mode → {name}")
    starts = sorted(events)
    out = []
    for i, ke in enumerate(starts):
        end = starts[i + 1] if i + 1 < len(starts) else int(k[-1]) + 1
        sel = (k >= ke) & (k < end)
        if not sel.any():
            continue
        current = [name for mk, name in mode_at if mk <= ke]
        first = int(np.flatnonzero(sel)[0])
        target = float(rv[first])
        # A mode switch alone is no step: only the error integrals mean something.
        steps = any(not e.startswith("mode") for e in events[ke])
        out.append(
            Segment(
                k=ke,
                t_s=float(y.t_ns[first]) / 1e9,
                events=events[ke],
                mode=current[-1] if current else None,
                samples=int(sel.sum()),
                metrics=step_metrics(
                    (k[sel] - ke) * ts, yv[sel], target, y0=None if steps else target
                ),
            )
        )
    return out


def _periods(
    delay: Quantity | None, y: Quantity, losses: Quantity | None, period_s: float | None
) -> list[PeriodRow]:
    if period_s is None or y.k is None:
        return []
    t0 = float(y.t_ns[0])
    step = period_s * 1e9
    n = max(1, math.ceil((float(y.t_ns[-1]) - t0 + 1) / step))
    rows = []
    for i in range(n):
        lo, hi = t0 + i * step, t0 + (i + 1) * step
        stats = None
        if delay is not None:
            stats = delay_stats(delay.values[(delay.t_ns >= lo) & (delay.t_ns < hi)])
        ks = y.k[(y.t_ns >= lo) & (y.t_ns < hi)]
        loss = _loss_rate(losses, int(ks[0]), int(ks[-1])) if ks.size else None
        rows.append(PeriodRow(lo / 1e9, hi / 1e9, stats, loss))
    return rows


def analyze(
    rec: Recording,
    *,
    period_s: float | None = None,
    sample_period_s: float | None = None,
) -> Report:
    """Analyse the recording of one run.

    Parameters
    ----------
    rec
        The run, as read by :class:`Recording`.
    period_s
        Group the delay table by periods of this length; ``None`` chooses
        (:data:`AUTO_PERIOD_S` for runs longer than :data:`AUTO_GROUP_AFTER_S`),
        ``0`` never groups.
    sample_period_s
        Ts; defaults to the one stored in the recording, else the project default.

    Returns
    -------
    Report
        The figures, per node and for all nodes together.
    """
    ts = sample_period_s or rec.sample_period_s or defaults.SAMPLE_PERIOD_S
    outputs = {}
    for node in rec.node_ids():
        y, r = rec.quantity(node, "y"), rec.quantity(node, "r")
        if y is not None and r is not None and y.k is not None and y.k.size:
            outputs[node] = (y, r)
    longest = max((float(y.t_ns[-1] - y.t_ns[0]) / 1e9 for y, _ in outputs.values()), default=0)
    if period_s is None:
        chosen: float | None = AUTO_PERIOD_S if longest > AUTO_GROUP_AFTER_S else None
    else:
        chosen = period_s or None
    nodes = []
    all_delays: list[FloatArray] = []
    all_tau: list[FloatArray] = []
    for node, (y, r) in outputs.items():
        assert y.k is not None
        delay = rec.quantity(node, "delay/total")
        losses = rec.quantity(node, "losses")
        tau = rec.quantity(node, "tau")
        delays = delay.values if delay is not None else np.zeros(0)
        taus = tau.values if tau is not None else np.zeros(0)
        all_delays.append(delays)
        all_tau.append(taus)
        nodes.append(
            NodeReport(
                node_id=node,
                samples=int(y.k.size),
                duration_s=float(y.t_ns[-1] - y.t_ns[0]) / 1e9,
                delay=delay_stats(delays),
                loss_rate=_loss_rate(losses, int(y.k[0]), int(y.k[-1])),
                periods=_periods(delay, y, losses, chosen),
                tau_histogram=tau_histogram(taus),
                segments=_segments(rec, node, y, r, ts),
            )
        )
    return Report(
        files=[str(p) for p in rec.files],
        recording_id=rec.recording_ids[0] if rec.recording_ids else None,
        sample_period_s=ts,
        period_s=chosen,
        nodes=nodes,
        delay_all=delay_stats(np.concatenate(all_delays)) if all_delays else None,
        tau_histogram_all=tau_histogram(np.concatenate(all_tau)) if all_tau else {},
    )


# --- output -------------------------------------------------------------------------


def _fmt(value: float | None, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


def _delay_cells(stats: DelayStats | None, loss: float | None) -> str:
    if stats is None:
        return f"{'-':>7} {'-':>8} {'-':>8} {'-':>8} {'-':>8} {_fmt(_pct(loss), '.2f'):>7}"
    return (
        f"{stats.n:>7} {stats.max_ms:>8.2f} {stats.min_ms:>8.2f} {stats.mean_ms:>8.2f} "
        f"{stats.p99_ms:>8.2f} {_fmt(_pct(loss), '.2f'):>7}"
    )


def _pct(rate: float | None) -> float | None:
    return None if rate is None else 100.0 * rate


def format_report(report: Report) -> str:
    """The report as the text ``dpccs-analyze`` prints."""
    lines = [
        f"recording {report.recording_id} ({len(report.files)} file(s)), "
        f"Ts = {report.sample_period_s * 1e3:g} ms, {len(report.nodes)} node(s)",
        "",
        "Total delay measured by the edge (ms) and loss rate (ticks without a fresh sequence)",
        f"{'node':>6} {'delays':>7} {'max':>8} {'min':>8} {'mean':>8} {'p99':>8} {'loss %':>7}",
    ]
    for node in report.nodes:
        lines.append(f"{node.node_id:>6} {_delay_cells(node.delay, node.loss_rate)}")
    lines.append(f"{'all':>6} {_delay_cells(report.delay_all, None)}")
    if report.period_s is not None:
        lines += ["", f"By period of {report.period_s:g} s"]
        lines.append(
            f"{'node':>6} {'from s':>8} {'delays':>7} {'max':>8} {'min':>8} {'mean':>8} "
            f"{'p99':>8} {'loss %':>7}"
        )
        for node in report.nodes:
            for row in node.periods:
                cells = _delay_cells(row.delay, row.loss_rate)
                lines.append(f"{node.node_id:>6} {row.start_s:>8.1f} {cells}")
    taus = sorted(report.tau_histogram_all)
    lines += ["", "tau histogram (fresh sequences per delay in sample periods)"]
    header = " ".join(f"{'node ' + str(n.node_id):>9}" for n in report.nodes)
    lines.append(f"{'tau':>5} {header} {'all':>9}")
    for t in taus:
        cells = " ".join(f"{n.tau_histogram.get(t, 0):>9}" for n in report.nodes)
        lines.append(f"{t:>5} {cells} {report.tau_histogram_all[t]:>9}")
    lines += [
        "",
        "Control metrics per segment (from each reference change or mode switch to the next)",
        f"{'node':>6} {'k':>7} {'event':<26} {'mode':<8} {'y0':>7} {'r':>7} {'rise s':>7} "
        f"{'OS %':>6} {'settle s':>8} {'IAE':>8} {'ISE':>9} {'ess':>8}",
    ]
    for node in report.nodes:
        for seg in node.segments:
            m = seg.metrics
            lines.append(
                f"{node.node_id:>6} {seg.k:>7} {', '.join(seg.events)[:26]:<26} "
                f"{seg.mode or '-':<8} {m.y0:>7.3f} {m.target:>7.3f} {_fmt(m.rise_time_s):>7} "
                f"{_fmt(m.overshoot_pct, '.1f'):>6} {_fmt(m.settling_time_s):>8} "
                f"{m.iae:>8.4f} {m.ise:>9.5f} {m.steady_state_error:>8.4f}"
            )
    return "\n".join(lines)


def write_plots(report: Report, rec: Recording, out_dir: Path) -> list[Path]:
    """PNG figures: per node signals and delays, and the delay/tau histograms of all nodes.

    Returns
    -------
    list[Path]
        The files written.
    """
    # Imported here: matplotlib is slow to load and only --plots needs it.
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for node in report.nodes:
        fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
        for name, ax in (("y", axes[0]), ("r", axes[0]), ("u", axes[1])):
            q = rec.quantity(node.node_id, name)
            if q is not None:
                ax.plot(q.t_ns / 1e9, q.values, label=name)
        for name in ("delay/total", "delay/uplink", "delay/downlink"):
            q = rec.quantity(node.node_id, name)
            if q is not None and q.values.size:
                axes[2].plot(q.t_ns / 1e9, q.values, ".", markersize=2, label=name)
        for seg in node.segments:
            for ax in axes:
                ax.axvline(seg.t_s, color="grey", linewidth=0.5)
        axes[0].set_ylabel("m")
        axes[1].set_ylabel("u")
        axes[2].set_ylabel("delay, ms")
        axes[2].set_xlabel("time, s")
        for ax in axes:
            ax.legend(loc="upper right")
        fig.suptitle(f"node {node.node_id}")
        path = out_dir / f"node-{node.node_id}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)

    fig, (ax_d, ax_t) = plt.subplots(1, 2, figsize=(12, 4))
    for node in report.nodes:
        q = rec.quantity(node.node_id, "delay/total")
        if q is not None and q.values.size:
            ax_d.hist(q.values, bins=50, histtype="step", label=f"node {node.node_id}")
    ax_d.set_xlabel("total delay, ms")
    ax_d.set_ylabel("count")
    ax_d.legend()
    taus = sorted(report.tau_histogram_all)
    ax_t.bar(taus, [report.tau_histogram_all[t] for t in taus])
    ax_t.set_xlabel("tau (sample periods)")
    ax_t.set_ylabel("fresh sequences")
    path = out_dir / "delays.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    written.append(path)
    return written


def _jsonable(obj: Any) -> Any:
    """``asdict`` output with dict keys as strings and NaN/inf as ``null``."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``dpccs-analyze``."""
    parser = argparse.ArgumentParser(
        prog="dpccs-analyze",
        description=(
            "Read a DPCCS Rerun recording back and print, per node:\n"
            "  - the delay table: max, min, mean and 99th percentile of the total delay\n"
            "    the edge measured (ms), and the loss rate;\n"
            "  - the histogram of tau, the delay in sample periods;\n"
            "  - control metrics (rise time, overshoot, 2 % settling time, IAE, ISE,\n"
            "    steady-state error) from each reference change or mode switch to the next."
        ),
        epilog=(
            "examples:\n"
            "  dpccs-analyze run.rrd\n"
            "  dpccs-analyze run.rrd run.worker1.rrd --period 60 --plots figures/\n"
            "  dpccs-analyze run.rrd --json > run.json\n\n"
            "Record a run with the pool's --rerun-save PATH. The files of one run (same\n"
            "recording id, one per process) are merged. The loss rate counts ticks without\n"
            "a fresh sequence, so late arrivals count as losses too. docs/telemetry.md\n"
            "explains every figure."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "recordings", nargs="+", type=Path, metavar="RECORDING.rrd", help="recording file(s)"
    )
    parser.add_argument(
        "--json", action="store_true", help="print the same figures as one JSON object"
    )
    parser.add_argument("--plots", type=Path, metavar="DIR", help="also write PNG figures into DIR")
    parser.add_argument(
        "--period",
        type=float,
        metavar="SECONDS",
        help=(
            "group the delay table by periods of this length (default: whole run, or "
            f"{AUTO_PERIOD_S:g} s periods for runs longer than {AUTO_GROUP_AFTER_S:g} s; "
            "0: never group)"
        ),
    )
    parser.add_argument(
        "--sample-period",
        type=float,
        metavar="SECONDS",
        help="Ts for the control metrics (default: the one stored in the recording)",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``dpccs-analyze``; returns the exit status."""
    args = build_parser().parse_args(argv)
    missing = [p for p in args.recordings if not p.is_file()]
    if missing:
        print(f"dpccs-analyze: no such file: {', '.join(map(str, missing))}", file=sys.stderr)
        return 2
    try:
        rec = Recording(args.recordings)
        report = analyze(rec, period_s=args.period, sample_period_s=args.sample_period)
    except ValueError as exc:
        print(f"dpccs-analyze: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(_jsonable(dataclasses.asdict(report)), indent=2))
    else:
        print(format_report(report))
    if args.plots is not None:
        for path in write_plots(report, rec, args.plots):
            print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
