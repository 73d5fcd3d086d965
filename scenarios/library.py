"""The named scenario library (``lineslam scenarios`` lists it).

A :class:`Scenario` is a world, a robot path, the laser's mounting pose on the robot, and the
default scanner and odometry models. ``corridor-loop`` is the default for demos and comparisons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from features import Pose2
from scenarios.world import (
    ScenarioError,
    StopsPath,
    WaypointPath,
    World,
    box,
    polyline,
    wall_with_recesses,
)
from sensors.odometry import OdometryModel
from sensors.pls_model import ScannerErrorModel

DEFAULT_SCENARIO = "corridor-loop"

#: The PLS mounted 20 cm ahead of the robot's centre, looking forward.
DEFAULT_MOUNT = Pose2(0.2, 0.0, 0.0)


@dataclass(frozen=True)
class Scenario:
    """A simulated experiment.

    Attributes
    ----------
    name, description : str
    world : World
    path : WaypointPath or StopsPath
        Where the *robot* (not the laser) goes.
    T_robot_laser : Pose2
        The laser's mounting pose on the robot.
    scanner : ScannerErrorModel
        The default scanner's errors (a Monte Carlo run draws its own).
    odometry : OdometryModel
        The default odometry model.
    step_period : float
        Seconds between the SLAM steps (one scan and one odometry increment each); the PLS itself
        scans every 40 ms, the filters use every ``step_period / 0.04``-th scan.
    """

    name: str
    description: str
    world: World
    path: WaypointPath | StopsPath
    T_robot_laser: Pose2 = DEFAULT_MOUNT
    scanner: ScannerErrorModel = field(default_factory=ScannerErrorModel)
    odometry: OdometryModel = field(default_factory=OdometryModel)
    step_period: float = 0.4

    def timeline(self) -> tuple[np.ndarray, list[Pose2]]:
        """Stamps and true robot poses (world frame) of the SLAM steps."""
        return self.path.sample(self.step_period)

    def laser_poses(self, poses_world: list[Pose2]) -> list[Pose2]:
        """``T_world_laser = T_world_robot * T_robot_laser`` for each robot pose."""
        return [p.compose(self.T_robot_laser) for p in poses_world]

    @property
    def length_m(self) -> float:
        return self.path.length

    @property
    def duration_s(self) -> float:
        return self.path.duration


# --- worlds ------------------------------------------------------------------------------------


def corridor_world(
    length: float = 40.0,
    width: float = 2.0,
    recess_depth: float = 0.3,
    recess_width: float = 1.0,
    recess_spacing: float = 5.0,
) -> World:
    """A straight corridor along +x from x = 0 to ``length`` with door recesses on both sides
    (staggered by half a spacing) and closed ends."""
    half = 0.5 * width
    south = wall_with_recesses(
        (0, -half), (length, -half), recess_depth, recess_width, recess_spacing, 2.0, side=-1.0
    )
    north = wall_with_recesses(
        (0, half),
        (length, half),
        recess_depth,
        recess_width,
        recess_spacing,
        2.0 + 0.5 * recess_spacing,
        side=1.0,
    )
    ends = [polyline([(0, -half), (0, half)]), polyline([(length, -half), (length, half)])]
    return World(np.concatenate((polyline(south), polyline(north), *ends)))


def _corridor() -> Scenario:
    return Scenario(
        "corridor",
        "straight 40 m corridor, 2 m wide, with door recesses on both sides",
        corridor_world(),
        WaypointPath([(1.0, 0.0), (39.0, 0.0)]),
    )


def loop_world(length=30.0, width=15.0, corridor=2.0) -> World:
    """A rectangular ring of corridors with door recesses on both walls."""
    outer = [(0, 0), (length, 0), (length, width), (0, width)]
    c = corridor
    inner = [(c, c), (length - c, c), (length - c, width - c), (c, width - c)]
    walls = []
    for ring, side in ((outer, -1.0), (inner, 1.0)):
        for i in range(4):
            p0, p1 = ring[i], ring[(i + 1) % 4]
            span = math.dist(p0, p1)
            phase = 3.0 if side < 0 else 4.5
            walls.append(
                polyline(
                    wall_with_recesses(p0, p1, 0.3, 1.0, 6.0, phase, side) if span > 8 else [p0, p1]
                )
            )
    return World(np.concatenate(walls))


def _corridor_loop() -> Scenario:
    length, width = 30.0, 15.0
    mid = 1.0  # centre line of the 2 m corridors
    corners = [(length - mid, mid), (length - mid, width - mid), (mid, width - mid), (mid, mid)]
    start = (0.5 * length, mid)
    waypoints = [start] + corners + corners + [start]
    return Scenario(
        "corridor-loop",
        "rectangular loop of 2 m corridors, 30 m x 15 m, driven twice so the loop closes",
        loop_world(length, width),
        WaypointPath(waypoints),
    )


def _l_corridor() -> Scenario:
    south = wall_with_recesses((0, -1), (20, -1), 0.3, 1.0, 5.0, 2.5, side=-1.0)
    east = wall_with_recesses((20, -1), (20, 15), 0.3, 1.0, 5.0, 3.0, side=-1.0)
    walls = [
        polyline(south),
        polyline(east),
        polyline([(18, 15), (18, 1), (0, 1)]),
        polyline([(0, 1), (0, -1)]),
        polyline([(20, 15), (18, 15)]),
    ]
    return Scenario(
        "l-corridor",
        "L-shaped corridor, 20 m then 15 m, 2 m wide, with door recesses",
        World(np.concatenate(walls)),
        WaypointPath([(1.0, 0.0), (19.0, 0.0), (19.0, 14.0)]),
    )


def _office() -> Scenario:
    # corridor y in [-1, 1], x in [0, 30]; rooms north of it, x in [5k, 5k + 5], y in [1, 6],
    # each with a 1 m door at x in [5k + 2, 5k + 3]
    walls = [polyline(wall_with_recesses((0, -1), (30, -1), 0.3, 1.2, 6.0, 2.0, side=-1.0))]
    for k in range(6):
        x0 = 5.0 * k
        walls.append(polyline([(x0, 1), (x0 + 2, 1)]))
        walls.append(polyline([(x0 + 3, 1), (x0 + 5, 1)]))
    walls.append(polyline([(0, 6), (30, 6)]))
    for k in range(7):
        walls.append(polyline([(5.0 * k, 1), (5.0 * k, 6)]))
    walls.append(polyline([(0, -1), (0, 1)]))
    walls.append(polyline([(30, -1), (30, 1)]))
    # clutter: cabinets against the corridor's south wall and inside the rooms
    for x in (4.0, 16.5, 25.0):
        walls.append(box(x, -1.0, x + 1.2, -0.6))
    for x0 in (0.0, 10.0, 20.0):
        walls.append(box(x0 + 0.3, 5.2, x0 + 1.5, 5.8))  # a cabinet at the back of the room
        walls.append(box(x0 + 3.8, 1.3, x0 + 4.6, 2.3))  # a shelf beside the door
    world = World(np.concatenate(walls))
    waypoints = [
        (1.0, 0.0),
        (12.5, 0.0),
        (12.5, 3.2),
        (14.0, 3.2),
        (14.0, 4.6),
        (11.0, 4.6),
        (11.0, 3.2),
        (12.5, 3.2),
        (12.5, 0.0),
        (29.0, 0.0),
    ]
    return Scenario(
        "office",
        "office corridor with six rooms, doors and cabinets; the robot visits one room",
        world,
        WaypointPath(waypoints, turn_radius=0.4),
    )


#: The corner tool of sec. 4.2: two 60 cm arms meeting at 89.85 degrees.
CORNER_ARM_M = 0.6
CORNER_ANGLE_DEG = 89.85

#: (name, R in metres, step in degrees) of the paper's three corner experiments.
CORNER_EXPERIMENTS = (("exp1", 1.5, 5.0), ("exp2", 2.0, 10.0), ("exp3", 3.0, 5.0))


def corner_world() -> World:
    """The corner tool with its vertex at the origin, opening towards -x (bisector along -x)."""
    half = math.radians(0.5 * CORNER_ANGLE_DEG)
    arm = CORNER_ARM_M
    a = (arm * math.cos(math.pi - half), arm * math.sin(math.pi - half))
    b = (arm * math.cos(math.pi + half), arm * math.sin(math.pi + half))
    return World(np.array([[(0.0, 0.0), a], [(0.0, 0.0), b]]))


#: Half the arc the robot drives around the corner: at +-45° it looks along one arm, which the
#: paper's Fig. 10 reflects (its lines 10 and 20 "did not have sufficient number of points").
CORNER_ARC_HALF_DEG = 45.0


def corner_stops(radius: float, step_deg: float) -> tuple:
    """Robot poses on an arc of ``radius`` around the corner, every ``step_deg`` from -45° to
    +45° off the bisector (10 stops for exp. 2), each turned to face the vertex."""
    poses = []
    for off in np.arange(-CORNER_ARC_HALF_DEG, CORNER_ARC_HALF_DEG + 1e-9, step_deg):
        ang = math.pi + math.radians(off)
        laser = np.array([radius * math.cos(ang), radius * math.sin(ang)])
        heading = math.atan2(-laser[1], -laser[0])
        # the laser (not the robot centre) sits on the arc: back off by the mount offset
        centre = laser - DEFAULT_MOUNT.x * np.array([math.cos(heading), math.sin(heading)])
        poses.append(Pose2(float(centre[0]), float(centre[1]), heading))
    return tuple(poses)


def _paper_corner(experiment: str = "exp2") -> Scenario:
    name, radius, step = next(e for e in CORNER_EXPERIMENTS if e[0] == experiment)
    return Scenario(
        "paper-corner",
        "the paper's right-angle corner tool (60 cm arms, 89.85°); robot on arcs of R = 1.5 / "
        "2 / 3 m stopping every 5° / 10° / 5°, ~3000 scans per stop",
        corner_world(),
        StopsPath(corner_stops(radius, step)),
        scanner=ScannerErrorModel(warmup_drift=0.0),  # the paper warmed the PLS up for 3 h
        step_period=0.04,
    )


SCENARIOS = {
    "corridor": _corridor,
    "corridor-loop": _corridor_loop,
    "l-corridor": _l_corridor,
    "office": _office,
    "paper-corner": _paper_corner,
}


def anchored(scenario: Scenario) -> Scenario:
    """The scenario moved so that its path starts at the world origin.

    SLAM's world frame is the start pose's position, and a wall through the origin would have
    d = 0, where the (alpha, d) form is singular (alpha jumps by pi as d changes sign). The
    builders draw in building coordinates; this shift gives every wall d > 0.
    """
    if not isinstance(scenario.path, WaypointPath):
        return scenario
    shift = scenario.path.waypoints[0].copy()
    world = World(scenario.world.walls - shift, scenario.world.reflectivity)
    path = WaypointPath(
        scenario.path.waypoints - shift, scenario.path.speed, scenario.path.turn_radius
    )
    return replace(scenario, world=world, path=path)


def build_scenario(name: str) -> Scenario:
    """The named scenario (its path starts at the origin); a :class:`ScenarioError` lists the
    names otherwise."""
    try:
        builder = SCENARIOS[name]
    except KeyError:
        raise ScenarioError(
            f"unknown scenario {name!r}; choose one of: {', '.join(SCENARIOS)}"
        ) from None
    return anchored(builder())


def list_scenarios() -> list[dict]:
    """Name, one line, path length and duration of every scenario."""
    out = []
    for name in SCENARIOS:
        s = build_scenario(name)
        out.append(
            {
                "name": name,
                "description": s.description,
                "length_m": round(s.length_m, 2),
                "duration_s": round(s.duration_s, 1),
                "walls": s.world.n_walls,
                "default": name == DEFAULT_SCENARIO,
            }
        )
    return out
