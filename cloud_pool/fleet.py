"""The controllers of one worker process: Algorithm 2 for many nodes, stepped in batches.

Per node, Algorithm 2's decisions (PID bootstrap while the window fills, the excitation
check, the bumpless blend into DDPC, lost samples filled or the bootstrap restarted, resume)
are its :class:`~cloud_pool.switching.SwitchPolicy`'s; the fleet holds the numerics and
calls the policy (a test holds the fleet to an independent per-node implementation kept in
``tests/switching_oracle.py``). The PID is not tracked sample by sample while DDPC runs
(that would cost every node every step); when DDPC hands back (``set_mode`` PID, a
numerical failure) the PID takes over from the input applied last. The DDPC data of every
node sharing ``(N, j, lambda, mu, ridge)`` live in one
:class:`~cloud_pool.ddpc.batched.BatchedDdpc`, so a worker pushes the samples of all due
nodes in one vectorised call and computes all their DDPC sequences in another, instead of
paying ~100 µs of per-call overhead per node.

Two more things a pool needs that a single controller does not:

* **Skipped samples.** When a worker falls behind it receives several samples of a node
  at once. All of them go into the window (the Hankel matrices need consecutive samples)
  but only the newest is answered; the others are counted as skipped. The PID's ``dt`` is
  then the time since the sample it last answered.
* **Resume.** A node that falls silent for longer than ``max_gap`` samples (its edge lost
  the network, or its bind expired and it came back) cannot continue on its window: the
  samples on both sides of the gap are not one trajectory. A bootstrap would put it back
  on PID for ``2N + j`` samples. Instead, if it was in DDPC, the predictor ``(Lw, Lu)`` of
  its last full window is kept (:attr:`SwitchPolicy.kept <cloud_pool.switching.SwitchPolicy.kept>`)
  while a fresh window fills, and the node is controlled by DDPC on it again at once: the
  past vector ``w_p`` is bridged across the gap with the inputs the edge applied (its
  samples carry the last 8) or walked along from the last sequence, and interpolated
  outputs (:meth:`Fleet._bridged_past`); once the window is full it continues on the live
  one. When an input of the last ``N - 1`` ticks is unknown (the edge ran its own fallback
  past the sequence's end), a PID bridges ``N`` new samples instead, taking over with the
  plant's velocity across the gap (:func:`~cloud_pool.switching.take_over`), as the
  bootstrap PID does after a restart.
  ``silent_node_retention_s`` in the front bounds how long a silent node's data are kept
  for this.
* **Restore.** :meth:`Fleet.configure` can rebuild a node from a history of samples (the
  front's copy after a worker crash, or after a parameter change that moves the node to
  another batch): the window is refilled and, if it is full and the node was in DDPC, the
  node resumes DDPC at once, without a new bootstrap or blend. Gaps in the history of up
  to the node's ``max_gap`` samples are interpolated linearly (the sequences sent then are gone with
  the dead worker); a longer gap starts the window after it.

The pool serves single-input single-output plants (:class:`common.config.NodeConfig`
has one pair of input limits), so the fleet is SISO. Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from cloud_pool.ddpc.batched import BatchedDdpc
from cloud_pool.ddpc.control import control_law
from cloud_pool.ddpc.prefilter import OutputPrefilter
from cloud_pool.ipc import (
    Configure,
    Event,
    EventKind,
    HistoryRow,
    NodeParams,
    SampleRecord,
)
from cloud_pool.round_trip import COMMITTED_QUANTILE, COMMITTED_WINDOW, TickQuantile
from cloud_pool.switching import GapAction, SwitchParams, SwitchPolicy, prbs, prbs_rows, take_over
from common.pid import Pid, PidParams
from common.protocol import Mode

#: Smallest batch of slots allocated at once (later nodes of the group fill it).
MIN_BLOCK = 16

_NOTHING: list[float] = []  # no committed inputs (shared: never mutated)

GroupKey = tuple[int, int, float, float, float, int]  # N, j, lambda, mu, ridge, gate max age


class Answer(NamedTuple):
    """The fleet's answer to the newest sample of one node."""

    node_id: int
    sample: SampleRecord
    mode: Mode
    values: tuple[float, ...]  # element i for tick k + 1 + i
    skipped: int  # older samples of this node pushed as data but not answered
    collected: int  # samples in the node's window


