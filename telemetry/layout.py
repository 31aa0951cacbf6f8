"""Entity paths, timelines and the default blueprint of a DPCCS recording.

This module is the one place that names things in a recording: the sink writes
these paths, the analysis reads them, tests and ``docs/telemetry.md`` refer to
them.

Quantities that are plotted together and logged every sample share one entity
as the instances of a vector ``Scalars`` (named in the legend by a static
``SeriesLines``): Rerun's cost is mostly per chunk and per row of each entity,
so five entities per node instead of seventeen is what keeps telemetry under
5 % of a core for 100 nodes at 50 Hz (``benchmarks/telemetry_cost.py``).
:data:`QUANTITIES` maps each quantity name to its entity and instance. A value
that a sample does not carry is NaN in its row (the viewer leaves a gap).

Per node, under ``/nodes/<id>/`` (rows on both timelines ``k`` and ``time``):

==================  ======================================================  ====================
entity              instances (units)                                       rows
==================  ======================================================  ====================
``output``          ``y``, ``r`` (m)                                        every sample
``input``           ``u``, then ``u_f[0]`` … ``u_f[N-1]`` when answered     every sample
``delay``           ``total``, ``uplink``, ``cloud``, ``downlink`` (ms)     every sample
``tau``             ``tau``, ``applied_index`` (sample periods)             every sample
``timing``          ``jitter``, ``serial_rtt``, ``compute`` (ms)            every sample
``delay/offset``    cloud minus edge clock estimate (ms)                    when it changes
``losses``          cumulative ticks without a fresh sequence               first sample, changes
``skipped``         1 where the pool skipped the sample                     skipped samples
``late``            1 where the answer came too late                        late samples
``mode``            state lane: PID / DDPC / FALLBACK / HOLD / GUARD        first sample, changes
``source``          state lane: FRESH / CONTINUED / EXHAUSTED / NONE        first sample, changes
``events``          text: mode switches by the pool                         each switch
``bind``            text: created / renewed / moved / expired (time only)   each bind event
==================  ======================================================  ====================

In ``delay``: ``total`` is the total delay the edge measured (the paper's
``t_delay``), present on samples whose sequence is fresh (a new measurement);
``cloud`` is cloud receive to send of this sample's answer; ``uplink`` and
``downlink`` split the network round trip of this exchange when all four
stamps are known. ``tau`` is ``round(total / Ts)`` on the same samples;
``applied_index`` the element of the held sequence the edge applied.

Pool-wide under ``/pool/`` (``time`` only): ``nodes_served``, ``packets_in``,
``packets_out``, ``drops/<reason>``, ``worker_restarts``,
``worker_load/<worker>`` and each sink's own counters
``telemetry/<sink>/{submitted,dropped,logged}``; the static ``/pool/config``
holds the sample period.
"""

from __future__ import annotations

from collections.abc import Iterable

import rerun.blueprint as rrb

#: The sample index timeline (sequence).
TIMELINE_K = "k"
#: Pool time since the run's time origin (duration, integer ns).
TIMELINE_TIME = "time"

NODES = "/nodes"
POOL = "/pool"

# Per-node entity leaves.
OUTPUT = "output"
INPUT = "input"
DELAY = "delay"
TAU = "tau"
TIMING = "timing"
DELAY_OFFSET = "delay/offset"
LOSSES = "losses"
SKIPPED = "skipped"
LATE = "late"
MODE = "mode"
SOURCE = "source"
EVENTS = "events"
BIND = "bind"

#: Instance names of the vector entities, in instance order (``input`` adds ``u_f[i]``).
INSTANCES: dict[str, tuple[str, ...]] = {
    OUTPUT: ("y", "r"),
    INPUT: ("u",),
    DELAY: ("total", "uplink", "cloud", "downlink"),
    TAU: ("tau", "applied_index"),
    TIMING: ("jitter", "serial_rtt", "compute"),
}
#: Instance of ``input`` where ``u_f`` starts.
U_F_START = 1

#: Every per-node scalar quantity: name -> (entity leaf, instance index).
QUANTITIES: dict[str, tuple[str, int]] = {
    "y": (OUTPUT, 0),
    "r": (OUTPUT, 1),
    "u": (INPUT, 0),
    "delay/total": (DELAY, 0),
    "delay/uplink": (DELAY, 1),
    "delay/cloud": (DELAY, 2),
    "delay/downlink": (DELAY, 3),
    "tau": (TAU, 0),
    "applied_index": (TAU, 1),
    "jitter": (TIMING, 0),
    "serial_rtt": (TIMING, 1),
    "compute": (TIMING, 2),
    "delay/offset": (DELAY_OFFSET, 0),
    "losses": (LOSSES, 0),
    "skipped": (SKIPPED, 0),
    "late": (LATE, 0),
}
#: Entities with a row per sample.
DENSE_LEAVES = (OUTPUT, INPUT, DELAY, TAU, TIMING)
#: Sparse scalar entities, drawn as points.
POINT_LEAVES = (DELAY_OFFSET, LOSSES, SKIPPED, LATE)
#: Entities holding ``StateChange`` (logged on change only).
STATE_LEAVES = (MODE, SOURCE)
#: Entities holding ``TextLog``.
TEXT_LEAVES = (EVENTS, BIND)

