"""Rerun telemetry of a run: one recording, saved as an `.rrd` file (README, Recordings and
run summaries).

Timelines: `tick` (sequence) and `sim_time` (duration, the cell's clock). Entities:

- `tree` (every tick): the tree as markdown with every node's status; `tree/running` the
  running leaves; `blackboard` the variables that changed (text log).
- `world/camera` (each capture): the camera pose and pinhole; under it, in its pixel space,
  `world/camera/rgb`, `world/camera/depth`, `world/camera/segmentation` (each capture /
  perception): the frame and the piece labels, and `world/camera/rgb/contours`,
  `world/camera/rgb/clusters`, `world/camera/rgb/push_arrows` the 2-D overlays (so the images
  and overlays also show in the camera's frustum in 3-D).
- `world/pieces/perceived`, `world/pieces/true`: piece cubes as 3-D boxes.
- `world/push_arrows` (each perception): push arrows in 3-D.
- `world/scatter/strike`, `world/scatter/candidates`, `world/scatter/predicted` (each scatter
  plan): the strike, the strikes considered, the virtual world's predicted rest state.
- `world/push/plan`, `world/push/candidates`, `world/push/predicted` (each push plan): the
  push, the other pushes the fallback rolled out (labelled with what each left) and the
  virtual world's rest state after the chosen one (cleared for a push not rolled out).
- `world/pick/grasp` (each pick plan); `world/tcp`, `world/tcp/path` the TCP.
- `stats/counts/*`, `stats/times/*`: counters and times as scalars, when they change;
  `stats/prediction/mean_m`, `max_m` (the first look after a strike or push the virtual world
  predicted): how far the pieces' centres of mass were from its prediction.
- `log`: actions and errors (text log).

`TreeLogger` is the per-tick part: a py_trees visitor collects what was ticked; after the tick
the logger writes the tree, the running leaves and the blackboard changes.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import py_trees
import rerun as rr
from py_trees.common import Status

from soma_bt.behaviours.context import Event, RunStats, clean_name
from soma_bt.cell.config import CellConfig
from soma_bt.cell.frame import Frame
from soma_bt.soma.pieces import LETTERS, PIECES
from soma_bt.trees.loader import display_name

if TYPE_CHECKING:
    from soma_bt.planning.plans import PushPlan, ScatterPlan
    from soma_bt.vision.arrows import PushArrow
    from soma_bt.vision.scene import Scene, ScenePiece

CLASS_IDS = {letter: i + 1 for i, letter in enumerate(LETTERS)}
CAMERA = "world/camera"     # the camera's pose and pinhole: the images below are in its pixels
RGB, DEPTH, SEGMENTATION = f"{CAMERA}/rgb", f"{CAMERA}/depth", f"{CAMERA}/segmentation"
_STATUS_MARK = {Status.SUCCESS: "✔", Status.FAILURE: "✘", Status.RUNNING: "…",
                Status.INVALID: "·"}


def _colour(letter: str, alpha: int = 255) -> list[int]:
    return [*PIECES[letter].colour_rgb, alpha] if letter in PIECES else [200, 200, 200, alpha]


def _box_arrays(blocks: list[dict]) -> tuple[np.ndarray, list[list[float]], list[str]]:
    centres, quats, letters = [], [], []
    for b in blocks:
        for c in b["cubes"]:
            centres.append(c)
            quats.append(list(b["quaternion"]))
            letters.append(b["piece"])
    return np.asarray(centres, float).reshape(-1, 3), quats, letters


class Recorder:
    """One Rerun recording; also an EventSink that logs what the leaves report.

    `path` None keeps the recording in memory only (nothing is written). `images` False skips
    the camera images (overlays and 3-D data are still logged).
    """

    def __init__(self, path: Path | None, cfg: CellConfig, *, images: bool = True,
                 recording_id: str | None = None, application_id: str = "soma-bt") -> None:
        self.path = Path(path) if path is not None else None
        self.cfg = cfg
        self.images = images
        self.rec = rr.RecordingStream(application_id,
                                      recording_id=recording_id or str(uuid.uuid4()))
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            from soma_bt.telemetry.blueprint import default_blueprint  # it names our paths

            self.rec.save(str(self.path), default_blueprint=default_blueprint())
        self.tick = 0
        self.sim_time_s = 0.0
        self._tcp_path: list[np.ndarray] = []
        self._last_counts: dict[str, int] | None = None
        self._predicted: tuple[str, list[dict]] | None = None   # (what ran, its rest state)
        self.compare_predictions = True   # the looks after predicted motions (`log_prediction`)
        self._closed = False
        self._log_static()

    # --- time and basics ----------------------------------------------------------------
    def set_time(self, tick: int, sim_time_s: float) -> None:
        """Set both timelines for what follows."""
        self.tick, self.sim_time_s = tick, sim_time_s
        self.rec.set_time("tick", sequence=tick)
        self.rec.set_time("sim_time", duration=float(sim_time_s))

    def log(self, entity: str, archetype: Any, static: bool = False) -> None:
        """Log one archetype at the current time."""
        self.rec.log(entity, archetype, static=static)

    def text(self, message: str, level: str = "INFO", entity: str = "log") -> None:
        """A line in a text log."""
        self.rec.log(entity, rr.TextLog(message, level=level))

    def _log_static(self) -> None:
        cfg = self.cfg
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        t = cfg.table
        self.rec.log("world/table", rr.Boxes3D(centers=[[*t.centre_m, -0.02]],
                                               half_sizes=[[t.size_m[0] / 2, t.size_m[1] / 2,
                                                            0.02]],
                                               colors=[[*t.colour_rgb, 255]]), static=True)
        lo, hi = cfg.workspace.min_m, cfg.workspace.max_m
        ring = [[lo[0], lo[1], 0.001], [hi[0], lo[1], 0.001], [hi[0], hi[1], 0.001],
                [lo[0], hi[1], 0.001], [lo[0], lo[1], 0.001]]
        self.rec.log("world/workspace", rr.LineStrips3D([ring], colors=[[255, 255, 255, 255]],
                                                        radii=0.001), static=True)
        b = cfg.bin
        self.rec.log("world/bin", rr.Boxes3D(centers=[[*b.centre_m, b.wall_height_m / 2]],
                                             half_sizes=[[b.size_m[0] / 2, b.size_m[1] / 2,
                                                          b.wall_height_m / 2]],
                                             colors=[[60, 60, 70, 255]]), static=True)
        self.rec.log(CAMERA, rr.AnnotationContext(
            [(CLASS_IDS[k], k, tuple(PIECES[k].colour_rgb)) for k in LETTERS]), static=True)

    # --- state ----------------------------------------------------------------------------
    def log_blocks(self, which: str, blocks: list[dict]) -> None:
        """Pieces as 3-D boxes at `world/pieces/<which>` (e.g. true, perceived)."""
        size = self.cfg.task.cube_size_m
        centres, quats, letters = _box_arrays(blocks)
        alpha = 255 if which == "true" else 150
        self.rec.log(f"world/pieces/{which}", rr.Boxes3D(
            centers=centres, half_sizes=[[size / 2] * 3] * len(centres),
            quaternions=[rr.Quaternion(xyzw=q) for q in quats],
            colors=[_colour(k, alpha) for k in letters], labels=letters,
            fill_mode=(rr.components.FillMode.Solid if which == "true"
                       else rr.components.FillMode.MajorWireframe)))

    def log_stats(self, stats: RunStats, robot_s: float, force: bool = False) -> None:
        """Counters and times as scalars (only when a counter changed, unless `force`)."""
        counts = stats.counts()
        changed = {k: v for k, v in counts.items() if k != "ticks"}
        if not force and changed == self._last_counts:
            return
        self._last_counts = changed
        for k, v in changed.items():
            self.rec.log(f"stats/counts/{k}", rr.Scalars(float(v)))
        for k, v in stats.times(robot_s).items():
            self.rec.log(f"stats/times/{k}", rr.Scalars(float(v)))

    def log_tcp(self, position_m: np.ndarray) -> None:
        """The TCP now; the path grows by points at least 5 mm apart."""
        p = np.asarray(position_m, float)
        self.rec.log("world/tcp", rr.Points3D([p], radii=0.006, colors=[[255, 255, 255, 255]]))
        if not self._tcp_path or np.linalg.norm(p - self._tcp_path[-1]) > 0.005:
            self._tcp_path.append(p)

    def log_tcp_path(self) -> None:
        """The TCP path so far as one line strip."""
        if len(self._tcp_path) >= 2:
            self.rec.log("world/tcp/path", rr.LineStrips3D([np.asarray(self._tcp_path)],
                                                           radii=0.0015,
                                                           colors=[[250, 250, 120, 255]]))

    # --- events -----------------------------------------------------------------------------
    def on_event(self, event: Event) -> None:
        """Log what a leaf reported (frames, scenes, plans, actions, errors)."""
        kind, data = event.kind, event.data
        if kind == "frame":
            self.log_frame(data["frame"])
        elif kind == "scene":
            self.log_scene(data["scene"])
        elif kind == "scatter_plan":
            self.log_scatter_plan(data["plan"])
        elif kind == "scatter_done" and data.get("contact_speed_mps") is not None:
            for key in ("contact_speed_mps", "planned_speed_mps"):   # what the strike did
                self.rec.log(f"stats/strike/{key}", rr.Scalars(float(data[key])))
        elif kind == "push_plan":
            self.log_push_plan(data["plan"])
        elif kind == "pick_plan":
            plan = data["plan"]
            yaw = np.array([np.cos(plan.yaw_rad), np.sin(plan.yaw_rad), 0.0])
            half = yaw * plan.opening_m / 2
            self.rec.log("world/pick/grasp", rr.LineStrips3D(
                [[plan.grasp_m - half, plan.grasp_m + half]], radii=0.002,
                colors=[_colour(plan.piece)], labels=[f"grasp {plan.piece}"]))
        source = clean_name(event.source).split(".")[-1]
        if kind == "error":
            self.text(f"{source}: {event.message}", "ERROR")
        elif kind == "note":            # a leaf's decision worth a look (not an error)
            self.text(f"{source}: {event.message}", "WARN")
        elif kind == "step":            # the leg of a motion's route the arm has entered
            self.text(f"{source}: {event.message}", "DEBUG")
            self.log_tcp_path()         # the path so far, leg by leg (not only per motion)
        elif kind == "action" and data.get("phase") == "fault":     # an injected fault
            self.text(f"{source}: {event.message}", "WARN")
        elif kind in ("action", "picked", "unpicked", "scene", "scatter_plan", "push_plan",
                      "scatter_done"):
            self.text(f"{source}: {event.message}")
            if kind == "action" and data.get("phase") == "start":
                self.log_tcp_path()
            if kind == "action" and data.get("route_m"):   # a dry run's motion, leg by leg
                for point in data["route_m"]:
                    self.log_tcp(point)
                self.log_tcp_path()
        self._follow_prediction(event)

    def _follow_prediction(self, event: Event) -> None:
        """Remember the rest state predicted for a strike or push that started, and compare
        the next scene with it (`log_prediction`); a motion that failed or was cancelled
        did not run as predicted."""
        kind, data = event.kind, event.data
        if kind == "scene" and self._predicted is not None:
            self.log_prediction(*self._predicted, data["scene"])
            self._predicted = None
        elif kind == "action" and data.get("phase") == "start" and "plan" in data:
            blocks = getattr(data["plan"], "predicted_blocks", None)   # moves to the scan
            self._predicted = ((event.message, blocks)                 # pose carry no plan
                               if blocks and self.compare_predictions else None)
        elif kind == "error" or (kind == "action" and data.get("phase") == "cancel"):
            self._predicted = None

    def log_frame(self, frame: Frame) -> None:
        """Camera pose and pinhole in 3-D; RGB and depth images (unless images are off)."""
        t = frame.camera_to_world
        self.rec.log(CAMERA, rr.Transform3D(translation=t[:3, 3], mat3x3=t[:3, :3]))
        w, h = frame.size
        self.rec.log(CAMERA, rr.Pinhole(image_from_camera=frame.intrinsics,
                                                resolution=[w, h],
                                                camera_xyz=rr.ViewCoordinates.RDF,
                                                image_plane_distance=0.05))
        if self.images:
            self.rec.log(RGB, rr.Image(frame.rgb))
            self.rec.log(DEPTH, rr.DepthImage(frame.depth_m, meter=1.0))

    def log_scene(self, scene: Scene) -> None:
        """Segmentation, contours, clusters and push arrows of a perceived scene; the
        perceived pieces as 3-D boxes."""
        pieces = list(scene.pieces)
        frame = getattr(scene, "frame", None)
        if self.images and frame is not None and pieces:
            labels = np.zeros(frame.depth_m.shape, np.uint8)
            for p in pieces:
                labels[np.asarray(p.mask, bool)] = CLASS_IDS.get(p.letter, 0)
            self.rec.log(SEGMENTATION, rr.SegmentationImage(labels))
        elif self.images:       # nothing perceived: the last scene's labels must not linger
            self.rec.log(SEGMENTATION, rr.Clear(recursive=False))
        strips, colours, names = [], [], []
        for p in pieces:
            for contour in piece_contours(p):
                strips.append(_closed(contour))
                colours.append(_colour(p.letter))
                names.append(p.letter)
        self.rec.log(f"{RGB}/contours", rr.LineStrips2D(strips, colors=colours, labels=names,
                                                            radii=1.0))
        hulls, hull_names = [], []
        by_letter = {p.letter: p for p in pieces}
        for cluster in scene.clusters:
            if len(cluster) < 2:
                continue
            pts = [c for k in cluster if k in by_letter for c in piece_contours(by_letter[k])]
            if pts:
                hulls.append(_closed(_hull(np.concatenate(pts))))
                hull_names.append("".join(cluster))
        self.rec.log(f"{RGB}/clusters", rr.LineStrips2D(hulls, labels=hull_names, radii=2.0,
                                                         colors=[[255, 255, 255, 255]]
                                                         * len(hulls)))
        arrows = scene_arrows(scene)
        if arrows:
            s_px = np.array([a.start_px for a in arrows], float)
            e_px = np.array([a.end_px for a in arrows], float)
            s_m = np.array([a.start_m for a in arrows], float)
            e_m = np.array([a.end_m for a in arrows], float)
            labels = ["".join(a.pair) for a in arrows]
            self.rec.log(f"{RGB}/push_arrows", rr.Arrows2D(origins=s_px, vectors=e_px - s_px,
                                                            labels=labels, radii=1.5))
            self.rec.log("world/push_arrows", rr.Arrows3D(origins=s_m, vectors=e_m - s_m,
                                                          labels=labels, radii=0.002))
        else:
            self.rec.log(f"{RGB}/push_arrows", rr.Clear(recursive=False))
            self.rec.log("world/push_arrows", rr.Clear(recursive=False))
        blocks = perceived_blocks(scene)
        if blocks:
            self.log_blocks("perceived", blocks)
        else:                   # nothing perceived: the last scene's pieces must not linger
            self.rec.log("world/pieces/perceived", rr.Clear(recursive=False))
        for letter in scene.tilted:
            piece = by_letter[letter]
            fit = getattr(piece, "tilted_pose", None)
            found = (f"; fitted on its edges, its free pose explains {100 * fit.explained:.0f} %"
                     if fit is not None else "; no free pose explains it: it may be a cube off")
            self.text(f"vision: {letter} lies on no face (standing on an edge or leaning): its "
                      f"face-lying pose explains {100 * piece.pose.explained:.0f} % of its depth"
                      f"{found}", "WARN")
        # What a real camera's depth did to this look (vision.depth); a rendered frame has
        # neither noise nor readings from behind a piece, and logs nothing here.
        noise_m = float(getattr(scene, "depth_noise_m", 0.0))
        strays = int(getattr(scene, "stray_depth_readings", 0))
        if noise_m > 0.0 or strays:
            self.text(f"vision: depth noise {1000 * noise_m:.2f} mm on the table; {strays} "
                      f"reading{'s' if strays != 1 else ''} from behind pieces dropped", "INFO")

    def log_scatter_plan(self, plan: ScatterPlan) -> None:
        """The planned strike, the strikes considered and the virtual world's rest state."""
        d = np.asarray(plan.direction, float)
        c = np.asarray(plan.contact_point_m, float)
        self.rec.log("world/scatter/strike", rr.Arrows3D(
            origins=[c - 0.08 * d], vectors=[0.08 * d], colors=[[255, 40, 40, 255]],
            radii=0.004, labels=[f"{plan.piece} {plan.speed_mps:.2f} m/s"]))
        cands = [k for k in plan.candidates if "contact_point_m" in k and "direction" in k]
        if cands:
            origins = [np.asarray(k["contact_point_m"], float)
                       - 0.05 * np.asarray(k["direction"], float) for k in cands]
            vectors = [0.05 * np.asarray(k["direction"], float) for k in cands]
            self.rec.log("world/scatter/candidates", rr.Arrows3D(
                origins=origins, vectors=vectors, colors=[[255, 160, 160, 120]] * len(cands),
                radii=0.0015))
        if plan.predicted_blocks:
            self.log_predicted("world/scatter/predicted", plan.predicted_blocks)

    def log_push_plan(self, plan: PushPlan) -> None:
        """The planned push, the other pushes rolled out (labelled with the pieces isolated
        and the groups each left) and the virtual world's rest state after the chosen one; a
        push planned without a rollout clears the last one's."""
        self.rec.log("world/push/plan", rr.Arrows3D(
            origins=[plan.start_m], vectors=[np.asarray(plan.end_m) - plan.start_m],
            colors=[[255, 120, 0, 255]], radii=0.003, labels=[f"push {plan.pushed}"]))
        cands = plan.candidates
        if cands:
            starts = np.array([c["start_m"] for c in cands], float)
            ends = np.array([c["end_m"] for c in cands], float)
            labels = [f"{c['pushed']}: refused" if c["isolated"] is None else
                      f"{c['pushed']}: {c['isolated']} isolated, {c['groups']} groups"
                      for c in cands]
            self.rec.log("world/push/candidates", rr.Arrows3D(
                origins=starts, vectors=ends - starts, colors=[[255, 190, 120, 110]] * len(cands),
                radii=0.0012, labels=labels))
        else:
            self.rec.log("world/push/candidates", rr.Clear(recursive=False))
        if plan.predicted_blocks:
            self.log_predicted("world/push/predicted", plan.predicted_blocks)
        else:
            self.rec.log("world/push/predicted", rr.Clear(recursive=False))

    def log_prediction(self, what: str, predicted: list[dict], scene: Scene) -> None:
        """How far the virtual world's rest state after a strike or push (`predicted`
        BLOCKs) was from what the camera saw next: every piece's centre-of-mass distance,
        their mean and largest (`stats/prediction/*`, metres) and a text line. On the cell
        this says whether the estimated physical parameters still hold."""
        off = prediction_offsets_m(predicted, perceived_blocks(scene))
        if not off:
            return
        worst = max(off, key=off.get)
        mean = float(np.mean(list(off.values())))
        self.rec.log("stats/prediction/mean_m", rr.Scalars(mean))
        self.rec.log("stats/prediction/max_m", rr.Scalars(off[worst]))
        self.text(f"virtual world vs camera after {what}: the pieces' centres "
                  f"{mean * 1000:.1f} mm from where it predicted on average, "
                  f"{off[worst] * 1000:.1f} mm at most ({worst})")

    def log_predicted(self, path: str, blocks: list[dict]) -> None:
        """A virtual world's rest state (BLOCKs) as wireframe boxes."""
        size = self.cfg.task.cube_size_m
        centres, quats, letters = _box_arrays(blocks)
        self.rec.log(path, rr.Boxes3D(
            centers=centres, half_sizes=[[size / 2] * 3] * len(centres),
            quaternions=[rr.Quaternion(xyzw=q) for q in quats],
            colors=[_colour(k, 90) for k in letters], labels=letters,
            fill_mode=rr.components.FillMode.MajorWireframe))

    def close(self) -> None:
        """Flush and finish the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.log_tcp_path()
        self.rec.flush()
        self.rec.disconnect()


# ---------------------------------------------------------------------------------------------
# Reading scenes (duck-typed on vision's Scene: pieces, clusters, isolated, contacts)


def piece_contours(piece: ScenePiece) -> list[np.ndarray]:
    """Pixel contours (N, 2) of a perceived piece (those of at least two points)."""
    out = []
    for c in piece.contours:
        arr = np.asarray(c, float).reshape(-1, 2)
        if len(arr) >= 2:
            out.append(arr)
    return out


def scene_arrows(scene: Scene) -> list[PushArrow]:
    """The push arrows of a scene's contacts."""
    return [c.arrow for c in scene.contacts if c.arrow is not None]


