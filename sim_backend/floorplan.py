"""A printable floor plan of a layout: an SVG in centimetres, drawn from the layout itself.

Walls, the black lines (their width to scale), every colour marker with its corners'
coordinates, the zones (the shared resources) and the bay slots, a 10 cm grid and the
overall dimensions. Printed at 100 % it is 1:10 (1 mm on paper = 1 cm on the floor);
docs/nxt-build.md says how to lay a floor from it::

    python -m sim_backend.floorplan drive-through docs/floor-drive-through.svg
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from xml.sax.saxutils import escape

from drivers.base import Colour

from .layout import LAYOUTS, Layout

MARGIN_CM = 25.0
FILL = {Colour.RED: "#d72828", Colour.GREEN: "#28aa3c", Colour.BLUE: "#285ad7",
        Colour.YELLOW: "#ebc81e", Colour.BLACK: "#141414", Colour.WHITE: "#ffffff"}


def _f(v: float) -> str:
    return f"{v:.1f}".rstrip("0").rstrip(".")


def floor_plan_svg(layout: Layout) -> str:
    """The SVG text of ``layout``'s floor (north up; user units are millimetres at 1:10)."""
    w, h, m = layout.width_cm, layout.height_cm, MARGIN_CM

    def x(v: float) -> str:  # floor cm -> paper mm (1:10), with the margin
        return _f(v + m)

    def y(v: float) -> str:  # north up: the floor's y grows upwards, the paper's downwards
        return _f(h - v + m)

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{_f(w + 2 * m)}mm" height="{_f(h + 2 * m)}mm" '
           f'viewBox="0 0 {_f(w + 2 * m)} {_f(h + 2 * m)}" font-family="sans-serif">',
           f"<title>{escape(layout.name)} floor plan, {_f(w)} x {_f(h)} cm, 1:10</title>",
           f'<rect x="{x(0)}" y="{y(h)}" width="{_f(w)}" height="{_f(h)}" fill="#fff" stroke="none"/>']
    grid = [f'<line x1="{x(gx)}" y1="{y(0)}" x2="{x(gx)}" y2="{y(h)}"/>' for gx in range(10, int(w), 10)]
    grid += [f'<line x1="{x(0)}" y1="{y(gy)}" x2="{x(w)}" y2="{y(gy)}"/>' for gy in range(10, int(h), 10)]
    out.append(f'<g stroke="#ccc" stroke-width="0.15">{"".join(grid)}</g>')
    out.append('<g fill="none" stroke="#777" stroke-width="0.4" stroke-dasharray="2 1.5" font-size="3.2">')
    for zone, (x0, y0, x1, y1) in layout.zones.items():
        out.append(f'<rect x="{x(x0)}" y="{y(y1)}" width="{_f(x1 - x0)}" height="{_f(y1 - y0)}"/>'
                   f'<text x="{_f(x0 + m + 1)}" y="{_f(h - y1 + m + 4)}" fill="#555" stroke="none">'
                   f"{escape(zone)}</text>")
    out.append("</g>")
    for line in layout.lines:
        pts = " ".join(f"{x(px)},{y(py)}" for px, py in line)
        out.append(f'<polyline points="{pts}" fill="none" stroke="#141414" '
                   f'stroke-width="{_f(layout.line_width_cm)}" stroke-linejoin="round"/>')
    out.append('<g stroke="#000" stroke-width="0.2" font-size="2.4">')
    for colour, (x0, y0, x1, y1) in layout.markers:
        out.append(f'<rect x="{x(x0)}" y="{y(y1)}" width="{_f(x1 - x0)}" height="{_f(y1 - y0)}" '
                   f'fill="{FILL[colour]}"><title>{colour.value} {_f(x0)},{_f(y0)} to {_f(x1)},{_f(y1)} cm</title></rect>'
                   f'<text x="{_f(x1 + m + 0.8)}" y="{_f(h - y0 + m)}" stroke="none">({_f(x0)}, {_f(y0)})-'
                   f"({_f(x1)}, {_f(y1)})</text>")
    out.append("</g>")
    for (ax, ay), (bx, by) in layout.walls:
        out.append(f'<line x1="{x(ax)}" y1="{y(ay)}" x2="{x(bx)}" y2="{y(by)}" stroke="#555" '
                   f'stroke-width="1.5" stroke-linecap="square"/>')
    out.append('<g font-size="4" text-anchor="middle">')
    for i, (sx, sy, _) in enumerate(layout.slots, 1):
        out.append(f'<circle cx="{x(sx)}" cy="{y(sy)}" r="1" fill="#000"/>'
                   f'<text x="{x(sx)}" y="{_f(h - sy + m - 2)}">slot {i} ({_f(sx)}, {_f(sy)})</text>')
    out.append("</g>")
    # The overall dimensions, as on a drawing: arrows along the south and west edges.
    out.append('<g stroke="#000" stroke-width="0.3" font-size="5" text-anchor="middle">'
               f'<line x1="{x(0)}" y1="{_f(h + m + 10)}" x2="{x(w)}" y2="{_f(h + m + 10)}"/>'
               f'<text x="{x(w / 2)}" y="{_f(h + m + 17)}" stroke="none">{_f(w)} cm (x)</text>'
               f'<line x1="{_f(m - 10)}" y1="{y(0)}" x2="{_f(m - 10)}" y2="{y(h)}"/>'
               f'<text x="{_f(m - 13)}" y="{y(h / 2)}" stroke="none" '
               f'transform="rotate(-90 {_f(m - 13)} {y(h / 2)})">{_f(h)} cm (y)</text>'
               f'<text x="{x(0)}" y="{_f(h + m + 5)}" stroke="none" font-size="3.5">0, 0</text>'
               f'<text x="{_f(m + w / 2)}" y="{_f(m - 5)}" stroke="none" font-size="4">north (y up); '
               f"lines {_f(layout.line_width_cm)} cm wide; grid 10 cm; printed at 100 %: 1:10</text></g>")
    out.append("</svg>")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_backend.floorplan", description=__doc__.split("\n")[0])
    p.add_argument("layout", choices=sorted(LAYOUTS))
    p.add_argument("out", type=Path, help="the SVG file to write")
    args = p.parse_args(argv)
    args.out.write_text(floor_plan_svg(LAYOUTS[args.layout]()))
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