POOL_NODES_SERVED = f"{POOL}/nodes_served"
POOL_PACKETS_IN = f"{POOL}/packets_in"
POOL_PACKETS_OUT = f"{POOL}/packets_out"
POOL_WORKER_RESTARTS = f"{POOL}/worker_restarts"
POOL_CONFIG = f"{POOL}/config"


def node_path(node_id: int, leaf: str = "") -> str:
    """Entity path of ``leaf`` under node ``node_id`` (the node's root if empty)."""
    return f"{NODES}/{node_id}/{leaf}" if leaf else f"{NODES}/{node_id}"


def pool_drop_path(reason: str) -> str:
    """Entity path of the cumulative drop counter for ``reason``."""
    return f"{POOL}/drops/{reason}"


def pool_worker_load_path(worker: int) -> str:
    """Entity path of worker ``worker``'s load (0..1)."""
    return f"{POOL}/worker_load/{worker}"


def telemetry_stat_path(sink_name: str, stat: str) -> str:
    """Entity path of a sink's own counter (``submitted``, ``dropped``, ``logged``)."""
    return f"{POOL}/telemetry/{sink_name}/{stat}"


def parse_node_path(path: str) -> tuple[int, str] | None:
    """Split ``/nodes/<id>/<leaf>`` into ``(id, leaf)``; ``None`` for other paths."""
    parts = path.strip("/").split("/", 2)
    if len(parts) != 3 or parts[0] != NODES.strip("/") or not parts[1].isdigit():
        return None
    return int(parts[1]), parts[2]


def _node_tab(node_id: int) -> rrb.Container:
    def view(name: str, *leaves: str) -> rrb.TimeSeriesView:
        paths = [node_path(node_id, leaf) for leaf in leaves]
        return rrb.TimeSeriesView(name=name, origin=node_path(node_id), contents=paths)

    return rrb.Vertical(
        view("y and r (m)", OUTPUT),
        view("u and predicted u_f", INPUT),
        view("delays (ms)", DELAY),
        rrb.Horizontal(
            view("tau and applied element", TAU),
            view("edge jitter, serial round trip, compute (ms)", TIMING),
        ),
        rrb.Horizontal(
            view("losses, skipped, late", LOSSES, SKIPPED, LATE),
            view("clock offset estimate (ms)", DELAY_OFFSET),
        ),
        rrb.StateTimelineView(
            name="mode and source",
            origin=node_path(node_id),
            contents=[node_path(node_id, MODE), node_path(node_id, SOURCE)],
        ),
        rrb.TextLogView(
            name="events",
            origin=node_path(node_id),
            contents=[node_path(node_id, EVENTS), node_path(node_id, BIND)],
        ),
        row_shares=[3, 2, 3, 2, 2, 1, 2],
        name=f"node {node_id}",
    )


def _pool_tab(node_ids: list[int]) -> rrb.Container:
    return rrb.Vertical(
        rrb.Horizontal(
            rrb.TimeSeriesView(name="nodes served", origin=POOL_NODES_SERVED),
            rrb.TimeSeriesView(
                name="packets", origin=POOL, contents=[POOL_PACKETS_IN, POOL_PACKETS_OUT]
            ),
        ),
        rrb.Horizontal(
            rrb.TimeSeriesView(name="drops by reason", origin=f"{POOL}/drops"),
            rrb.TimeSeriesView(name="worker restarts", origin=POOL_WORKER_RESTARTS),
        ),
        rrb.Horizontal(
            rrb.TimeSeriesView(name="worker load", origin=f"{POOL}/worker_load"),
            rrb.TimeSeriesView(name="telemetry counters", origin=f"{POOL}/telemetry"),
        ),
        # Each node's path by name: a query expression's only wildcard is a trailing
        # "/**" (a "/nodes/*/delay" matches nothing), and "/nodes/**" would add the
        # other per-node entities.
        rrb.TimeSeriesView(
            name="delays, all nodes (ms)",
            origin=NODES,
            contents=[node_path(n, DELAY) for n in node_ids],
        ),
        name="pool",
    )


def default_blueprint(node_ids: Iterable[int]) -> rrb.Blueprint:
    """The layout a person sees first: a pool overview tab, then one tab per node.

    Parameters
    ----------
    node_ids
        The nodes to give a tab, in order.

    Returns
    -------
    rerun.blueprint.Blueprint
        Tabs ``pool``, ``node <id>`` …; the time panel follows the newest data
        on the ``time`` timeline.
    """
    ids = list(node_ids)
    tabs = [_pool_tab(ids), *(_node_tab(n) for n in ids)]
    return rrb.Blueprint(
        rrb.Tabs(*tabs), rrb.TimePanel(timeline=TIMELINE_TIME, play_state="following")
    )
