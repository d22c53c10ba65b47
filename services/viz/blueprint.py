"""Where the viz records each thing (entity paths) and how the viewer lays them out.

Pure data: no zenoh, no recording stream. :class:`services.viz.recording.Recorder` logs to these
paths; :func:`default_blueprint` is the layout it sends with every recording.

Entity paths
------------
Top-down world view (world frame of :mod:`services.common.contract`, metres; highway-env's
``y`` grows downwards, as in a rerun 2-D view, so the picture matches highway-env's own)::

    world/lanes/centerlines   LineStrips2D   one strip per lane centreline
    world/lanes/edges         LineStrips2D   both edges of each lane (centreline ± width/2)
    world/agents              LineStrips2D   one closed 4-corner outline per agent, label = id
    world/ego                 LineStrips2D   the ego's outline (red once crashed)
    world/target              Points2D       the navigation target
    world/plan/candidates     LineStrips2D   every candidate, ego frame → world frame,
                                             coloured by C_total (green low → red high,
                                             normalised per cycle), label = "#i C_total"
    world/plan/selected       LineStrips2D   the selected candidate, wider, drawn on top
    world/plan/waypoints      Points2D       the selected candidate's waypoints

Boxes are outlines because ``Boxes2D`` has no rotation in rerun 0.41 (only ``Boxes3D`` does).
Each trajectory starts at the ego's position (the ego-frame origin) before its waypoints.

Time series (``Scalars``), one entity per series::

    metrics/weights/<w_name>    scorer weights in force for the plan (w_coll, w_dev, …)
    metrics/cost/<term>         the selected candidate's costs (c_coll, …, C_total)
    metrics/speed_mps           ego speed (scene)
    metrics/cycle_latency_ms    planner cycle latency (plan)
    metrics/style               style the planner applied: +1 aggressive, −1 conservative,
                                0 base weights
    metrics/vlm_latency_s       style backend request latency (decision)

Other::

    camera          EncodedImage   the sim's JPEG camera frame
    style/log       TextLog        every style decision: question, answer, decision,
                                   accepted or the rejection reason (WARN when rejected)
    style/current   TextDocument   the latest decision as Markdown
    episode/log     TextLog        crash / off-road onsets and the end-of-episode summary

:func:`default_blueprint` lays these out: the world view large on the left; camera, weights,
costs and the text log on the right; speed and latency under the world view.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import rerun.blueprint as rrb

# Entity paths (documented in the module docstring).
LANE_CENTERLINES = "world/lanes/centerlines"
LANE_EDGES = "world/lanes/edges"
AGENTS = "world/agents"
EGO = "world/ego"
TARGET = "world/target"
CANDIDATES = "world/plan/candidates"
SELECTED = "world/plan/selected"
WAYPOINTS = "world/plan/waypoints"
CAMERA = "camera"
WEIGHTS_PREFIX = "metrics/weights"
COST_PREFIX = "metrics/cost"
SPEED = "metrics/speed_mps"
CYCLE_LATENCY = "metrics/cycle_latency_ms"
STYLE_SCALAR = "metrics/style"
VLM_LATENCY = "metrics/vlm_latency_s"
STYLE_LOG = "style/log"
STYLE_CURRENT = "style/current"
EPISODE_LOG = "episode/log"


def default_blueprint() -> rrb.Blueprint:
    """World view large on the left, camera / weights / costs / text log on the right."""
    world = rrb.Spatial2DView(origin="world", name="Top-down (world frame)")
    speed = rrb.TimeSeriesView(origin=SPEED, contents="$origin", name="Ego speed (m/s)")
    latency = rrb.TimeSeriesView(
        origin=CYCLE_LATENCY, contents="$origin", name="Planner cycle latency (ms)"
    )
    style = rrb.TimeSeriesView(
        origin="metrics", contents=[f"+ /{STYLE_SCALAR}", f"+ /{VLM_LATENCY}"],
        name="Style (+1 aggr., −1 cons.) / VLM latency (s)",
    )
    right = rrb.Vertical(
        rrb.Spatial2DView(origin=CAMERA, name="Camera"),
        rrb.TimeSeriesView(origin=WEIGHTS_PREFIX, name="Scorer weights"),
        rrb.TimeSeriesView(origin=COST_PREFIX, name="Selected candidate costs"),
        rrb.Tabs(
            rrb.TextLogView(
                origin="/", contents=[f"+ /{STYLE_LOG}", f"+ /{EPISODE_LOG}"], name="Style log"
            ),
            rrb.TextDocumentView(origin=STYLE_CURRENT, name="Current style"),
        ),
        row_shares=[3, 2, 2, 2],
    )
    left = rrb.Vertical(world, rrb.Horizontal(speed, latency, style), row_shares=[3, 1])
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3, 2]), collapse_panels=False)


def entity_paths_for(weights: Mapping[str, float], cost_terms: Sequence[str]) -> set[str]:
    """Every entity path a full stream (scene, plan, camera, decision, episode) writes."""
    paths = {
        LANE_CENTERLINES, LANE_EDGES, AGENTS, EGO, TARGET, CANDIDATES, SELECTED, WAYPOINTS,
        CAMERA, SPEED, CYCLE_LATENCY, STYLE_SCALAR, VLM_LATENCY, STYLE_LOG, STYLE_CURRENT,
        EPISODE_LOG,
    }
    paths |= {f"{WEIGHTS_PREFIX}/{w}" for w in weights}
    paths |= {f"{COST_PREFIX}/{t}" for t in cost_terms}
    return paths