@dataclass(slots=True)
class _Block:
    """One :class:`BatchedDdpc` and its free slots."""

    ddpc: BatchedDdpc
    free: list[int]


class _Node:
    """One node's state outside the batched arrays."""

    __slots__ = (
        "answered_k",
        "block",
        "count",
        "dt",
        "last_k",
        "last_u",
        "last_y",
        "last_yf",
        "node_id",
        "params",
        "pid",
        "policy",
        "prefilter",
        "recent",
        "reference",
        "round_trips",
        "sent",
        "sent_k",
        "slot",
        "window",
    )

    def __init__(self, node_id: int, params: NodeParams, block: _Block, slot: int) -> None:
        self.node_id = node_id
        self.params = params
        self.block = block
        self.slot = slot
        self.window = params.window
        self.dt = params.sample_period_ns / 1e9
        self.reference = params.reference
        self.policy = SwitchPolicy(node_id, SwitchParams.of(params), auto_switch=params.auto_switch)
        self.pid = Pid(
            PidParams(
                params.pid_kp,
                params.pid_ki,
                params.pid_kd,
                params.pid_derivative_filter_n,
                params.u_min,
                params.u_max,
            )
        )
        self.recent: deque[tuple[float, float]] = deque(maxlen=params.horizon)
        self.prefilter = (
            OutputPrefilter(params.prefilter_hz, self.dt) if params.prefilter_hz > 0 else None
        )
        #: Delay-aware: the recent round trips in whole periods (the committed count's source).
        self.round_trips = (
            TickQuantile(COMMITTED_WINDOW, params.horizon - 1) if params.delay_aware else None
        )
        self.restart()

    def restart(self) -> None:
        """Empty window, PID mode (the caller resets the slot and the PID's state)."""
        self.policy.restart()
        self.recent.clear()
        if self.prefilter is not None:
            self.prefilter.reset()
        self.count = 0
        self.last_k: int | None = None
        self.last_u = 0.0
        self.last_y = 0.0
        self.last_yf = 0.0  # last_y through the prefilter: what the PID and the window see
        self.answered_k: int | None = None
        self.sent: tuple[float, ...] | None = None
        self.sent_k = -1

    def row(self, u: float, y: float) -> tuple[float, float]:
        """The window's row of a sample: ``y`` through the node's prefilter, if any."""
        return (u, y) if self.prefilter is None else (u, self.prefilter.step(y))

    def elapsed(self, k: int) -> float:
        """Seconds since the sample last answered (the PID's ``dt``)."""
        if self.answered_k is None or k <= self.answered_k:
            return self.dt
        return (k - self.answered_k) * self.dt

    def sent_value(self, tick: int) -> float | None:
        """What the last sequence sent said for ``tick`` (its last element past its end)."""
        if self.sent is None:
            return None
        index = tick - self.sent_k - 1
        if index < 0:
            return None
        return self.sent[min(index, len(self.sent) - 1)]

    def gap_inputs(self, rec: SampleRecord, first: int) -> list[float | None]:
        """The inputs of the lost ticks ``first .. rec.k - 1``, best known first.

        What the edge says it applied (``rec.applied``, the last few ticks) is the input;
        before that, what the last sequence sent planned for the tick (the edge walks along
        it through losses) while the tick is within it; else None (the edge's own fallback
        ran then, past the sequence's end).
        """
        out: list[float | None] = []
        sent, applied = self.sent, rec.applied
        for tick in range(first, rec.k):
            back = rec.k - 1 - tick
            if back < len(applied):
                out.append(applied[back])
            elif sent is not None and 0 <= tick - self.sent_k - 1 < len(sent):
                out.append(sent[tick - self.sent_k - 1])
            else:
                out.append(None)
        return out


