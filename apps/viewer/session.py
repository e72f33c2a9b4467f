"""The per-frame loop: descriptors in, generated and simulated poses out, and the scene to draw.

A :class:`Session` holds N agents advanced together by one batched generator call
(``BatchGenerator``: one agent for ``walknet view``, many for ``--crowd``). Each agent may be
tracked by a physics :class:`physics.tracking.Tracker` (its character is then drawn from the
MuJoCo model's own geoms, the kinematic target as a translucent ghost of bones) or shown
kinematically (the same humanoid's geoms posed at the target, or bones where no humanoid exists). Agent 0 follows the :class:`~apps.viewer.controls.Controls`; a timeline or a path
follower may set its descriptor instead; crowd agents keep their own descriptors. A tracker takes
its agent's generated poses in order (``Agent.stream``); in the balance mode it runs
:data:`LOOKAHEAD` frames behind the generator, so its controller sees landings coming, and the
target drawn is the frame the figure is at.

Coordinates: poses are the library's (metres, Y up); everything handed to the renderer is in the
physics world (Z up), converted by :func:`physics.frames.vec_to_mj`, the one conversion the
project has.

Crowd agents all start at the generator's origin; the session places agent i at its own spot and
heading on a grid (a rigid transform of its whole pose, which the generator never sees), so the
batch stays one call and the walks stay exactly the generator's.
"""
from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Protocol, Sequence

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from physics import metrics
from physics.frames import vec_to_mj
from walknet.bvh import Motion, Pose, Skeleton, forward_kinematics
from walknet.descriptor import Descriptor, LabelTable
from walknet.features import RootState

from .controls import Controls
from .drivers import PathFollower, Timeline, figure_eight, place_path
from .render import Mark, Ribbon, SceneFrame
from .shapes import GeomReader, Shapes, bone_shapes, concat
from .stats import REALTIME_FPS, Figures, Rolling, Stopwatch

log = logging.getLogger(__name__)

MODELS_DIR = Path(__file__).resolve().parents[2] / "models_xml"

CHARACTER_RGBA = (0.86, 0.55, 0.32, 1.0)
KINEMATIC_RGBA = (0.55, 0.62, 0.72, 1.0)
GHOST_RGBA = (0.55, 0.80, 1.0, 0.22)
GHOST_THIN = 0.6  # ghost bones are thinner than the body, so both stay visible where they overlap
TRAIL_RGBA = (0.12, 0.42, 0.85, 0.85)
PATH_RGBA = (0.20, 0.65, 0.30, 0.55)


class PoseSource(Protocol):
    """What the session needs of a generator (walknet.generator.BatchGenerator has it). The foot
    lock toggle also uses ``foot_lock`` and ``set_foot_lock(on)`` where the source has them."""

    n_agents: int
    skeleton: Skeleton
    fps: float
    table: LabelTable
    states: list[RootState]

    def step(self, descriptors: Sequence[Descriptor], clamp: bool = False) -> list[Pose]: ...

    def reset(self) -> None: ...


# --------------------------------------------------------------------------------------------
# Pure helpers


def place_pose(pose: Pose, x: float, z: float, yaw: float) -> Pose:
    """``pose`` moved rigidly: turned by ``yaw`` about +Y, then shifted by (x, 0, z) (metres)."""
    if x == 0.0 and z == 0.0 and yaw == 0.0:
        return pose
    turn = Rotation.from_rotvec([0.0, yaw, 0.0])
    rot, trans = pose.rotations.copy(), pose.translations.copy()
    roots = np.flatnonzero(pose.skeleton.parents < 0)
    rot[roots] = (turn * Rotation.from_quat(rot[roots])).as_quat()
    trans[roots] = turn.apply(trans[roots]) + [x, 0.0, z]
    return Pose(pose.skeleton, rot, trans)


def place_state(s: RootState, x: float, z: float, yaw: float) -> RootState:
    """A floor state moved by the same rigid transform as :func:`place_pose`."""
    c, si = math.cos(yaw), math.sin(yaw)
    return RootState(s.x * c + s.z * si + x, -s.x * si + s.z * c + z, s.yaw + yaw)


