"""The team as Foxglove sees it: bus messages in, Foxglove messages out.

`TeamView` follows one team from its decoded bus messages (the start message, odometry,
measurement batches, intents, scores) and renders, when asked, the derived channels:

    /aid/scene         foxglove.SceneUpdate: per agent its position, executed path, planned
                       path (remaining waypoints, dashed), intent ellipses (1 and 2 sigma)
                       and a label; the map's border
    /aid/gp/mean       foxglove.Grid: the team GP mean on the scenario grid (field "mean")
    /aid/gp/std        foxglove.Grid: its standard deviation (field "std")
    /aid/gp/interest   foxglove.Grid: the high-interest area, 1 inside (field "interest")
    /aid/truth         foxglove.Grid: the ground truth the world serves (synthetic bumps or a
                       raster window), on the same grid (field "truth")
    /aid/score         JSON {distance, trace, measurements}: the monitor's score, for a Plot

The team GP is the recorder's own, fed with every batch as it arrives (the monitor applies
them in the decision order; the posterior does not depend on the order, so only float
rounding differs). Nothing here touches the bus: the recorder and the live server feed it.
Positions live in the unit square; z = 0. One unit of the map is drawn as one metre.
"""

from __future__ import annotations

import json
import math

import numpy as np
from foxglove.messages import (
    Color,
    Grid,
    LinePrimitive,
    LinePrimitiveLineType,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector2,
    Vector3,
)

import intent_proto as ip
from belief_service.core.field import Environment, new_belief, start_point
from belief_service.core.metric import high_interest
from belief_service.core.scenario import Scenario

FRAME = "map"
SCENE, GP_MEAN, GP_STD, INTEREST, TRUTH, SCORE = (
    "/aid/scene", "/aid/gp/mean", "/aid/gp/std", "/aid/gp/interest", "/aid/truth", "/aid/score")
GRIDS = {GP_MEAN: "mean", GP_STD: "std", INTEREST: "interest", TRUTH: "truth"}
SCORE_SCHEMA = {
    "type": "object", "title": "aid.Score",
    "properties": {"distance": {"type": "number", "description": "team distance"},
                   "trace": {"type": "number", "description": "team covariance trace"},
                   "measurements": {"type": "integer"}},
}
# matplotlib's tab10, as `aid plot` colours the agents
TAB10 = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
         (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
         (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))
ELLIPSE_POINTS = 48


def schemas() -> dict[str, tuple[str, str, bytes, str]]:
    """topic -> (schema name, schema encoding, schema data, message encoding)."""
    scene, grid = SceneUpdate.get_schema(), Grid.get_schema()
    out = {SCENE: (scene.name, scene.encoding, bytes(scene.data), "protobuf")}
    for topic in GRIDS:
        out[topic] = (grid.name, grid.encoding, bytes(grid.data), "protobuf")
    out[SCORE] = ("aid.Score", "jsonschema", json.dumps(SCORE_SCHEMA).encode(), "json")
    return out


def _color(agent: int, alpha: float = 1.0) -> Color:
    r, g, b = TAB10[agent % len(TAB10)]
    return Color(r=r, g=g, b=b, a=alpha)


def _p(xy) -> Point3:
    return Point3(x=float(xy[0]), y=float(xy[1]), z=0.0)


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(w=1.0))


def ellipse(mean, cov, sigma: float) -> np.ndarray:
    """Points of the sigma-ellipse of a 2-D Gaussian, as `aid plot` draws it."""
    vals, vecs = np.linalg.eigh(np.asarray(cov, float))
    t = np.linspace(0.0, 2.0 * math.pi, ELLIPSE_POINTS, endpoint=False)
    unit = np.column_stack([np.cos(t), np.sin(t)]) * (sigma * np.sqrt(np.maximum(vals, 0.0)))
    return np.asarray(mean, float) + unit @ vecs.T