def group_key(params: NodeParams) -> GroupKey:
    """Nodes with equal keys share one batch (``BatchedDdpc`` has one shape and one cost)."""
    return (
        params.horizon,
        params.columns,
        params.lam,
        params.increment_penalty,
        params.ridge,
        params.gate_max_age,
    )


def clean_history(
    rows: Sequence[HistoryRow], window: int, max_gap: int
) -> list[tuple[float, float]]:
    """The ``(u, y)`` samples to load from a front's history.

    Sorted by ``k`` with duplicates removed; gaps of up to ``max_gap`` samples
    interpolated linearly in ``u`` and ``y``; everything before a longer gap
    dropped (it no longer describes the same trajectory); then the newest
    ``window``. Non-finite rows are skipped like lost samples.
    """
    by_k: dict[int, HistoryRow] = {}
    for row in rows:
        if math.isfinite(row.u) and math.isfinite(row.y):
            by_k[row.k] = row
    out: list[tuple[float, float]] = []
    prev: HistoryRow | None = None
    for k in sorted(by_k):
        row = by_k[k]
        if prev is not None:
            missing = k - prev.k - 1
            if missing > max_gap:
                out.clear()
            else:
                for i in range(1, missing + 1):
                    w = i / (missing + 1)
                    out.append(((1 - w) * prev.u + w * row.u, (1 - w) * prev.y + w * row.y))
        out.append((row.u, row.y))
        prev = row
    return out[-window:]