def prediction_offsets_m(predicted: list[dict], seen: list[dict]) -> dict[str, float]:
    """Per piece in both BLOCK lists, the distance (m) between its predicted and its seen
    centre of mass (the mean of its cubes)."""
    def coms(blocks: list[dict]) -> dict[str, np.ndarray]:
        return {b["piece"]: np.mean(np.asarray(b["cubes"], float), axis=0) for b in blocks
                if len(b["cubes"])}

    a, b = coms(predicted), coms(seen)
    return {k: float(np.linalg.norm(a[k] - b[k])) for k in sorted(a) if k in b}


def perceived_blocks(scene: Scene) -> list[dict]:
    """The perceived pieces in BLOCK form (where vision estimated their cubes)."""
    return [p.block() for p in scene.pieces]


def _closed(points: np.ndarray) -> np.ndarray:
    return np.vstack([points, points[:1]])


def _hull(points: np.ndarray) -> np.ndarray:
    import cv2

    hull = cv2.convexHull(points.astype(np.float32))
    return hull.reshape(-1, 2).astype(float)


# ---------------------------------------------------------------------------------------------
# Per tick


class TickVisitor(py_trees.visitors.VisitorBase):
    """Collects the status of every node ticked in the current tick."""

    def __init__(self) -> None:
        super().__init__(full=False)
        self.visited: dict[uuid.UUID, Status] = {}

    def initialise(self) -> None:
        """Forget the previous tick."""
        self.visited = {}

    def run(self, behaviour: py_trees.behaviour.Behaviour) -> None:
        """Note one ticked node."""
        self.visited[behaviour.id] = behaviour.status


