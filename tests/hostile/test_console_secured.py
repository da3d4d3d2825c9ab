"""The operator console on a secured site: `teop tui` of a site whose file asks for signing
runs every session guarded, the console's own included, and its orders are applied."""

from __future__ import annotations

from pathlib import Path

from teop_hw.config import load_site
from teop_hw.site_api import open_embedded

from .. import waits

ROOT = Path(__file__).resolve().parents[2]


async def test_console_drives_a_signed_site(tmp_path):
    text = (ROOT / "configs" / "paper-warehouse-timed.toml").read_text()
    (tmp_path / "site.toml").write_text(text + f'\n[security]\nmode = "sign"\nkeys = "{tmp_path / "keys"}"\n')
    site = load_site(tmp_path / "site.toml")
    async with open_embedded(site, events_path=tmp_path / "ev.jsonl", time_scale=0.05) as (control, run):
        assert run.distributor is not None and run.log is not None
        reply = await control.drain("R2")  # an operator order, signed by the console's session
        assert "R2" in str(reply)
        await waits.until(lambda: len(run.log.finished) >= len(site.jobs), 60.0, "every job finished", every=0.2)
        records = list(run.log.records)
    assert len([r for r in records if r["kind"] == "job_done"]) == len(site.jobs)
    assert not [r for r in records if r["kind"] == "message_rejected"], "the site's own sessions were refused"
