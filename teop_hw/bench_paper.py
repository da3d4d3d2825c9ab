"""The paper's other experiments, each against the central scheduler and the ideal schedule.

* ``teop bench fig9``: jobs mixing sequential and independent tasks (Section 7.2, Fig. 9):
  J1 and J6 purely sequential (T1..T5), J2..J5 two independent sequences each
  (T1 -> T2 -> T3 and T4 -> T5), on the 100-node emulation.
* ``teop bench pipelines``: parallel pipelines (Section 5.5 and the conclusion): (a) a
  fully parallel set, m jobs of n independent tasks with a resource each, which the paper
  says takes m * t with n robots; (b) P pipelines of L stages whose stage ``shared`` uses one
  resource common to all of them.
* ``teop bench all --out DIR``: these, ``pipeline`` and ``central``, written up in
  ``DIR/report.md`` with PNGs and the paper's figures quoted next to ours.

The ideal schedule is :func:`teop_hw.central.simulate`: the same rules (FIFO admission, a
robot bound to a sequence, exclusive resources) with zero overhead.
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence, TextIO

from . import cliargs
from .bench import bench_pipeline, write_json
from .bench_central import (
    OPS,
    PAPER_FIG3,
    TASK_SECONDS,
    bench_central,
    bench_sweep,
    bounded,
    build_site,
    emulation_site_dict,
    grant_overlaps,
    plot_central,
    plot_sweep,
)
from .central import CentralRun, simulate
from .checker import check_records
from .errors import RunError
from .gantt import PAPER_SPEEDUP, draw_runs, plot_pipeline
from .model import Job, Site
from .runner import SiteRun

PAPER_FIG9 = ("Section 7.2 (Fig. 9): J1 and J6 purely sequential, J2..J5 two independent sequences "
              "each; 'the proposed system manages to execute the two sequences of tasks within a job "
              "in sub-optimal parallel manner'. The paper gives the Gantt chart, not its values.")
PAPER_PARALLEL = ("Section 5.5: with n tasks each with its own resource and n robots, m jobs take "
                  "m * t; the conclusion: several pipelines can run at once and share elements.")


# -- scenarios ---------------------------------------------------------------------------------------


def fig9_jobs() -> list[Job]:
    seq = ("T1", "T2", "T3", "T4", "T5")
    mixed = (("T1", "T2", "T3"), ("T4", "T5"))
    return [Job("J1", (seq,))] + [Job(f"J{i}", mixed) for i in range(2, 6)] + [Job("J6", (seq,))]


def parallel_specs(n: int, task_seconds: float) -> list[dict[str, Any]]:
    return [{"id": f"P{i}", "resources": [f"phi{i}"], "duration_s": task_seconds,
             "program": [{"op": OPS[(i - 1) % len(OPS)]}]} for i in range(1, n + 1)]


def parallel_jobs(n: int, m: int) -> list[Job]:
    """m jobs of n independent tasks (n one-task sequences)."""
    return [Job(f"F{j}", tuple((f"P{i}",) for i in range(1, n + 1))) for j in range(1, m + 1)]


def shared_specs(pipes: int, stages: int, shared: int, task_seconds: float) -> list[dict[str, Any]]:
    """Stage s of pipeline p holds psi_p_s, except stage ``shared`` (1-based): one resource for all."""
    out = []
    for p in range(pipes):
        name = chr(ord("A") + p)
        for s in range(1, stages + 1):
            res = "shared" if s == shared else f"psi{name}{s}"
            out.append({"id": f"{name}{s}", "resources": [res], "duration_s": task_seconds,
                        "program": [{"op": OPS[(s - 1) % len(OPS)]}]})
    return out


def shared_jobs(pipes: int, stages: int, per_pipe: int) -> list[Job]:
    """Jobs of the pipelines interleaved: A1, B1, C1, A2, ..."""
    jobs = []
    for j in range(1, per_pipe + 1):
        for p in range(pipes):
            name = chr(ord("A") + p)
            jobs.append(Job(f"{name}.{j}", (tuple(f"{name}{s}" for s in range(1, stages + 1)),)))
    return jobs


# -- running one scenario on both systems --------------------------------------------------------------


async def run_both(site: Site, jobs: Sequence[Job], *, time_scale: float, label: str,
                   out: TextIO = sys.stdout) -> dict[str, Any]:
    """The jobs on the agents, then on the central scheduler; the records of both and the
    ideal schedule (site seconds from the first start)."""
    timeout = 60.0 + 3.0 * sum(site.tasks[t].duration_s for j in jobs for t in j.tasks) * time_scale
    t0 = time.monotonic()
    async with bounded(SiteRun(site, events_path=None, time_scale=time_scale), "the agents' site", out) as run:
        assert run.log is not None and run.distributor is not None  # set by __aenter__
        print(f"  {label}: agents up in {time.monotonic() - t0:.1f} s, running {len(jobs)} jobs",
              file=out, flush=True)
        ids = set(run.distributor.submit(jobs))
        if not await run.log.wait_finished(ids, timeout=timeout):
            raise RunError(f"{label}: the agents did not finish within {timeout:.0f} s")
        await run.log.settle(quiet_s=0.1, max_s=1.0)
        agents = list(run.log.records)
    central_site = dataclasses.replace(site, prefix=site.prefix + "-central")
    async with bounded(CentralRun(central_site, time_scale=time_scale), "the central run", out) as crun:
        print(f"  {label}: central server up, running {len(jobs)} jobs", file=out, flush=True)
        cids = await crun.submit(jobs)
        if not await crun.wait_finished(cids, timeout):
            raise RunError(f"{label}: the central scheduler did not finish within {timeout:.0f} s")
        central = list(crun.records)
        grants = list(crun.server.grant_log) if crun.server else []
    ideal = simulate(site, jobs, [n.id for n in site.robot_nodes])
    return {"agents": agents, "central": central, "ideal": ideal, "grants": grants, "time_scale": time_scale}


def _spans(records: Sequence[dict[str, Any]], scale: float) -> dict[str, dict[str, Any]]:
    """Per job: start and end (site seconds from the run's first task_start), per sequence too."""
    tasks = [r for r in records if r["kind"] in ("task_start", "task_end") and "job" in r]
    if not tasks:
        return {}
    t0 = min(r["ts"] for r in tasks if r["kind"] == "task_start")
    out: dict[str, dict[str, Any]] = {}
    for r in tasks:
        j = out.setdefault(r["job"], {"start": float("inf"), "end": float("-inf"), "seqs": {}})
        seq = j["seqs"].setdefault(int(r.get("seq") or 0), [float("inf"), float("-inf")])
        t = (r["ts"] - t0) / scale
        if r["kind"] == "task_start":
            j["start"], seq[0] = min(j["start"], t), min(seq[0], t)
        else:
            j["end"], seq[1] = max(j["end"], t), max(seq[1], t)
    return out


def _overlap(seqs: dict[int, list[float]]) -> float | None:
    """How much of the shorter of two sequences ran while the other did (1 = fully parallel)."""
    if len(seqs) < 2:
        return None
    (a0, a1), (b0, b1) = list(seqs.values())[:2]
    shorter = min(a1 - a0, b1 - b0)
    return round(max(0.0, min(a1, b1) - max(a0, b0)) / shorter, 3) if shorter > 0 else None


def _makespan(spans: dict[str, dict[str, Any]]) -> float:
    return max((s["end"] for s in spans.values()), default=0.0) - min((s["start"] for s in spans.values()),
                                                                        default=0.0)


def summarize(res: dict[str, Any], jobs: Sequence[Job]) -> dict[str, Any]:
    scale = res["time_scale"]
    sides = {"agents": _spans(res["agents"], scale), "central": _spans(res["central"], scale),
             "ideal": _spans(res["ideal"], 1.0)}
    per_job = []
    for job in jobs:
        row: dict[str, Any] = {"job": job.id, "sequences": len(job.sequences), "tasks": len(job.tasks)}
        for side, spans in sides.items():
            s = spans.get(job.id)
            if s is None:
                row[f"{side}_span_s"] = None
                continue
            row[f"{side}_start_s"] = round(s["start"], 3)
            row[f"{side}_span_s"] = round(s["end"] - s["start"], 3)
            row[f"{side}_overlap"] = _overlap(s["seqs"])
        per_job.append(row)
    mk = {side: round(_makespan(spans), 3) for side, spans in sides.items()}
    a_check, c_check = check_records(res["agents"]), check_records(res["central"])

    return {"jobs": per_job, "makespan_s": mk,
            "agents_of_ideal": round(mk["ideal"] / mk["agents"], 4) if mk["agents"] else None,
            "central_of_ideal": round(mk["ideal"] / mk["central"], 4) if mk["central"] else None,
            "agents_check": "ok" if a_check.ok else a_check.violations[:20],
            "central_check": "ok" if c_check.ok else c_check.violations[:20],
            "central_overlaps": grant_overlaps(res["grants"]),
            "tasks_run": {"agents": sum(1 for r in res["agents"] if r["kind"] == "task_end" and r.get("ok")),
                          "central": sum(1 for r in res["central"] if r["kind"] == "task_end" and r.get("ok"))}}


def _line(label: str, s: dict[str, Any], out: TextIO) -> None:
    mk = s["makespan_s"]
    print(f"  {label}: makespan agents {mk['agents']:.2f} s ({100 * (s['agents_of_ideal'] or 0):.1f}% of ideal), "
          f"central {mk['central']:.2f} s ({100 * (s['central_of_ideal'] or 0):.1f}%), ideal {mk['ideal']:.2f} s; "
          f"check agents {'ok' if s['agents_check'] == 'ok' else 'FAILED'}, central "
          f"{'ok' if s['central_check'] == 'ok' else 'FAILED'}", file=out, flush=True)


# -- the benches ---------------------------------------------------------------------------------------------


async def bench_fig9(*, nodes: int = 100, robots: int | None = None, time_scale: float = 0.05,
                     policy: str | None = None, out: TextIO = sys.stdout,
                     records_out: dict[str, Any] | None = None) -> dict[str, Any]:
    jobs = fig9_jobs()
    print(f"bench fig9: {nodes} nodes, 6 jobs (J1, J6 sequential; J2..J5 two independent sequences)",
          file=out, flush=True)
    with tempfile.TemporaryDirectory(prefix="teop-fig9-") as tmp:
        site = build_site(emulation_site_dict(nodes, 5, robots=robots, policy=policy, name=f"bench-fig9-{nodes}"),
                          Path(tmp))
        res = await run_both(site, jobs, time_scale=time_scale, label="fig9", out=out)
    s = summarize(res, jobs)
    mixed = [j for j in s["jobs"] if j["sequences"] == 2]
    s.update({"bench": "fig9", "nodes": nodes, "robots": len(site.robot_nodes), "time_scale": time_scale,
              "task_s": TASK_SECONDS, "policy": site.migration.policy, "paper": PAPER_FIG9,
              "mixed_overlap_median": {side: _med([j.get(f"{side}_overlap") for j in mixed])
                                       for side in ("agents", "central", "ideal")}})
    _line("fig9", s, out)
    print(f"  two sequences of a mixed job ran at once for a median {s['mixed_overlap_median']} of the "
          "shorter one (agents, central, ideal)", file=out, flush=True)
    if records_out is not None:
        records_out.update(res)
    return s


async def bench_pipelines(*, nodes: int = 100, parallel_tasks: int = 5, parallel_jobs_n: int = 4,
                          pipes: int = 3, stages: int = 4, shared: int = 2, per_pipe: int = 4,
                          robots: int | None = None, time_scale: float = 0.05, policy: str | None = None,
                          out: TextIO = sys.stdout) -> dict[str, Any]:
    print(f"bench pipelines: (a) {parallel_jobs_n} jobs of {parallel_tasks} independent tasks; (b) {pipes} "
          f"pipelines of {stages} stages sharing stage {shared}, {per_pipe} jobs each", file=out, flush=True)
    result: dict[str, Any] = {"bench": "pipelines", "nodes": nodes, "time_scale": time_scale,
                              "task_s": TASK_SECONDS, "paper": PAPER_PARALLEL}
    with tempfile.TemporaryDirectory(prefix="teop-pipes-") as tmp:
        n_robots = robots if robots is not None else parallel_tasks
        site = build_site(emulation_site_dict(nodes, 0, robots=n_robots, policy=policy, name="bench-parallel",
                                              task_specs=parallel_specs(parallel_tasks, TASK_SECONDS)), Path(tmp))
        jobs = parallel_jobs(parallel_tasks, parallel_jobs_n)
        a = summarize(await run_both(site, jobs, time_scale=time_scale, label="parallel", out=out), jobs)
        a.update({"robots": n_robots, "tasks": parallel_tasks, "jobs_n": parallel_jobs_n,
                  "paper_m_times_t_s": parallel_jobs_n * TASK_SECONDS})
        _line("(a) parallel", a, out)
        print(f"      the paper's m * t = {a['paper_m_times_t_s']:.1f} s", file=out, flush=True)
        n_robots = robots if robots is not None else 2 * pipes
        site = build_site(emulation_site_dict(nodes, 0, robots=n_robots, policy=policy, name="bench-shared",
                                              task_specs=shared_specs(pipes, stages, shared, TASK_SECONDS)),
                          Path(tmp))
        jobs = shared_jobs(pipes, stages, per_pipe)
        b = summarize(await run_both(site, jobs, time_scale=time_scale, label="shared", out=out), jobs)
        # a lower bound: the shared resource serves every job once, after the stages before it
        bound = (len(jobs) + stages - 1) * TASK_SECONDS if shared else 0.0
        b.update({"robots": n_robots, "pipes": pipes, "stages": stages, "shared_stage": shared,
                  "per_pipe": per_pipe, "shared_resource_bound_s": bound,
                  "per_pipeline_makespan_s": {side: _per_pipe(b["jobs"], side) for side in ("agents", "central", "ideal")}})
        _line("(b) shared", b, out)
    result["parallel"], result["shared"] = a, b
    return result


def _per_pipe(rows: Sequence[dict[str, Any]], side: str) -> dict[str, float]:
    out: dict[str, list[float]] = {}
    for r in rows:
        if r.get(f"{side}_span_s") is None:
            continue
        out.setdefault(r["job"].split(".")[0], []).append(r[f"{side}_start_s"] + r[f"{side}_span_s"])
    return {p: round(max(v), 3) for p, v in out.items()}


def _med(xs: Sequence[float | None]) -> float | None:
    good = [x for x in xs if x is not None]
    return round(statistics.median(good), 3) if good else None


# -- CLI -----------------------------------------------------------------------------------------------------


def add_parsers(bsub: Any) -> None:
    """``teop bench fig9``, ``teop bench pipelines`` and ``teop bench all`` (registered by cli.py)."""
    for name, helptext in (("fig9", "Fig. 9: jobs of sequential and independent tasks"),
                           ("pipelines", "Section 5.5: parallel tasks and pipelines sharing a resource"),
                           ("all", "every paper experiment, written up as DIR/report.md with PNGs")):
        p = bsub.add_parser(name, help=helptext, description=helptext + "; agents, central scheduler and "
                                                                        "the ideal schedule side by side.")
        p.add_argument("--nodes", type=cliargs.count, default=100)
        p.add_argument("--time-scale", type=cliargs.ranged("time_scale"), default=0.05, metavar="X")
        p.add_argument("--policy", choices=("conscientious", "guided"), default=None,
                       help="the agents' walk (default: the site default)")
        if name == "all":
            p.add_argument("--out", type=Path, required=True, metavar="DIR")
            p.add_argument("--quick", action="store_true", help="smaller runs (a minute or two)")
            p.add_argument("--sweep", action="store_true",
                           help="also the central server's saturation sweep (teop bench central --sweep)")
        else:
            p.add_argument("--json", type=Path, metavar="FILE")
            p.add_argument("--plot", type=Path, metavar="FILE.png")


async def run_cli(args: Any, out: TextIO = sys.stdout) -> int:
    if args.bench == "all":
        return await bench_all(args.out, nodes=args.nodes, time_scale=args.time_scale, policy=args.policy,
                               quick=args.quick, sweep=args.sweep, out=out)
    if args.bench == "fig9":
        recs: dict[str, Any] = {}
        data = await bench_fig9(nodes=args.nodes, time_scale=args.time_scale, policy=args.policy, out=out,
                                records_out=recs)
        if args.plot:
            plot_fig9(recs, args.plot)
        ok = _ok(data)
    else:
        data = await bench_pipelines(nodes=args.nodes, time_scale=args.time_scale, policy=args.policy, out=out)
        if args.plot:
            plot_pipelines(data, args.plot)
        ok = _ok(data["parallel"]) and _ok(data["shared"])
    if args.json:
        write_json(args.json, data)
    return 0 if ok else 1


def _ok(s: dict[str, Any]) -> bool:
    return s["agents_check"] == "ok" and s["central_check"] == "ok" and not s["central_overlaps"]


def plot_fig9(res: dict[str, Any], out: str | Path) -> Path:
    """Fig. 9 as Gantt charts by job: agents, central scheduler, ideal."""
    ideal = [dict(r, ts=r["ts"] * res["time_scale"]) for r in res["ideal"]]  # on the runs' wall-clock scale
    return draw_runs([("mobile agents", res["agents"]), ("central server", res["central"]),
                      ("greedy schedule, zero overhead", ideal)], out, by="robot", clock="wall")


def plot_pipelines(data: dict[str, Any], out: str | Path) -> Path:
    import matplotlib  # here: ~0.5 s to import, only the plots need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    labels = ["(a) parallel", "(b) shared stage"]
    sides = [("agents", "#1f77b4"), ("central", "#d62728"), ("ideal", "#7f7f7f")]
    for i, (side, colour) in enumerate(sides):
        vals = [data["parallel"]["makespan_s"][side], data["shared"]["makespan_s"][side]]
        ax.bar([x + 0.27 * (i - 1) for x in range(2)], vals, width=0.25, color=colour, label=side)
    ax.axhline(data["parallel"]["paper_m_times_t_s"], xmax=0.5, color="k", linestyle=":", label="paper m*t")
    ax.set_xticks(range(2))
    ax.set_xticklabels(labels)
    ax.set_ylabel("makespan (site s)")
    ax.legend(fontsize=8)
    ax.grid(axis="y", linestyle=":", linewidth=0.5)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


# -- teop bench all ----------------------------------------------------------------------------------------


def _fmt(x: Any, nd: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}f}".rstrip("0").rstrip(".") if x == x else "-"
    return str(x)