class Fleet:
    """Every node hosted by one worker process.

    Notes
    -----
    Call order per worker cycle: commands first (:meth:`configure`,
    :meth:`set_reference`, :meth:`set_mode`, :meth:`forget`), then
    :meth:`step` with every sample that arrived. Each returns the
    :class:`~cloud_pool.ipc.Event` records the front should see.
    """

    def __init__(self) -> None:
        self._nodes: dict[int, _Node] = {}
        self._blocks: dict[GroupKey, list[_Block]] = {}
        #: Samples dropped for being older than the node's newest (duplicates, reordering).
        self.stale = 0
        #: Samples of nodes this fleet does not host.
        self.unknown = 0

    def mode(self, node_id: int) -> Mode:
        """The mode a node's next answer will be computed in (DDPC from the switch on)."""
        return self._nodes[node_id].policy.mode

    def collected(self, node_id: int) -> int:
        """Samples in a node's window."""
        return self._nodes[node_id].count

    # --- commands --------------------------------------------------------------------

    def configure(self, commands: Sequence[Configure]) -> list[Event]:
        """Create or rebuild nodes, loading their histories in batched pushes."""
        events: list[Event] = []
        for cmd in commands:
            self._remove(cmd.node_id)
        wanted: dict[GroupKey, list[Configure]] = {}
        for cmd in commands:
            wanted.setdefault(group_key(cmd.params), []).append(cmd)
        loads: list[
            tuple[_Node, list[tuple[float, float]], list[tuple[float, float]], Configure]
        ] = []
        for key, cmds in wanted.items():
            slots = self._allocate(key, cmds[0].params, len(cmds))
            for cmd, (block, slot) in zip(cmds, slots, strict=True):
                node = _Node(cmd.node_id, cmd.params, block, slot)
                self._nodes[cmd.node_id] = node
                rows = clean_history(cmd.history, node.window, node.policy.params.max_gap)
                # The window's rows go through the node's prefilter, in time order.
                loads.append((node, rows, [node.row(u, y) for u, y in rows], cmd))
        self._load([(node, window_rows) for node, _, window_rows, _ in loads])
        for node, rows, window_rows, cmd in loads:
            if not cmd.history:
                continue
            node.count = len(rows)
            node.last_k = max(row.k for row in cmd.history)
            node.answered_k = node.last_k
            if rows:
                node.last_u, node.last_y = rows[-1]
                node.last_yf = window_rows[-1][1]
                node.pid.track(node.last_u, node.reference, node.last_yf)
            # The edge was in DDPC: resume it at once, no new blend.
            node.policy.restore(cmd.mode, window_full=node.count == node.window)
            events.append(
                Event(node.node_id, node.last_k, EventKind.RESTORED, self.mode(node.node_id),
                      float(len(rows)))
            )  # fmt: skip
        return events

    def set_reference(self, node_id: int, reference: float) -> list[Event]:
        """New reference of one node."""
        node = self._nodes.get(node_id)
        if node is None:
            return [self._unknown(node_id)]
        node.reference = reference
        return []

    def set_mode(self, node_id: int, mode: Mode) -> list[Event]:
        """By hand: PID holds PID (no automatic switch); DDPC switches when ready."""
        node = self._nodes.get(node_id)
        if node is None:
            return [self._unknown(node_id)]
        k = 0 if node.last_k is None else max(node.last_k, 0)
        policy = node.policy
        events = policy.request(
            k,
            mode,
            samples=node.count,
            needed=node.window,
            check=lambda: node.block.ddpc.excitation(
                node.slot, min_innovation=policy.params.min_innovation
            ),
        )
        if mode is Mode.PID and events:
            # Out of DDPC: the PID takes over from the input applied last (it was not
            # tracked sample by sample while DDPC ran: that would cost every node every step).
            node.pid.track(node.last_u, node.reference, node.last_yf)
        return events

    def forget(self, node_id: int) -> list[Event]:
        """Drop a node's data (kept parameters): its next sample starts a bootstrap."""
        node = self._nodes.get(node_id)
        if node is None:
            return [self._unknown(node_id)]
        u_last = node.last_u
        self._reset(node)
        node.pid.reset_to(u_last)
        return []

    # --- the loop --------------------------------------------------------------------

    def step(self, samples: Sequence[SampleRecord]) -> tuple[list[Answer], list[Event]]:
        """Push every sample's data; answer the newest sample of each node.

        Parameters
        ----------
        samples
            In arrival order; several per node when the worker fell behind.

        Returns
        -------
        answers, events
            One answer per node that had a fresh sample, and what happened.
        """
        events: list[Event] = []
        per_node: dict[int, list[SampleRecord]] = {}
        for rec in samples:
            per_node.setdefault(rec.node_id, []).append(rec)
        pushes: dict[int, tuple[_Block, list[tuple[int, list[tuple[float, float]]]]]] = {}
        due: list[tuple[_Node, SampleRecord, int]] = []
        for node_id, recs in per_node.items():
            node = self._nodes.get(node_id)
            if node is None:
                self.unknown += len(recs)
                events.append(self._unknown(node_id))
                continue
            rows, newest, used = self._admit(node, recs, events)
            if newest is None:
                continue
            node.recent.extend(rows)
            if rows:
                entry = pushes.setdefault(id(node.block), (node.block, []))
                entry[1].append((node.slot, rows))
                node.count = min(node.count + len(rows), node.window)
            due.append((node, newest, used - 1))
        for block, entries in pushes.values():
            self._push(block, entries)
        return self._answer(due, events), events

    # --- internals -------------------------------------------------------------------

    def _admit(
        self, node: _Node, recs: list[SampleRecord], events: list[Event]
    ) -> tuple[list[tuple[float, float]], SampleRecord | None, int]:
        """The rows to push for a node's new samples (gaps filled), its newest, how many."""
        if len(recs) > 1:
            recs.sort(key=lambda r: r.k)
        rows: list[tuple[float, float]] = []
        newest: SampleRecord | None = None
        used = 0
        for rec in recs:
            if node.last_k is not None and rec.k <= node.last_k:
                self.stale += 1
                continue
            if not (math.isfinite(rec.u) and math.isfinite(rec.y)):
                events.append(Event(node.node_id, rec.k, EventKind.REJECTED, node.policy.mode, 0.0))
                continue
            if node.round_trips is not None and rec.delay_ns >= 0:
                node.round_trips.add(rec.delay_ns // node.params.sample_period_ns)
            if node.last_k is not None and rec.k > node.last_k + 1:
                missing = rec.k - node.last_k - 1
                action = node.policy.gap(missing, can_fill=node.sent is not None)
                if action is GapAction.FILL:
                    inputs = node.gap_inputs(rec, node.last_k + 1)
                    for i, u in enumerate(inputs, 1):
                        if u is None:
                            u = node.sent_value(node.last_k + i)
                        w = i / (missing + 1)
                        rows.append(node.row(node.last_u if u is None else u,
                                             (1 - w) * node.last_y + w * rec.y))  # fmt: skip
                    events.append(node.policy.filled(rec.k, missing))
                else:
                    # Too long to describe one trajectory: collect a fresh window, keeping the
                    # last predictor to resume DDPC on (at once if the gap's inputs are known,
                    # else once N new samples exist; the PID takes over bumplessly meanwhile).
                    kept = node.policy.kept
                    if action is GapAction.SNAPSHOT:
                        kept = self._predictor(node)
                    past = self._bridged_past(node, rows, rec) if kept is not None else None
                    rows.clear()
                    y_before = node.last_y
                    # The gated store's columns are whole trajectories: they survive the gap.
                    self._reset(node, keep_data=True)
                    take_over(node.pid, node.reference, y_before, (rec.u, rec.y),
                              missing + 1, node.dt)  # fmt: skip
                    events.append(node.policy.restarted(rec.k, missing, kept))
                    if past is not None:
                        # Resume on the kept predictor at once: w_p from the gap's inputs.
                        node.recent.extend(past)
            row = node.row(rec.u, rec.y)
            rows.append(row)
            node.last_k, node.last_u, node.last_y, node.last_yf = rec.k, rec.u, rec.y, row[1]
            newest = rec
            used += 1
        return rows, newest, used

    @staticmethod
    def _bridged_past(
        node: _Node, rows: list[tuple[float, float]], rec: SampleRecord
    ) -> list[tuple[float, float]] | None:
        """The ``N - 1`` samples before ``rec`` across a long gap, for a past vector ``w_p``.

        Built only when every input in them is known (:meth:`_Node.gap_inputs`): the edge
        applied them or walked along the last sequence. The outputs in the gap are
        interpolated between the samples around it; they leave ``w_p`` within ``N`` samples.
        None when an input is unknown (the edge's own fallback ran): then the PID bridges
        until ``N`` new samples exist.
        """
        last_k = node.last_k
        assert last_k is not None
        n = node.params.horizon - 1
        first = max(last_k + 1, rec.k - n)
        bridge: list[tuple[float, float]] = []
        slope = (rec.y - node.last_y) / (rec.k - last_k)
        for tick, u in enumerate(node.gap_inputs(rec, first), first):
            if u is None:
                return None
            bridge.append((u, node.last_y + slope * (tick - last_k)))
        need = n - len(bridge)
        before = [*node.recent, *rows][-need:] if need > 0 else []
        if len(before) < need:
            return None  # too few samples before the gap
        return before + bridge

    @staticmethod
    def _push(block: _Block, entries: list[tuple[int, list[tuple[float, float]]]]) -> None:
        """Push rows into a block, one vectorised call per round (round r: each node's r-th)."""
        depth = max(len(rows) for _, rows in entries)
        for r in range(depth):
            part = entries if depth == 1 else [e for e in entries if len(e[1]) > r]
            slots = np.fromiter((slot for slot, _ in part), dtype=np.intp, count=len(part))
            # Rows are [y, u], as BatchedDdpc stores them. The fleet's slots are distinct and
            # its rows finite (admitted, interpolated or cleaned), so the unchecked push is
            # safe; the one finiteness check left costs one call.
            sample = np.array([(rows[r][1], rows[r][0]) for _, rows in part], dtype=np.float64)
            if np.isfinite(sample).all():
                block.ddpc.push_unchecked(slots, sample)
            else:
                block.ddpc.push(sample[:, 1], sample[:, 0], slots)

    def _load(self, loads: list[tuple[_Node, list[tuple[float, float]]]]) -> None:
        by_block: dict[int, tuple[_Block, list[tuple[int, list[tuple[float, float]]]]]] = {}
        for node, rows in loads:
            if rows:
                by_block.setdefault(id(node.block), (node.block, []))[1].append((node.slot, rows))
        for block, entries in by_block.values():
            self._push(block, entries)

    def _answer(
        self, due: list[tuple[_Node, SampleRecord, int]], events: list[Event]
    ) -> list[Answer]:
        answers: list[Answer] = []
        ddpc: dict[int, tuple[_Block, list[tuple[_Node, SampleRecord, int]]]] = {}
        for item in due:
            node, rec, _ = item
            policy = node.policy
            full = node.count == node.window
            if policy.kept is not None:
                if not full:
                    answers.append(self._resume_answer(node, rec, item[2], events))
                    continue
                policy.refilled()  # a full fresh window: DDPC goes on, live
            if policy.check_due(rec.k, window_full=full):
                report = node.block.ddpc.excitation(
                    node.slot, min_innovation=policy.params.min_innovation
                )
                events.append(policy.checked(rec.k, report))
            if policy.mode is Mode.PID:
                answers.append(self._pid_answer(node, rec, item[2]))
            else:
                ddpc.setdefault(id(node.block), (node.block, []))[1].append(item)
        for block, items in ddpc.values():
            answers.extend(self._ddpc_answers(block, items, events))
        return answers

    @staticmethod
    def _dithered(node: _Node, k: int, values: Sequence[float], amplitude: float) -> list[float]:
        """``values`` (element i for tick k + 1 + i) plus the node's PRBS, within the limits."""
        p = node.params
        return [
            min(max(v + amplitude * prbs(k + 1 + i, node.node_id), p.u_min), p.u_max)
            for i, v in enumerate(values)
        ]

    def _pid_answer(self, node: _Node, rec: SampleRecord, skipped: int) -> Answer:
        p = node.params
        u = node.pid.update(node.reference, node.last_yf, node.elapsed(rec.k))
        if p.dither > 0.0:
            values = tuple(self._dithered(node, rec.k, (u,) * p.horizon, p.dither))
        else:
            values = (u,) * p.horizon
        return self._sent(node, rec, Mode.PID, values, skipped)

    def _predictor(self, node: _Node) -> tuple[np.ndarray, np.ndarray] | None:
        """``(Lw, Lu)`` of a node in DDPC on a full window, None otherwise (or if singular)."""
        if node.policy.mode is not Mode.DDPC or node.count < node.window:
            return None
        try:
            lw, lu = node.block.ddpc.predictor(node.slot)
        except (ArithmeticError, ValueError, RuntimeError, np.linalg.LinAlgError):
            return None
        return lw, lu

    def _resume_answer(
        self, node: _Node, rec: SampleRecord, skipped: int, events: list[Event]
    ) -> Answer:
        """While a fresh window fills after a long gap: PID, then DDPC on the kept predictor."""
        p = node.params
        assert node.policy.kept is not None
        if len(node.recent) < p.horizon:
            return self._pid_answer(node, rec, skipped)
        lw, lu = node.policy.kept
        w_p = np.array([y for _, y in node.recent] + [u for u, _ in node.recent])
        committed = self._committed(node, rec)
        try:
            seq = control_law(
                lu,
                lw @ w_p,
                np.full(p.horizon, node.reference),
                lam=p.lam,
                increment_penalty=p.increment_penalty,
                u_last=[rec.u],
                committed=np.array(committed)[:, None] if committed else None,
            )[:, 0]
        except (ArithmeticError, ValueError, np.linalg.LinAlgError):
            # Back to PID until the fresh window is full and passes the switch check.
            events.append(node.policy.failed(rec.k))
            node.recent.clear()
            node.pid.track(rec.u, node.reference, node.last_yf)
            return self._pid_answer(node, rec, skipped)
        events.extend(node.policy.resumed(rec.k))
        values = np.clip(seq, p.u_min, p.u_max).tolist()
        if p.ddpc_dither > 0.0:
            values = self._dithered(node, rec.k, values, p.ddpc_dither)
        if committed:
            # Committed inputs go back exactly as sent (their dither is already in them).
            values[: len(committed)] = committed
        return self._sent(node, rec, Mode.DDPC, tuple(values), skipped)

    def _sent(
        self, node: _Node, rec: SampleRecord, mode: Mode, values: tuple[float, ...], skipped: int
    ) -> Answer:
        node.sent, node.sent_k, node.answered_k = values, rec.k, rec.k
        return Answer(node.node_id, rec, mode, values, skipped, node.count)

    def _committed(self, node: _Node, rec: SampleRecord) -> list[float]:
        """Delay-aware DDPC: inputs the edge applies at k+1 .. k+d before this answer lands.

        ``d``: a high quantile of the node's recent round trips in whole periods
        (:mod:`cloud_pool.round_trip`), not the last one: under jitter the last one is often
        short, and the edge then applies inputs that were planned as free.
        """
        trips = node.round_trips
        if trips is None or not len(trips) or node.sent is None:
            return []
        d = trips.quantile(COMMITTED_QUANTILE)
        out: list[float] = []
        for t in range(rec.k + 1, rec.k + 1 + d):
            index = t - node.sent_k - 1
            if not 0 <= index < len(node.sent):
                break
            out.append(node.sent[index])
        return out

    def _ddpc_answers(
        self, block: _Block, items: list[tuple[_Node, SampleRecord, int]], events: list[Event]
    ) -> list[Answer]:
        committed = [
            self._committed(node, rec) if node.params.delay_aware else _NOTHING
            for node, rec, _ in items
        ]
        try:
            seqs = self._compute(block, items, committed)
        except (ArithmeticError, ValueError, RuntimeError, np.linalg.LinAlgError):
            # One bad window must not take the batch down: retry one by one and
            # restart the bootstrap of whichever node still fails.
            seqs = np.empty((len(items), items[0][0].params.horizon))
            for i, item in enumerate(items):
                try:
                    seqs[i] = self._compute(block, [item], [committed[i]])[0]
                except (ArithmeticError, ValueError, RuntimeError, np.linalg.LinAlgError):
                    node, rec, _ = item
                    self._reset(node)
                    node.pid.track(rec.u, node.reference, node.last_yf)
                    events.append(node.policy.failed(rec.k))
                    seqs[i] = 0.0
        count = len(items)
        # Columns u_min, u_max, dither amplitude: one array, not three (a call costs µs).
        per_node = np.array(
            [(n.params.u_min, n.params.u_max, n.params.ddpc_dither) for n, _, _ in items]
        )
        lo, hi, amplitude = per_node[:, 0:1], per_node[:, 1:2], per_node[:, 2]
        # np.clip's Python wrapper costs more than the two ufuncs it runs.
        clipped = np.minimum(np.maximum(seqs, lo), hi)
        dither: np.ndarray | None = None
        if amplitude.any():
            # Element i is for tick k + 1 + i: every sequence agrees on a tick's dither.
            first = np.fromiter((rec.k + 1 for _, rec, _ in items), np.intp, count)
            seeds = np.fromiter((node.node_id for node, _, _ in items), np.intp, count)
            dither = amplitude[:, None] * prbs_rows(first, seeds, seqs.shape[1])
            rows: list[list[float]] = np.minimum(np.maximum(clipped + dither, lo), hi).tolist()
        else:
            rows = clipped.tolist()
        answers: list[Answer] = []
        for i, (node, rec, skipped) in enumerate(items):
            if node.policy.mode is Mode.PID:  # failed above
                answers.append(self._pid_answer(node, rec, skipped))
                continue
            values = rows[i]
            weights = node.policy.blend_weights(len(values))
            if weights is not None:
                # Both ends are inside the limits, so every blend of them is too; the
                # dither goes on top of the blend.
                pid_u = node.pid.update(node.reference, node.last_yf, node.elapsed(rec.k))
                values = [
                    w * v + (1.0 - w) * pid_u
                    for w, v in zip(weights, clipped[i].tolist(), strict=True)
                ]
                if dither is not None:
                    values = np.clip(np.array(values) + dither[i], lo[i], hi[i]).tolist()
            fixed = committed[i]
            if fixed:
                # Committed inputs go back exactly as sent (their dither is already in them).
                values[: len(fixed)] = fixed
            answers.append(self._sent(node, rec, Mode.DDPC, tuple(values), skipped))
        return answers

    @staticmethod
    def _compute(
        block: _Block,
        items: list[tuple[_Node, SampleRecord, int]],
        committed: list[list[float]],
    ) -> np.ndarray:
        # Every item is a distinct node of this block with a full window, its reference and
        # committed inputs finite (set_reference and the sent sequences are), so the checks
        # of BatchedDdpc.compute would only cost time here.
        count = len(items)
        horizon = items[0][0].params.horizon
        slots = np.fromiter((node.slot for node, _, _ in items), dtype=np.intp, count=count)
        r_f = np.array([[node.reference] * horizon for node, _, _ in items], dtype=np.float64)
        depth = max(len(c) for c in committed)
        if depth == 0:
            out = block.ddpc.compute_unchecked(slots, r_f)
        else:
            fixed = np.zeros((count, depth, 1))
            for i, c in enumerate(committed):
                fixed[i, : len(c), 0] = c
            n_fixed = np.fromiter((len(c) for c in committed), dtype=np.intp, count=count)
            out = block.ddpc.compute_unchecked(slots, r_f, fixed, n_fixed)
        seqs: np.ndarray = out[:, :, 0]
        return seqs

    def _reset(self, node: _Node, *, keep_data: bool = False) -> None:
        node.block.ddpc.reset(np.array([node.slot], dtype=np.intp), keep_data=keep_data)
        node.restart()

    def _remove(self, node_id: int) -> None:
        node = self._nodes.pop(node_id, None)
        if node is not None:
            node.block.ddpc.reset(np.array([node.slot], dtype=np.intp))
            node.block.free.append(node.slot)

    def _allocate(self, key: GroupKey, params: NodeParams, count: int) -> list[tuple[_Block, int]]:
        blocks = self._blocks.setdefault(key, [])
        out: list[tuple[_Block, int]] = []
        for block in blocks:
            while block.free and len(out) < count:
                out.append((block, block.free.pop()))
        missing = count - len(out)
        if missing:
            size = max(MIN_BLOCK, 1 << (missing - 1).bit_length())
            ddpc = BatchedDdpc(
                size,
                params.horizon,
                params.columns,
                lam=params.lam,
                increment_penalty=params.increment_penalty,
                ridge=params.ridge,
                gate_max_age=params.gate_max_age or None,
            )
            block = _Block(ddpc, list(range(size - 1, -1, -1)))
            blocks.append(block)
            out.extend((block, block.free.pop()) for _ in range(missing))
        return out

    def _unknown(self, node_id: int) -> Event:
        return Event(node_id, 0, EventKind.UNKNOWN_NODE, Mode.PID, 0.0)
