"""The printable floor plan in docs/ is drawn from the layout, to scale, and kept current."""

from __future__ import annotations

import re
import xml.dom.minidom
from pathlib import Path

from sim_backend.floorplan import MARGIN_CM, floor_plan_svg, main
from sim_backend.layout import LAYOUTS

ROOT = Path(__file__).resolve().parent.parent


def test_the_docs_floor_plan_is_the_layout_drawn_now():
    shipped = (ROOT / "docs" / "floor-drive-through.svg").read_text()
    assert shipped == floor_plan_svg(LAYOUTS["drive-through"]()), \
        "regenerate: python -m sim_backend.floorplan drive-through docs/floor-drive-through.svg"


def test_every_marker_wall_and_slot_is_at_its_place_at_one_to_ten(tmp_path):
    layout = LAYOUTS["drive-through"]()
    out = tmp_path / "floor.svg"
    assert main(["drive-through", str(out)]) == 0
    doc = xml.dom.minidom.parse(str(out))
    svg = doc.documentElement
    assert svg.getAttribute("width") == f"{layout.width_cm + 2 * MARGIN_CM:g}mm"
    rects = {(float(r.getAttribute("x")), float(r.getAttribute("y")), float(r.getAttribute("width")),
              float(r.getAttribute("height")), r.getAttribute("fill")) for r in doc.getElementsByTagName("rect")}
    for colour, (x0, y0, x1, y1) in layout.markers:
        want = (x0 + MARGIN_CM, layout.height_cm - y1 + MARGIN_CM, x1 - x0, y1 - y0)
        assert any(all(abs(a - b) < 0.06 for a, b in zip(r[:4], want)) and r[4] != "none" for r in rects), colour
    lines = [(float(n.getAttribute("x1")), float(n.getAttribute("y1"))) for n in doc.getElementsByTagName("line")]
    for (ax, ay), _ in layout.walls:
        assert (ax + MARGIN_CM, layout.height_cm - ay + MARGIN_CM) in lines
    text = out.read_text()
    assert f"{layout.width_cm:g} cm (x)" in text and f"{layout.height_cm:g} cm (y)" in text
    assert len(re.findall(r"slot \d \(", text)) == len(layout.slots)
    polylines = doc.getElementsByTagName("polyline")
    assert len(polylines) == len(layout.lines)
    assert {p.getAttribute("stroke-width") for p in polylines} == {f"{layout.line_width_cm:g}"}