def _table(head: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |",
            *("| " + " | ".join(_fmt(c) for c in r) + " |" for r in rows), ""]


def _pipeline_md(pipe: dict[str, Any]) -> list[str]:
    """The report's pipeline section (Section 7.2, Fig. 6)."""
    md = ["## Pipeline speedup (Section 7.2, Fig. 6)", "",
          f"4 jobs of 4 tasks of {pipe['task_seconds']} s on timed robots; the paper's figures are its NXT "
          "robots'.", ""]
    md += _table(["robots", "makespan s", "speedup", "ideal", "of ideal", "paper", "hand-over p50 ms"],
                 [(r["robots"], r["makespan_s"], r["speedup"], r["ideal_speedup"], r["ratio_to_ideal"],
                   PAPER_SPEEDUP.get(r["robots"]), r["handover_overhead_ms"]["median"]) for r in pipe["results"]])
    md += ["![pipeline](pipeline.png)", ""]
    return md


def _central_md(cen: dict[str, Any]) -> list[str]:
    """The report's central-scheduler section (Section 7.1.1, Fig. 3)."""
    md = ["## Mobile agents against a central scheduler (Section 7.1.1, Fig. 3)", "",
          f"{cen['nodes']} nodes, {cen['robots']} robots, {cen['jobs_per_batch']} jobs per batch, tasks of "
          f"{TASK_SECONDS} s, policy {cen['policy']}. Messages: queries, replies and puts counted at the "
          "transport boundary, event log apart.", "", f"Paper: {PAPER_FIG3}", ""]
    md += _table(["tasks/job", "agents s/task", "central s/task", "agents/central", "agents msgs/task",
                  "central msgs/task", "agents hops/task"],
                 [(r["tasks_per_job"], r["agents_s_per_task"], r["central_s_per_task"], r["agents_over_central"],
                   r["agents_msgs_per_task"], r["central_msgs_per_task"], r["agents_hops_per_task"])
                  for r in cen["rows"]])
    md += [f"Verdict: {cen['verdict']}. Checks: agents {_fmt(cen['agents_check'])}, central "
           f"{_fmt(cen['central_check'])}.", "", "![central](central.png)", ""]
    return md


