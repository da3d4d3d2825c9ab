"""The floor plan of the paper's test bed (Section 7.2, Fig. 5a), in centimetres.

    y
  300 +---------------------------------------------------------------+
      |                 north wall (followed in T3)                   |
      |            rack  | green    wall_zone   blue  red  packaging  |
  222 |         (item) G |                                  | (items) |
      |             line_zone                               |         |
  150 |            |  blue (T2 leaves the hand-off spot)    | return  |
  140 |=== wall ===|  spot_line                      blue --+ line    |
      |  bay_exit  |<- T1 turns right to the line           |         |
   55 |  ^  ^  ^  ^                                          |         |
      |  1  2  3  4   bay slots (yellow)                    /          |
   12 |--b--b--b--b------- return line into the bay --b-Y-'            |
    0 +---------------------------------------------------------------+ x
      0          170 200                         315 325             400

:func:`drive_through_testbed` (layout ``drive-through``) is the same warehouse with a
drive-through bay whose slots are all equally near the exit: every shipped site with a
``[world]`` (the paper warehouse, the demo, Fig. 7 and 8) and the NXT lab's floor use it.
The bay above (layout ``paper-testbed``, the default of a ``[world]`` without ``layout``)
stays for the world's own unit tests and the ``sim`` robot's self-test.

Zones are the shared resources; ``handoff`` zones are where one task ends and the next
begins (the next task releases them once the robot has left, at a blue marker). The lane
along the bay is split: ``bay_lane`` (east of x = 255, where T4 ends at the yellow start
location) and ``bay_entry`` (towards the slots, where T5 parks the robot in its own slot).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from drivers.base import Colour

Rect = tuple[float, float, float, float]  # x0, y0, x1, y1
Point = tuple[float, float]


@dataclass(frozen=True)
class Layout:
    name: str
    width_cm: float
    height_cm: float
    walls: tuple[tuple[Point, Point], ...]
    lines: tuple[tuple[Point, ...], ...]
    line_width_cm: float
    markers: tuple[tuple[Colour, Rect], ...]
    zones: dict[str, Rect]
    handoff_zones: frozenset[str]
    bay: Rect
    slots: tuple[tuple[float, float, float], ...]  # x, y, heading_deg
    rack_cm: Point
    packaging: Rect
    charger: Rect
    colours: frozenset[Colour] = field(default=frozenset())


def _arc(cx: float, cy: float, r: float, a0: float, a1: float, n: int = 9) -> list[Point]:
    return [(cx + r * math.cos(math.radians(a0 + (a1 - a0) * i / n)),
             cy + r * math.sin(math.radians(a0 + (a1 - a0) * i / n))) for i in range(n + 1)]


def paper_testbed() -> Layout:
    slots_x = (25.0, 60.0, 95.0, 130.0)
    w, h = 400.0, 300.0
    walls = (((0, 0), (w, 0)), ((w, 0), (w, h)), ((w, h), (0, h)), ((0, h), (0, 0)),
             ((0, 140), (170, 140)))  # the wall ahead of the bay
    line_to_rack = ((200.0, 100.0), (200.0, 234.0))
    return_line = tuple([(325.0, 200.0), (325.0, 42.0)] + _arc(295, 42, 30, 0, -90)[1:] + [(10.0, 12.0)])
    markers: list[tuple[Colour, Rect]] = [
        (Colour.BLUE, (190, 145, 210, 149)),     # T2 has left spot_line
        (Colour.GREEN, (185, 234, 215, 242)),    # the smart rack
        (Colour.BLUE, (245, 200, 251, 298)),     # T3 has left the rack
        (Colour.RED, (330, 200, 336, 298)),      # the packaging zone
        (Colour.BLUE, (315, 185, 335, 191)),     # T4 has left the packaging zone
        (Colour.YELLOW, (262, 2, 268, 22)),      # entrance of the bay (the start location)
        (Colour.BLUE, (245, 2, 248, 22)),        # parking robot has left the bay lane
    ]
    for x in slots_x:
        markers.append((Colour.BLUE, (x - 8, 2, x - 5, 22)))     # turn here for this slot
        markers.append((Colour.YELLOW, (x - 8, 40, x + 8, 44)))  # the slot itself
    zones: dict[str, Rect] = {
        "bay_exit": (0, 55, 170, 140),
        "spot_line": (170, 100, 235, 139),
        "line_zone": (170, 139, 235, 222),
        "rack": (170, 222, 235, 300),
        "detour": (110, 190, 170, 270),  # the detour T2A of Fig. 7
        "wall_zone": (235, 200, 315, 300),
        "packaging_zone": (315, 200, 400, 300),
        "return_line": (300, 22, 400, 200),
        "bay_lane": (255, 0, 400, 22),
        "bay_entry": (0, 0, 255, 22),
    }
    return Layout(
        name="paper-testbed", width_cm=w, height_cm=h, walls=walls,
        lines=(line_to_rack, return_line), line_width_cm=2.0, markers=tuple(markers), zones=zones,
        handoff_zones=frozenset({"spot_line", "rack", "packaging_zone", "bay_lane"}),
        bay=(0, 22, 170, 55), slots=tuple((x, 35.0, 90.0) for x in slots_x),
        rack_cm=(200.0, 241.0), packaging=(315, 200, 400, 300), charger=(0, 22, 170, 55),
        colours=frozenset({Colour.BLACK, Colour.WHITE} | {c for c, _ in markers}),
    )


_DRIVE_THROUGH_ZONES: dict[str, Rect] = {
    "bay_exit": (60, 100, 140, 139),
    "spot_line": (140, 100, 157, 135),
    "line_zone": (157, 100, 215, 215),
    "rack": (135, 215, 215, 300),
    "detour": (135, 248, 170, 290),  # the detour T2A of Fig. 7: north off the rack spot and back
    "wall_zone": (45, 206, 135, 300),
    "packaging_zone": (0, 222, 45, 300),
    "return_line": (0, 85, 45, 222),
    "bay_lane": (0, 58, 45, 85),
    "bay_corner": (0, 24, 52, 58),
    "bay_entry": (0, 0, 200, 24),
}
"""The zones of :func:`drive_through_testbed` (see its map)."""


def drive_through_testbed() -> Layout:
    """The test bed with a drive-through bay: every slot is as near the exit as the others.

    The loop runs anticlockwise: bay -> T1 (north to the wall, right, along the exit lane's
    line to the blue foot mark) -> T2 along the line to the rack -> T3 west along the wall
    on its left (the NXT's side sensor is on the left) to packaging -> T4 left onto the
    return line, south to the bay entrance (yellow) -> T5 round the corner, along the bay
    lane and north into the robot's own column. The slots sit on a diagonal (x + y the
    same for each), each in a column of its own: a robot drives in from the lane below and
    out to the exit lane above, so the way out and the way in are the same length from
    every slot and no robot drives through another's column; a short line up each column
    squares a parking robot up. Hand-off zones are small and their blue release marks sit
    far enough past their edges that a robot stopped dead right after a release (its host
    killed or frozen, its battery flat) stands 3 cm or more clear of the next robot, which
    stops at that zone's far side (tests/test_sim.py measures it for every hand-off); at the foot of the line, the rack and the bay
    entrance the line already runs the way the next task leaves, so the robot drives
    straight off the spot instead of turning on it first (a spot is free about half a
    second after the next task starts; the packaging spot, left by a turn, in two). The
    ``detour`` of Fig. 7 (T2A) lies north of the rack spot, inside the rack's zone (T2A
    holds both) and out of the way of T3, which leaves the rack along the wall::

          y
        300 +------------------------------------------+
            | packaging     wall_zone     detour rack   |
        232 | r---------------b--------G-----.          |   T3 follows the wall west
        205 | |   =========================  |          |
            | |                              | line_zone
            | | return_line  wall y=140      |          |
        119 | |       ==================     |          |
            | |    ------- exit lane ----b--'  spot_line (foot of the line)
            | Y bay_lane    1                           |
            | b bay_corner     2   a column per slot    |
            | |                   3                     |
            | '--b------b---b---b-4-- bay_entry         |
          0 +------------------------------------------+ x
            0 30       75  95 115 135  150      195   215
    """
    w, h = 215.0, 300.0
    cols = (75.0, 95.0, 115.0, 135.0)  # slot 1 .. 4, west to east
    diag = 169.0                        # x + y of every slot
    foot_x, up_x, top_y, lane_y = 150.0, 195.0, 232.0, 12.0
    walls = (((0, 0), (w, 0)), ((w, 0), (w, h)), ((w, h), (0, h)), ((0, h), (0, 0)),
             ((65, 140), (145, 140)),   # the wall ahead of the bay
             ((42, 205), (150, 205)))   # the wall T3 follows (on its left, as the NXT's side sensor)
    to_rack = tuple([(65.0, 119.0)] + _arc(up_x - 30, 149, 30, -90, 0) + _arc(up_x - 30, top_y - 30, 30, 0, 90)
                    + [(140.0, top_y)])
    return_line = tuple([(30.0, 226.0)] + _arc(50, 32, 20, 180, 270) + [(175.0, lane_y)])
    markers: list[tuple[Colour, Rect]] = [
        (Colour.BLUE, (foot_x + 4, 112, foot_x + 9, 126)),  # the foot of the line: T1 ends here
        # T2 has left spot_line: its body, stopped dead here, clears the next robot's at the foot
        # by 3 cm or more (tests/test_sim.py measures every hand-off; at foot_x + 19 they touched)
        (Colour.BLUE, (foot_x + 24, 112, foot_x + 27, 128)),
        (Colour.GREEN, (132, 222, 140, 242)),  # the smart rack (its item lies west of the robot)
        (Colour.BLUE, (113, 207, 120, 298)),   # T3 has left the rack (a robot's length clear)
        (Colour.RED, (19, 215, 25, 298)),      # the packaging zone
        (Colour.BLUE, (20, 199, 40, 205)),     # T4 has left packaging: clear of the robot turning at red
        (Colour.YELLOW, (20, 62, 40, 70)),     # entrance of the bay (the start location)
        (Colour.BLUE, (20, 39, 40, 45)),       # T5 has left bay_lane (a robot's length clear)
    ]
    slots = tuple((x, diag - x, 90.0) for x in cols)
    columns = tuple(((x, 24.0), (x, y + 11)) for x, y, _ in slots)  # out of reach of the lane's sensors
    for x, y, _ in slots:
        markers.append((Colour.BLUE, (x + 5, 2, x + 9, 22)))           # turn here for this column
        markers.append((Colour.YELLOW, (x - 8, y + 5, x + 8, y + 11)))  # the slot itself
    bay: Rect = (60, 26, 145, 104)
    return Layout(
        name="drive-through", width_cm=w, height_cm=h, walls=walls,
        lines=(to_rack, return_line) + columns, line_width_cm=2.0, markers=tuple(markers),
        zones=dict(_DRIVE_THROUGH_ZONES),
        handoff_zones=frozenset({"spot_line", "rack", "packaging_zone", "bay_lane"}),
        bay=bay, slots=slots, rack_cm=(134.0, top_y), packaging=(0, 212, 45, 300), charger=bay,
        colours=frozenset({Colour.BLACK, Colour.WHITE} | {c for c, _ in markers}),
    )


LAYOUTS = {"paper-testbed": paper_testbed, "drive-through": drive_through_testbed}


def inside(rect: Rect, x: float, y: float) -> bool:
    return rect[0] <= x <= rect[2] and rect[1] <= y <= rect[3]


def dist_to_segment(p: Point, a: Point, b: Point) -> float:
    ax, ay = a
    bx, by = b
    dx, dy = bx - ax, by - ay
    L2 = dx * dx + dy * dy
    t = 0.0 if L2 == 0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / L2))
    return math.hypot(p[0] - (ax + t * dx), p[1] - (ay + t * dy))


def floor_colour(layout: Layout, x: float, y: float) -> Colour:
    for colour, rect in layout.markers:
        if inside(rect, x, y):
            return colour
    half = layout.line_width_cm / 2
    for line in layout.lines:
        for a, b in zip(line, line[1:]):
            if dist_to_segment((x, y), a, b) <= half:
                return Colour.BLACK
    return Colour.WHITE


REFLECT = {Colour.BLACK: 8.0, Colour.WHITE: 72.0, Colour.YELLOW: 62.0, Colour.GREEN: 38.0,
           Colour.RED: 45.0, Colour.BLUE: 30.0, Colour.NONE: 72.0}