def crowd_spots(n: int, spacing: float = 3.0) -> list[tuple[float, float, float]]:
    """(x, z, yaw) starting spots for n agents: a grid behind the origin, all facing +Z, agent 0
    in the middle of the front row so the camera's subject stands in front of the crowd."""
    cols = max(1, int(math.ceil(math.sqrt(n))))
    # Columns from the middle outwards: 0, +1, -1, +2, ...
    order = sorted(range(cols), key=lambda c: (abs(c - (cols - 1) // 2), -c))
    spots = []
    for i in range(n):
        r, k = divmod(i, cols)
        c = order[k]
        spots.append(((c - (cols - 1) // 2) * spacing, -r * spacing, 0.0))
    return spots


def bone_radius(lengths: np.ndarray) -> np.ndarray:
    return np.clip(0.16 * lengths, 0.028, 0.06)


def body_parents(skeleton: Skeleton) -> np.ndarray:
    """(J,) parents for drawing bones: the body root becomes a root (-1) and the joints above it
    are marked -2 (left out), since carriers such as Bandai's ``joint_Root`` stay at the origin
    while the body walks away."""
    parents = skeleton.parents.copy()
    root = skeleton.root_index()
    above = []
    j = parents[root]
    while j >= 0:
        above.append(j)
        j = parents[j]
    parents[root] = -1
    parents[above] = -2  # marked: neither a bone nor a ball
    return parents


def pose_bones(world_y_up: np.ndarray, parents: np.ndarray, rgba, thickness: float = 1.0) -> Shapes:
    """Capsule bones of a pose's world joint positions (J, 3) Y up, drawn in the physics world;
    thicker for longer bones so a figure reads as a body rather than a wire. ``parents`` from
    :func:`body_parents` (joints marked -2 are left out)."""
    keep = parents > -2
    p = vec_to_mj(world_y_up)[keep]
    index = np.cumsum(keep) - 1
    par = np.where(parents[keep] >= 0, index[np.maximum(parents[keep], 0)], -1)
    lengths = np.linalg.norm(p - p[np.maximum(par, 0)], axis=1)
    return bone_shapes(p, par, radius=thickness * bone_radius(lengths), rgba=rgba)


# --------------------------------------------------------------------------------------------
# Agents


class ModelPoser:
    """The humanoid's own geoms at kinematic poses: kinematic agents look like the simulated
    ones. One scratch MjData, ``mj_kinematics`` per pose; the qpos of all poses in one call."""

    def __init__(self, humanoid):
        from physics.frames import motion_to_qpos

        self._to_qpos = motion_to_qpos
        self.humanoid = humanoid
        self.model = humanoid.model
        self.data = mujoco.MjData(self.model)
        self.reader = GeomReader(self.model)

    def shapes(self, poses: list[Pose], rgba) -> list[Shapes]:
        if not poses:
            return []
        q = self._to_qpos(self.humanoid.layout, np.stack([p.rotations for p in poses]),
                          np.stack([p.translations for p in poses]))
        out = []
        for qpos in q:
            self.data.qpos[:] = qpos
            mujoco.mj_kinematics(self.model, self.data)
            out.append(self.reader.read(self.data, rgba))
        return out


class _Reference:
    """The pose source a Tracker pulls from: the agent's generated poses in order, each handed
    over once (``Agent.stream``). A tracker that looks ahead (the balance mode's
    ``BalanceConfig.stream_lookahead``) asks for more frames than the batch has made yet when it
    starts: it is handed the newest pose again until the stream has run that far ahead, so the
    figure holds its first pose for that many frames and then lags the generator by them."""

    def __init__(self, agent: "Agent", skeleton: Skeleton, fps: float):
        self.agent = agent
        self.skeleton = skeleton
        self.fps = fps
        self._last: Pose | None = None

    def step(self) -> Pose:
        stream = self.agent.stream
        if stream:
            self._last = stream.popleft()
        elif self._last is None:
            self._last = self.agent.target
        return self._last


@dataclass
class Agent:
    """One walker's state in the session."""

    index: int
    spot: tuple[float, float, float]
    descriptor: Descriptor
    tracker: object | None = None
    reader: GeomReader | None = None
    target: Pose | None = None        # the kinematic pose shown: the one its tracker is at
    # Placed poses generated for the agent and not yet taken by its tracker (_Reference).
    stream: deque = field(default_factory=lambda: deque(maxlen=STREAM_FRAMES))
    sim: Pose | None = None
    follower: PathFollower | None = None
    trail: deque = field(default_factory=lambda: deque(maxlen=600))
    ghost_window: deque = field(default_factory=lambda: deque(maxlen=60))
    sim_window: deque = field(default_factory=lambda: deque(maxlen=60))
    marks: deque = field(default_factory=lambda: deque(maxlen=40))
    in_contact: dict = field(default_factory=dict)
    shown_world: np.ndarray | None = None  # (J, 3) Y up: the character as shown this frame

    @property
    def physical(self) -> bool:
        return self.tracker is not None


@dataclass
class SessionConfig:
    """trail_s: seconds of root path kept; metrics_s: window of the live foot-sliding figure;
    mark_s: how long a foot contact mark stays on the floor; max_physical: at most this many
    simulated agents (None: as many as stay real time, see Session._wanted_physical)."""

    trail_s: float = 20.0
    metrics_s: float = 2.0
    mark_s: float = 4.0
    max_physical: int | None = None


# (skeleton, reference stream, tracking mode "assist" / "pd" / "balance") -> a Tracker
TrackerFactory = Callable[[Skeleton, object, str], object]


HISTORY_FRAMES = 300     # per-frame records a live agent's tracker keeps (10 s at 30 fps)
# Frames the generator runs ahead of a balance-tracked figure (BalanceConfig.stream_lookahead),
# as `walknet track --generate --balance` does: the controller then sees landings coming.
LOOKAHEAD = 2
STREAM_FRAMES = 8        # generated poses an agent keeps for its tracker (it takes one a frame)


class PhysicsFactory:
    """Makes a physics Tracker per simulated agent, on one humanoid compiled once per session.

    The humanoid is the shipped MJCF in ``models_xml/`` whose skeleton matches (by fingerprint),
    else one built by :func:`physics.mjcf.build_humanoid` for the skeleton, shaped by a short walk
    that ``sample_walk()`` returns (the model's own neutral walk, so the mean pose and joint
    ranges are those of what it will track).
    """

    def __init__(self, skeleton: Skeleton, sample_walk: Callable[[], Motion] | None = None,
                 models_dir: Path | None = None, lookahead: int = LOOKAHEAD):
        from physics.balance import BalanceConfig

        # Checked now, by the balance config itself: a tracker that fails to start later
        # leaves the viewer kinematic, which would hide a bad setting.
        self._balance = BalanceConfig(stream_lookahead=lookahead)
        self.skeleton = skeleton
        self.sample_walk = sample_walk
        self.models_dir = models_dir if models_dir is not None else MODELS_DIR
        self._humanoid = None
        self.source = ""

    def humanoid(self):
        from physics.mjcf import build_humanoid, load_humanoid

        if self._humanoid is None:
            want = self.skeleton.fingerprint()
            for path in sorted(Path(self.models_dir).glob("*.xml")):
                try:
                    h = load_humanoid(path)
                except (ValueError, OSError) as e:
                    log.debug("skipping %s: %s", path, e)
                    continue
                if h.skeleton.fingerprint() == want:
                    self._humanoid, self.source = h, str(path)
                    break
            else:
                walk = self.sample_walk() if self.sample_walk is not None else None
                self._humanoid = load_humanoid(build_humanoid(self.skeleton, None, walk))
                self.source = "built for the checkpoint's skeleton"
            log.info("physics humanoid: %s", self.source)
        return self._humanoid

    def __call__(self, skeleton: Skeleton, reference, mode: str):
        from physics.tracking import Tracker, TrackerConfig

        # A live session runs for hours: its trackers keep 10 s of per-frame records.
        config = TrackerConfig(mode=mode, history_frames=HISTORY_FRAMES)
        if mode == "balance":
            config.balance = replace(self._balance)
        return Tracker(self.humanoid(), reference, config)


class Session:
    """N agents, one batched generator call per frame, optional physics per agent.

    source:   a BatchGenerator (or anything with its interface, see :class:`PoseSource`).
    controls: what the person asks for (agent 0 follows it).
    descriptors: the crowd's own descriptors for agents 1..N-1 (default: neutral walks).
    tracker_factory: makes a Tracker for an agent; None disables physics altogether.
    timeline: a scripted descriptor timeline for agent 0 (and its path, if it names one).
    """

    def __init__(self, source: PoseSource, controls: Controls | None = None,
                 descriptors: Sequence[Descriptor] | None = None,
                 tracker_factory: TrackerFactory | None = None,
                 timeline: Timeline | None = None, config: SessionConfig | None = None,
                 spots: Sequence[tuple[float, float, float]] | None = None):
        self.source = source
        self.config = config or SessionConfig()
        self.controls = controls or Controls(table=source.table)
        self.tracker_factory = tracker_factory
        if tracker_factory is None:
            self.controls.physics = False
        self.timeline = timeline
        n = source.n_agents
        descriptors = list(descriptors) if descriptors is not None else [Descriptor()] * (n - 1)
        if len(descriptors) != n - 1:
            raise ValueError(f"{n} agents need {n - 1} crowd descriptors (agent 0 follows the "
                             f"controls), got {len(descriptors)}")
        spots = list(spots) if spots is not None else crowd_spots(n)
        if len(spots) != n:
            raise ValueError(f"{n} agents need {n} spots, got {len(spots)}")
        self.skeleton = source.skeleton
        self.fps = float(source.fps)
        self.feet = metrics.foot_points(self.skeleton)
        self.bone_parents = body_parents(self.skeleton)
        self.agents = [Agent(i, tuple(spots[i]), d.validated(source.table, clamp=True)
                             if i else self.controls.descriptor)
                       for i, d in enumerate([self.controls.descriptor] + descriptors)]
        for a in self.agents:
            a.trail = deque(maxlen=int(self.config.trail_s * self.fps))
            a.ghost_window = deque(maxlen=max(2, int(self.config.metrics_s * self.fps)))
            a.sim_window = deque(maxlen=max(2, int(self.config.metrics_s * self.fps)))
        self.watch = Stopwatch()
        self.frame_times = Rolling(30)
        self.cpu_times = Rolling(30)  # process CPU (all threads) per frame: load-independent
        self._last_wall = None
        self._last_cpu = None
        self.t = 0.0
        self.frame = 0
        self.falls = 0
        self._sliding = (math.nan, math.nan)
        self._tracking = self.controls.tracking
        self._physics_cost = Rolling(30)  # ms per simulated agent per frame
        self._adjusted_at = 0
        self.notes: list[str] = []
        self._poser: ModelPoser | None | bool = None
        if timeline is not None and timeline.path is not None:
            self.controls.follow_path = True
        self._follower_from_timeline = timeline is not None and timeline.path is not None

    # -- physics membership ---------------------------------------------------------------------

    @property
    def physical(self) -> list[Agent]:
        return [a for a in self.agents if a.physical]

    def _start_physics(self, a: Agent) -> None:
        if a.target is None:
            return  # the tracker starts from a pose: wait for the first generated one
        # It starts from the newest pose, not from those the agent made while kinematic.
        while len(a.stream) > 1:
            a.stream.popleft()
        try:
            a.tracker = self.tracker_factory(self.skeleton, _Reference(a, self.skeleton, self.fps),
                                             self.controls.tracking)
        except Exception as e:  # a model that cannot be built must not take the viewer down
            log.error("agent %d: physics could not start (%s); showing it kinematically", a.index, e)
            self.notes.append(f"physics unavailable: {e}")
            self.tracker_factory = None
            self.controls.physics = False
            return
        a.reader = GeomReader(a.tracker.model)
        a.sim_window.clear()

    def _stop_physics(self, a: Agent) -> None:
        if a.tracker is not None:
            self.falls += a.tracker.falls
        a.tracker, a.reader, a.sim = None, None, None
        a.sim_window.clear()

    def _wanted_physical(self) -> int:
        """How many agents to simulate: agent 0 whenever physics is on, and as many more as fit
        in what a real-time frame (1/30 s) leaves after generation, drawing and the rest."""
        n = len(self.agents)
        if self.tracker_factory is None or not self.controls.physics:
            return 0
        cap = n if self.config.max_physical is None else min(n, self.config.max_physical)
        cost = self._physics_cost.mean
        frame_ms = self.frame_times.mean * 1000.0
        if n == 1 or not (math.isfinite(cost) and cost > 0 and math.isfinite(frame_ms)):
            return min(cap, 1)
        others = max(frame_ms - self.watch.ms("physics"), 0.0)
        spare = 1000.0 / REALTIME_FPS - others
        return int(max(1, min(cap, spare // cost)))

    def _update_membership(self) -> None:
        if self.tracker_factory is None and self.controls.physics:
            self.controls.physics = False  # no physics in this session: the toggle cannot hold
        if self.controls.tracking != self._tracking:
            # Switched in place, so the figure goes on from where it is instead of snapping back
            # onto the target; a tracker that cannot switch (to or from balance) is rebuilt.
            self._tracking = mode = self.controls.tracking
            for a in self.physical:
                try:
                    a.tracker.set_mode(mode)
                except (AttributeError, ValueError):
                    self._stop_physics(a)
        want = self._wanted_physical()
        have = self.physical
        # A crowd is re-planned at most once a second so that one slow frame does not make
        # agents flicker between physics and kinematics; switching physics off acts at once.
        if want and len(self.agents) > 1 and self.frame - self._adjusted_at < self.fps and have:
            return
        if len(have) != want:
            self._adjusted_at = self.frame
        for a in have[want:]:
            self._stop_physics(a)
        for a in [a for a in self.agents if not a.physical][: max(0, want - len(have))]:
            self._start_physics(a)

    # -- one frame ------------------------------------------------------------------------------

    def reset(self) -> None:
        self.source.reset()
        for a in self.agents:
            self._stop_physics(a)
            a.target = None
            a.stream.clear()
            a.shown_world = None
            a.follower = None
            a.trail.clear()
            a.ghost_window.clear()
            a.marks.clear()
            a.in_contact.clear()
        self.t = 0.0
        self.frame = 0
        self.falls = 0
        self._sliding = (math.nan, math.nan)
        self.controls.reset = False

    def _descriptors(self) -> list[Descriptor]:
        c = self.controls
        if self.timeline is not None:
            scripted = self.timeline.descriptor_at(self.t, Descriptor())
            c.descriptor = scripted
        lead = self.agents[0]
        if c.follow_path and lead.target is not None:
            if lead.follower is None:
                s = self.state(lead)
                lead.follower = (self.timeline.make_follower(s.x, s.z, s.yaw)
                                 if self._follower_from_timeline else None)
                if lead.follower is None:
                    lead.follower = PathFollower(place_path(figure_eight(), s.x, s.z, s.yaw))
            s = self.state(lead)
            c.update(direction=lead.follower.direction(s.x, s.z, s.yaw))
        elif not c.follow_path:
            lead.follower = None
        lead.descriptor = c.descriptor
        return [a.descriptor for a in self.agents]

    def state(self, a: Agent) -> RootState:
        """The agent's kinematic floor state in the shown world (its spot applied)."""
        return place_state(self.source.states[a.index], *a.spot)

    def step(self) -> None:
        """Advance every agent one frame (1 / fps seconds of the walk)."""
        if self.controls.reset:
            self.reset()
        now = time.perf_counter()
        # A gap of over a second is a pause or a dragged window, not the frame rate.
        cpu = time.process_time()
        if self._last_wall is not None and now - self._last_wall < 1.0:
            self.frame_times.add(now - self._last_wall)
            self.cpu_times.add(cpu - self._last_cpu)
        self._last_wall, self._last_cpu = now, cpu
        descriptors = self._descriptors()
        self._apply_foot_lock()
        with self.watch("generate"):
            poses = self.source.step(descriptors, clamp=True)
        for a, p in zip(self.agents, poses):
            a.target = place_pose(p, *a.spot)
            a.stream.append(a.target)
        self._update_membership()
        t0 = time.perf_counter()
        for a in self.physical:
            a.sim = a.tracker.step()
            a.target = a.tracker.target_pose    # the ghost where the figure is (a lookahead lags)
        ms = (time.perf_counter() - t0) * 1000.0
        self.watch.add("physics", ms)
        if self.physical:
            self._physics_cost.add(ms / len(self.physical))
        self.t += 1.0 / self.fps
        self.frame += 1
        self._record()

    def _apply_foot_lock(self) -> None:
        set_lock = getattr(self.source, "set_foot_lock", None)
        if set_lock is None:
            if self.controls.foot_lock:
                log.warning("this pose source has no foot lock; the toggle is ignored")
                self.controls.foot_lock = False
        elif self.controls.foot_lock != self.source.foot_lock:
            set_lock(self.controls.foot_lock)

    def _world(self, poses: list[Pose]) -> np.ndarray:
        """(N, J, 3) world joint positions (Y up) of N poses in one forward-kinematics call:
        per-pose calls would cost a crowd more than its rendering."""
        rot = np.stack([p.rotations for p in poses])
        trans = np.stack([p.translations for p in poses])
        return forward_kinematics(self.skeleton, rot, trans)[0]

    def _record(self) -> None:
        # Targets and simulated poses in one call; the simulated pose's FK (not MuJoCo's sites)
        # so that metrics read the character exactly as physics.metrics defines it.
        simulated = [a for a in self.agents if a.sim is not None]
        world = self._world([a.target for a in self.agents] + [a.sim for a in simulated])
        ghosts = world[: len(self.agents)]
        sim_of = {a.index: w for a, w in zip(simulated, world[len(self.agents):])}
        for a, ghost in zip(self.agents, ghosts):
            if a.tracker is not None:
                # The tracker stands the target on its floor once (a few mm); show it there too.
                ghost = ghost + [0.0, a.tracker.height_offset, 0.0]
            a.ghost_window.append(ghost)
            shown = sim_of.get(a.index, ghost)
            if a.index in sim_of:
                a.sim_window.append(shown)
            a.shown_world = shown
            root = vec_to_mj(shown[self.skeleton.root_index()])
            a.trail.append(root[:2])
            self._contacts(a, shown)
        lead = self.agents[0]
        if self.frame % 10 == 0:
            self._sliding = (self._window_sliding(lead.ghost_window),
                             self._window_sliding(lead.sim_window))

    def _contacts(self, a: Agent, world: np.ndarray) -> None:
        """Mark the floor where a foot touches down (metrics' contact test: below 5 cm)."""
        for side, pts in self.feet.items():
            low = world[pts, 1] < 0.05
            touching = bool(low.any())
            if touching and not a.in_contact.get(side, False):
                p = vec_to_mj(world[pts][low].mean(axis=0))
                a.marks.append((p[0], p[1], self.t, side))
            a.in_contact[side] = touching

    def _window_sliding(self, window: deque) -> float:
        """Foot sliding (cm/s) over the window, by physics.metrics; NaN until the window is half
        full or while no foot touches the floor (a floating ghost has nothing to slide)."""
        if len(window) < max(3, window.maxlen // 2):
            return math.nan
        p = np.asarray(window)
        feet = [i for pts in self.feet.values() for i in pts]
        if not metrics.contacts(p[:, feet, 1]).any():
            return math.nan
        return metrics.motion_metrics(p, self.skeleton, self.fps, floor=0.0).foot_slide_cm_s

    # -- what to show ---------------------------------------------------------------------------

    def figures(self, render_ms: float = math.nan) -> Figures:
        dt = self.frame_times.mean
        falls = self.falls + sum(a.tracker.falls for a in self.physical)
        return Figures(fps=1.0 / dt if math.isfinite(dt) and dt > 0 else math.nan,
                       cpu_ms=self.cpu_times.mean * 1000.0,
                       generate_ms=self.watch.ms("generate"), physics_ms=self.watch.ms("physics"),
                       render_ms=render_ms, sliding_ghost=self._sliding[0],
                       sliding_sim=self._sliding[1], falls=falls, agents=len(self.agents),
                       physical=len(self.physical), sim_time=self.t, notes=list(self.notes[-2:]))

    def focus(self) -> np.ndarray:
        """The point the camera follows: agent 0's root (physics world)."""
        a = self.agents[0]
        if a.shown_world is None:
            return np.array([0.0, 0.0, 0.9])
        return vec_to_mj(a.shown_world[self.skeleton.root_index()])

    def poser(self) -> ModelPoser | None:
        """The humanoid for drawing kinematic agents, once physics has one (else bones)."""
        if self._poser is None and hasattr(self.tracker_factory, "humanoid"):
            try:
                self._poser = ModelPoser(self.tracker_factory.humanoid())
            except Exception as e:  # drawing falls back to bones; physics reports its own error
                log.warning("kinematic agents drawn as bones: %s", e)
                self._poser = False
        return self._poser or None

    def scene(self) -> SceneFrame:
        c = self.controls
        solid, ghost, ribbons = [], [], []
        bodies, contacts = [], []
        kinematic = []
        for a in self.agents:
            if a.target is None:
                continue
            if a.physical and a.sim is not None:
                solid.append(a.reader.read(a.tracker.data, rgba=CHARACTER_RGBA if a.index == 0
                                           else None))
                if c.ghost:
                    ghost.append(pose_bones(a.ghost_window[-1], self.bone_parents, GHOST_RGBA,
                                            GHOST_THIN))
            else:
                kinematic.append(a)
            if c.trail and len(a.trail) > 1:
                ribbons.append(Ribbon(np.asarray(a.trail), TRAIL_RGBA if a.index == 0
                                      else (0.3, 0.3, 0.35, 0.35), 0.04 if a.index == 0 else 0.025))
            # A wide, faint blob under the whole body grounds it; the shapes' own shadows add the
            # contact detail under the feet.
            root = vec_to_mj(a.shown_world[self.skeleton.root_index()])
            bodies.append((root[0], root[1], 0.45, 0.22))
            contacts += [(x, y, 0.09, 1.0 - (self.t - t0) / self.config.mark_s)
                         for x, y, t0, _ in a.marks if self.t - t0 < self.config.mark_s]
        if kinematic:
            def colour(a):
                return CHARACTER_RGBA if a.index == 0 and len(self.agents) == 1 else KINEMATIC_RGBA
            poser = self.poser()
            if poser is not None:
                for rgba in {colour(a) for a in kinematic}:
                    group = [a for a in kinematic if colour(a) == rgba]
                    solid += poser.shapes([a.target for a in group], rgba)
            else:
                solid += [pose_bones(a.ghost_window[-1], self.bone_parents, colour(a))
                          for a in kinematic]
        marks = [Mark(np.array(bodies), (0.0, 0.0, 0.0), ring=False)] if bodies else []
        if contacts:
            marks.append(Mark(np.array(contacts), (0.95, 0.45, 0.10)))
        lead = self.agents[0]
        if lead.follower is not None:
            path = np.c_[lead.follower.path, np.zeros(len(lead.follower.path))]
            # Follower paths are library floor coordinates (x, z): lift them to 3-D to convert.
            floor = vec_to_mj(path[:, [0, 2, 1]])[:, :2]
            ribbons.append(Ribbon(np.vstack([floor, floor[:1]]) if lead.follower.closed else floor,
                                  PATH_RGBA, 0.03, fade=False))
        return SceneFrame(solid=concat(solid), ghost=concat(ghost) if ghost else None,
                          ribbons=ribbons, marks=marks, floor_z=0.0)