def _sweep_md(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The report's central sweep: where the central server saturates."""
    md = ["### Where the central server saturates", "",
          "3R jobs of R tasks on R robots, tasks of d real seconds (offered R/d tasks/s); the server "
          "in its own process, its robots in two others; the agents' hosts in two worker processes.", ""]
    md += _table(["robots", "task ms", "offered/s", "central/s", "server % core", "server ms CPU/task",
                  "robots' processes %", "agents/s", "J_Dist process %", "hosts' processes %"],
                 [(r["robots"], r["task_s"] * 1e3, r["offered_tasks_per_s"], r["central_tasks_per_s"],
                   r["central_server_cpu_pct"], r["central_server_cpu_ms_per_task"],
                   r["central_robot_processes_cpu_pct"], r["agents_tasks_per_s"],
                   r["agents_jdist_process_cpu_pct"], r["agents_host_processes_cpu_pct"]) for r in rows])
    md += ["Percentages are of one core (200% = both cores of a 2-core machine).", ""]
    md += ["![sweep](sweep.png)", ""]
    return md


def _fig9_md(f9: dict[str, Any]) -> list[str]:
    """The report's Fig. 9 section (Section 7.2): sequential and independent tasks in one job."""
    md = ["## Sequential and independent tasks in one job (Section 7.2, Fig. 9)", "", f"Paper: {PAPER_FIG9}", ""]
    md += _table(["job", "sequences", "agents span s", "central span s", "ideal span s", "agents overlap",
                  "central overlap", "ideal overlap"],
                 [(j["job"], j["sequences"], j.get("agents_span_s"), j.get("central_span_s"), j.get("ideal_span_s"),
                   j.get("agents_overlap"), j.get("central_overlap"), j.get("ideal_overlap")) for j in f9["jobs"]])
    md += [f"Makespan: agents {f9['makespan_s']['agents']} s, central {f9['makespan_s']['central']} s, ideal "
           f"{f9['makespan_s']['ideal']} s. Overlap: the share of the shorter sequence of a mixed job that ran "
           "while the other did (1 = fully parallel); median over J2..J5: "
           + ", ".join(f"{k} {_fmt(v)}" for k, v in f9["mixed_overlap_median"].items())
           + ". J_Dist holds a resource from the release of the agent that needs it until that agent is "
           "back, so a mixed job's second sequence (T4, T5) waits for the previous job's T4 and T5 agents; "
           "the central scheduler grants psi4 at the moment a robot asks for it.", "", "![fig9](fig9.png)", ""]
    return md


def _pipelines_md(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The report's Section 5.5 table: parallel tasks (a) and pipelines sharing a resource (b)."""
    md = ["## Parallel tasks and pipelines sharing a resource (Section 5.5)", "", f"Paper: {PAPER_PARALLEL}", ""]
    md += _table(["case", "robots", "agents makespan s", "central makespan s", "ideal s", "paper / bound s",
                  "agents of ideal"],
                 [(f"(a) {a['jobs_n']} jobs x {a['tasks']} independent tasks", a["robots"], a["makespan_s"]["agents"],
                   a["makespan_s"]["central"], a["makespan_s"]["ideal"], a["paper_m_times_t_s"], a["agents_of_ideal"]),
                  (f"(b) {b['pipes']} pipelines x {b['stages']} stages, stage {b['shared_stage']} shared",
                   b["robots"], b["makespan_s"]["agents"], b["makespan_s"]["central"], b["makespan_s"]["ideal"],
                   b["shared_resource_bound_s"], b["agents_of_ideal"])])
    return md


async def bench_all(out_dir: Path, *, nodes: int = 100, time_scale: float = 0.05, policy: str | None = None,
                    quick: bool = False, sweep: bool = False, out: TextIO = sys.stdout,
                    pipeline_task_s: float | None = None, central_tasks: Sequence[int] | None = None,
                    central_jobs: int = 10, pipeline_robots: Sequence[int] = (1, 2, 3, 4)) -> int:
    """Every paper experiment; ``out_dir/report.md`` with tables and PNGs, JSON beside them.

    ``pipeline_task_s``, ``pipeline_robots``, ``central_tasks`` and ``central_jobs`` shrink the
    runs (tests)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.strftime("%Y-%m-%d %H:%M:%S")
    t0 = time.monotonic()
    cmd = f"teop bench all --out {out_dir} --nodes {nodes} --time-scale {time_scale}" + \
        (f" --policy {policy}" if policy else "") + (" --quick" if quick else "") + (" --sweep" if sweep else "")
    md = ["# teop-hw against the paper's experiments", "",
          f"`{cmd}`, started {started}. Every figure is measured in this run on this machine "
          "(under whatever else it was running); re-run the command to re-measure. Site seconds "
          "are wall-clock seconds divided by the time scale, comparable with the paper's 2 s tasks.", ""]

    print("== pipeline (Section 7.2, Fig. 6)", file=out, flush=True)
    pipe = await bench_pipeline(list(pipeline_robots), jobs=4, tasks=4,
                                task_seconds=pipeline_task_s or (0.2 if quick else 0.5),
                                events_dir=None, out=out)
    write_json(out_dir / "pipeline.json", pipe)
    plot_pipeline(pipe, out_dir / "pipeline.png")
    md += _pipeline_md(pipe)

    print("== central (Section 7.1.1, Fig. 3)", file=out, flush=True)
    cen = await bench_central(central_tasks or ([5, 10, 20] if quick else [5, 10, 20, 30, 50]), nodes=nodes,
                              jobs=central_jobs, time_scale=time_scale, policy=policy, out=out)
    write_json(out_dir / "central.json", cen["rows"])
    write_json(out_dir / "central.full.json", cen)
    plot_central(cen, out_dir / "central.png")
    md += _central_md(cen)
    if sweep:
        print("== central sweep", file=out, flush=True)
        rows = await bench_sweep([10, 40], [0.05, 0.01, 0.002], nodes=nodes, policy=policy, out=out)
        write_json(out_dir / "sweep.json", rows)
        plot_sweep(rows, out_dir / "sweep.png")
        md += _sweep_md(rows)

    print("== fig9 (Section 7.2, Fig. 9)", file=out, flush=True)
    recs: dict[str, Any] = {}
    f9 = await bench_fig9(nodes=nodes, time_scale=time_scale, policy=policy, out=out, records_out=recs)
    write_json(out_dir / "fig9.json", f9)
    plot_fig9(recs, out_dir / "fig9.png")
    md += _fig9_md(f9)

    print("== pipelines (Section 5.5)", file=out, flush=True)
    pl = await bench_pipelines(nodes=nodes, time_scale=time_scale, policy=policy, out=out)
    write_json(out_dir / "pipelines.json", pl)
    plot_pipelines(pl, out_dir / "pipelines.png")
    a, b = pl["parallel"], pl["shared"]
    md += _pipelines_md(a, b)
    md += ["![pipelines](pipelines.png)", "",
           f"Total bench time {time.monotonic() - t0:.0f} s.", ""]
    (out_dir / "report.md").write_text("\n".join(md))
    print(f"report: {out_dir / 'report.md'}", file=out, flush=True)
    ok = (all(r["check"] == "ok" for r in pipe["results"]) and cen["agents_check"] == "ok"
          and cen["central_check"] == "ok" and _ok(f9) and _ok(a) and _ok(b))
    return 0 if ok else 1