def _summarise(value: Any) -> str:
    if isinstance(value, Frame):
        w, h = value.size
        return f"Frame {w}x{h} at t={value.time_s:.2f} s"
    if hasattr(value, "pieces") and hasattr(value, "clusters"):
        letters = "".join(p.letter for p in value.pieces)
        clusters = " ".join("".join(c) for c in value.clusters if len(c) > 1) or "-"
        return f"Scene pieces {letters or '-'} clusters {clusters}"
    name = type(value).__name__
    if name.endswith("Plan"):
        fields = {k: getattr(value, k) for k in ("piece", "pushed", "speed_mps")
                  if hasattr(value, k)}
        return f"{name} " + " ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                                     for k, v in fields.items())
    text = repr(value)
    return text if len(text) <= 120 else text[:117] + "..."


class TreeLogger:
    """Logs the tree, its running leaves and the blackboard changes after every tick.

    Add `visitor` to the py_trees BehaviourTree and call `after_tick` once per tick.
    """

    def __init__(self, recorder: Recorder, root: py_trees.behaviour.Behaviour) -> None:
        self.recorder = recorder
        self.root = root
        self.visitor = TickVisitor()
        self._rows: list[tuple[py_trees.behaviour.Behaviour, str]] = []
        self._index(root, 0)
        self._board: dict[str, Any] = {}

    def _index(self, node: py_trees.behaviour.Behaviour, depth: int) -> None:
        self._rows.append((node, f"{'  ' * depth}{display_name(node)}"))
        for child in node.children:
            self._index(child, depth + 1)

    def tree_markdown(self) -> str:
        """The tree with statuses; nodes ticked this tick are marked with `>` and followed by
        their feedback message, if any (what a leaf is doing, or why it failed)."""
        visited = self.visitor.visited
        lines = []
        for node, label in self._rows:
            mark = ">" if node.id in visited else " "
            why = node.feedback_message if node.id in visited and node.feedback_message else ""
            lines.append(f"{mark} {_STATUS_MARK[node.status]} {label}"
                         + (f"  — {why}" if why else ""))
        return "```\n" + "\n".join(lines) + "\n```"

    def running_leaves(self) -> list[str]:
        """Leaves ticked this tick that are RUNNING."""
        visited = self.visitor.visited
        return [display_name(n) for n, _ in self._rows
                if not n.children and visited.get(n.id) == Status.RUNNING]

    def blackboard_changes(self) -> list[str]:
        """Blackboard variables whose value changed (identity) since the last call."""
        storage = py_trees.blackboard.Blackboard.storage
        changes = []
        for key, value in storage.items():
            if "__const" in key:
                continue
            if key not in self._board or self._board[key] is not value:
                changes.append(f"{key} = {_summarise(value)}")
        for key in set(self._board) - set(storage):
            changes.append(f"{key} removed")
        self._board = dict(storage)
        return changes

    def after_tick(self, tick: int, sim_time_s: float) -> None:
        """Log this tick."""
        rec = self.recorder
        rec.set_time(tick, sim_time_s)
        rec.rec.log("tree", rr.TextDocument(self.tree_markdown(),
                                            media_type=rr.MediaType.MARKDOWN))
        running = self.running_leaves()
        rec.rec.log("tree/running", rr.TextDocument(", ".join(running) or "(none)"))
        for change in self.blackboard_changes():
            rec.rec.log("blackboard", rr.TextLog(change, level="DEBUG"))