class TeamView:
    """One team's state for drawing; feed it messages, ask it for Foxglove messages."""

    def __init__(self) -> None:
        self.control: ip.Control | None = None
        self.scenario: Scenario | None = None
        self.gp = None
        self.truth: np.ndarray | None = None  # the truth on the grid, for the view only
        self.positions: dict[int, np.ndarray] = {}
        self.paths: dict[int, list] = {}
        self.intents: dict[int, ip.Intent] = {}
        self.score: ip.Score | None = None
        self.grid_dirty = False
        self.scene_dirty = False

    def take(self, msg: ip.Message) -> None:
        """Account one decoded message; messages of another episode are ignored."""
        if isinstance(msg, ip.Control):
            if msg.action == "start" and (self.control is None
                                          or msg.episode != self.control.episode):
                self._start(msg)
            return
        if isinstance(msg, ip.Score):
            if self.control is not None:
                self.score = msg
            return
        if self.control is None or getattr(msg, "episode", None) != self.control.episode:
            return
        if isinstance(msg, ip.Odom):
            if msg.agent not in self.paths:
                return
            self.positions[msg.agent] = np.array(msg.position)
            path = self.paths[msg.agent]
            if np.linalg.norm(path[-1] - msg.position) > 1e-9:
                path.append(np.array(msg.position))
            self.scene_dirty = True
        elif isinstance(msg, ip.Intent):
            self.intents[msg.agent] = msg
            self.scene_dirty = True
        elif isinstance(msg, ip.MeasurementBatch):
            if len(msg.values):
                self.gp.add(np.array(msg.points), np.array(msg.values))
                self.grid_dirty = True
            if msg.intent is not None:  # the decision's intent travels in its batch
                self.take(msg.intent)

    def _start(self, msg: ip.Control) -> None:
        try:
            scenario = Scenario(**msg.scenario)
        except ValueError:
            return  # a start the monitor refuses too: nothing to draw
        try:  # the view draws the truth the seed fixes; the team never sees it
            env = Environment.make(scenario, msg.seed)
        except (ValueError, OSError):
            return  # a raster that cannot be read here: the world refuses it too
        self.control, self.scenario = msg, scenario
        self.gp = new_belief(scenario)
        self.truth = env.measure(env.grid)
        start = start_point(msg.seed)
        self.positions = {j: start.copy() for j in range(msg.agents)}
        self.paths = {j: [start.copy()] for j in range(msg.agents)}
        self.intents, self.score = {}, None
        self.grid_dirty = self.scene_dirty = True

    # --- rendering ---------------------------------------------------------------------------

    def scene(self, stamp_ns: int) -> SceneUpdate:
        ts = Timestamp.from_epoch_secs(stamp_ns / 1e9)
        border = SceneEntity(
            timestamp=ts, frame_id=FRAME, id="map",
            lines=[LinePrimitive(type=LinePrimitiveLineType.LineLoop, pose=_pose(),
                                 thickness=0.005, color=Color(r=0.3, g=0.3, b=0.3, a=1.0),
                                 points=[_p(xy) for xy in ((0, 0), (1, 0), (1, 1), (0, 1))])])
        entities = [border]
        for j in sorted(self.positions):
            pos = self.positions[j]
            lines = [LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose(),
                                   thickness=0.008, color=_color(j),
                                   points=[_p(xy) for xy in self.paths[j]])]
            it = self.intents.get(j)
            if it is not None:
                if len(it.waypoints):  # what the agent still plans to visit
                    lines.append(LinePrimitive(
                        type=LinePrimitiveLineType.LineList, pose=_pose(), thickness=0.004,
                        color=_color(j, 0.9), points=_dashes(np.vstack([pos, it.waypoints]))))
                for sigma in (1.0, 2.0):
                    lines.append(LinePrimitive(
                        type=LinePrimitiveLineType.LineLoop, pose=_pose(),
                        thickness=0.004 / sigma, color=_color(j, 0.8),
                        points=[_p(xy) for xy in ellipse(it.mean, it.cov, sigma)]))
            entities.append(SceneEntity(
                timestamp=ts, frame_id=FRAME, id=f"agent-{j}", lines=lines,
                spheres=[SpherePrimitive(pose=_pose(float(pos[0]), float(pos[1])),
                                         size=Vector3(x=0.03, y=0.03, z=0.03),
                                         color=_color(j))],
                texts=[TextPrimitive(pose=_pose(float(pos[0]), float(pos[1]) + 0.04),
                                     billboard=True, font_size=14.0, scale_invariant=True,
                                     color=_color(j), text=f"agent {j}")]))
        return SceneUpdate(entities=entities)

    def grids(self, stamp_ns: int) -> dict[str, Grid]:
        """The three grids of the team GP (mean, std, high-interest area) and the truth."""
        sc, gp = self.scenario, self.gp
        std = gp.grid_std()
        interest = high_interest(gp.grid_mean, gp.grid_var, sc.mu_th, sc.beta)
        values = {GP_MEAN: gp.grid_mean, GP_STD: std, INTEREST: interest.astype(float),
                  TRUTH: self.truth}
        return {topic: grid_message(values[topic], field, stamp_ns)
                for topic, field in GRIDS.items()}

    def score_json(self) -> bytes | None:
        s = self.score
        if s is None:
            return None
        return json.dumps({"distance": s.distance, "trace": s.trace,
                           "measurements": s.measurements}).encode()


def _dashes(points: np.ndarray, dash: float = 0.02) -> list[Point3]:
    """A polyline as a LineList of dashes (Foxglove lines have no dash style)."""
    out = []
    for a, b in zip(points[:-1], points[1:], strict=True):
        n = max(1, int(np.linalg.norm(b - a) / dash))
        ts = np.linspace(0.0, 1.0, n + 1)
        for k in range(0, n, 2):
            out += [_p(a + (b - a) * ts[k]), _p(a + (b - a) * ts[k + 1])]
    return out


def grid_message(values: np.ndarray, field: str, stamp_ns: int) -> Grid:
    """Values on grid_points(n) (x major, linspace(0, 1, n)) as a float32 Grid whose cell
    centres are the grid points: rows along y, as `aid plot` draws them."""
    n = int(round(math.sqrt(len(values))))
    cell = 1.0 / (n - 1)
    rows = np.asarray(values, float).reshape(n, n).T  # [y, x]
    return Grid(timestamp=Timestamp.from_epoch_secs(stamp_ns / 1e9), frame_id=FRAME,
                pose=_pose(-cell / 2, -cell / 2), column_count=n,
                cell_size=Vector2(x=cell, y=cell), row_stride=4 * n, cell_stride=4,
                fields=[PackedElementField(name=field, offset=0,
                                           type=PackedElementFieldNumericType.Float32)],
                data=rows.astype("<f4").tobytes())
