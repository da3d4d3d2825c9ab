"""Looking at the world: a text map (for terminals and the TUI) and a PNG of the floor."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from drivers.base import Colour

from .layout import Rect, dist_to_segment, floor_colour
from .world import ROBOT_LENGTH_CM, ROBOT_WIDTH_CM, World

_CHAR = {Colour.BLACK: ".", Colour.RED: "r", Colour.GREEN: "g", Colour.BLUE: "b",
         Colour.YELLOW: "y", Colour.WHITE: " "}
_RGB = {Colour.BLACK: (20, 20, 20), Colour.RED: (215, 40, 40), Colour.GREEN: (40, 170, 60),
        Colour.BLUE: (40, 90, 215), Colour.YELLOW: (235, 200, 30), Colour.WHITE: (245, 245, 240)}
_ROBOT_RGB = [(0, 120, 200), (220, 120, 0), (140, 60, 180), (0, 150, 140), (200, 40, 120),
              (90, 90, 90)]


def render_text(world: World, cols: int = 80) -> str:
    """The floor as text: ``#`` walls, ``.`` lines, markers by their initial, robots by
    their number, ``*`` items; north is up."""
    L = world.layout
    cell = L.width_cm / cols
    rows = int(L.height_cm / (cell * 2))  # terminal cells are about twice as tall as wide
    grid = []
    for r in range(rows):
        y = L.height_cm - (r + 0.5) * cell * 2
        row = []
        for c in range(cols):
            x = (c + 0.5) * cell
            ch = _CHAR[floor_colour(L, x, y)]
            if any(dist_to_segment((x, y), a, b) < cell for a, b in L.walls):
                ch = "#"
            row.append(ch)
        grid.append(row)

    def put(x: float, y: float, ch: str) -> None:
        c, r = int(x / cell), int((L.height_cm - y) / (cell * 2))
        if 0 <= r < rows and 0 <= c < cols:
            grid[r][c] = ch

    for it in world.items:
        put(*it.body.position, "*")
    for i, name in enumerate(sorted(world.robots)):
        x, y, _ = world.robots[name].pose
        put(x, y, name[-1] if name[-1].isdigit() else str(i + 1))
    return "\n".join("".join(row) for row in grid)


def render_png(world: World, path: str | Path, *, px_per_cm: float = 3.0) -> Path:
    """A top view of the floor with zones, markers, lines, walls, robots and items."""
    from PIL import Image, ImageDraw

    L = world.layout
    w, h = int(L.width_cm * px_per_cm), int(L.height_cm * px_per_cm)
    img = Image.new("RGB", (w, h), _RGB[Colour.WHITE])
    d = ImageDraw.Draw(img, "RGBA")

    def pt(x: float, y: float) -> tuple[float, float]:
        return x * px_per_cm, h - y * px_per_cm

    def rect(r: Rect, **kw: Any) -> None:
        (x0, y0), (x1, y1) = pt(r[0], r[3]), pt(r[2], r[1])
        d.rectangle([x0, y0, x1, y1], **kw)

    def label(xy: tuple[float, float], text: str, ink: tuple[int, int, int]) -> None:
        """Text on a pale box, so markers, lines and robots never hide it."""
        box = d.multiline_textbbox(xy, text)
        d.rectangle([box[0] - 2, box[1] - 1, box[2] + 2, box[3] + 1], fill=(255, 255, 255, 200))
        d.multiline_text(xy, text, fill=ink)

    for zone, r in L.zones.items():
        tint = (120, 160, 230, 28) if zone not in L.handoff_zones else (230, 160, 80, 40)
        rect(r, fill=tint, outline=(120, 120, 160, 120))
    for colour, r in L.markers:
        rect(r, fill=_RGB[colour])
    for line in L.lines:
        d.line([pt(*p) for p in line], fill=_RGB[Colour.BLACK], width=max(2, int(L.line_width_cm * px_per_cm)))
    for a, b in L.walls:
        d.line([pt(*a), pt(*b)], fill=(90, 60, 40), width=int(2 * px_per_cm))
    for it in world.items:
        x, y = it.body.position
        s = 2 * px_per_cm
        cx, cy = pt(x, y)
        d.rectangle([cx - s, cy - s, cx + s, cy + s], fill=(160, 100, 40), outline=(60, 30, 0))
    robot_labels: list[tuple[tuple[float, float], str]] = []
    for i, name in enumerate(sorted(world.robots)):
        robot = world.robots[name]
        x, y, heading = robot.pose
        ang = math.radians(heading)
        corners = []
        for fx, fy in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
            lx, ly = fx * ROBOT_LENGTH_CM / 2, fy * ROBOT_WIDTH_CM / 2
            corners.append(pt(x + lx * math.cos(ang) - ly * math.sin(ang),
                              y + lx * math.sin(ang) + ly * math.cos(ang)))
        d.polygon(corners, fill=_ROBOT_RGB[i % len(_ROBOT_RGB)], outline=(0, 0, 0))
        nose = pt(x + 9 * math.cos(ang), y + 9 * math.sin(ang))
        d.line([pt(x, y), nose], fill=(255, 255, 255), width=2)
        robot_labels.append((pt(x - 4, y + 12), f"{name}\n{int(robot.battery_mv)} mV"))
    for zone, r in L.zones.items():  # labels last: on top of markers, lines and robots
        label(pt(r[0] + 2, r[3] - 2), zone, (60, 60, 90))
    for xy, text in robot_labels:
        label(xy, text, (0, 0, 0))
    d.text((6, 6), f"{L.name}  t={world.sim_time_s:.1f} s  items packed: {world.items_in_packaging()}",
           fill=(0, 0, 0))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)
    return path
