"""Simulated benchmark: seeded sites from the simulator, scored by ``fleetwatch eval`` for every method.

    python benchmarks/sim_benchmark.py --data bench-data --out bench-out

Generates (once; cached under ``--data``) one dataset per site with the simulator's exporter (clean
reference run; query runs with added / removed / moved objects, lighting and other nuisances, and
change-free frames), then evaluates the ``paper`` preset, the ``default`` preset and the default preset
with every available keypoint backend. Each method runs in its own process (so its peak memory is its
own), all datasets are pooled per method (micro-averaged), and a markdown table is printed and written
to ``OUT/results.md`` (with ``OUT/results.json`` and each dataset's full ``report.md`` beside it).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
# this checkout's code, not whichever fleetwatch the venv has installed (an old commit's worktree run with the
# same venv otherwise scores the installed code); the worker processes inherit it through PYTHONPATH below
sys.path.insert(0, str(ROOT))

from detector.evaluate import fmt, group_table, kind_line  # noqa: E402

# site:nuisance preset[:seed] — three sites, mild and hard nuisances (warehouse seed 2: seed 1 has no object
# the simulator can move in view of the path)
SITES = "office:mild,warehouse:hard:2,plant:mild"


def generate(site: str, nuisances: str, seed: int, frames: int, path: Path) -> float:
    """Export one seeded site with the simulator (skipped when already cached); returns seconds spent."""
    if (path / "dataset.toml").is_file():
        return 0.0
    from agents.sim.export import export_dataset

    t = time.perf_counter()
    print(f"generating {path} (site {site}, nuisances {nuisances}, seed {seed}, {frames} frames per run)",
          file=sys.stderr, flush=True)
    tmp = path.with_name(path.name + ".partial")  # an interrupted export is redone, never half-used
    shutil.rmtree(tmp, ignore_errors=True)
    export_dataset(site, seed, tmp, queries=1, frames=frames, mode="runs", nuisances=nuisances)
    shutil.rmtree(path, ignore_errors=True)
    tmp.rename(path)
    return time.perf_counter() - t


def parse_sites(text: str, seed: int) -> list[tuple[str, str, int]]:
    """``office:mild,warehouse:hard:2`` → [(site, nuisance preset, seed)] (seed defaults to ``--seed``)."""
    out = []
    for item in filter(None, text.split(",")):
        parts = item.split(":")
        out.append((parts[0], parts[1] if len(parts) > 1 else "mild", int(parts[2]) if len(parts) > 2 else seed))
    return out


def methods(backends: list[str] | None) -> list[tuple[str, str, str | None]]:
    """(label, preset, backend) for every method to compare; backend None = the preset's own."""
    from detector.features import BACKENDS
    from detector.presets import DEFAULT_CONF

    out: list[tuple[str, str, str | None]] = [("paper", "paper", None), ("default", "default", None),
                                              ("homography", "homography", None)]  # the first default
    # the paper preset with superpixels standing in for Mask R-CNN (the stand-in it had before): only by --only
    extra = [("paper + regions", "paper+regions", None)]
    for b in backends if backends is not None else list(BACKENDS):
        if b != DEFAULT_CONF["backend"]:  # the default preset's own backend is the "default" row
            out.append((f"default + {b}", "default", b))
    return out + extra


def worker(preset: str, backend: str | None, datasets: list[Path], out: Path, limit: int, threads: int,
           sweep: int, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Evaluate one method on every dataset in this process; pooled and per-dataset numbers."""
    import cv2
    import torch

    from detector.evaluate import evaluate, make_pipeline
    from detector.metrics import summarize
    from fleet.conf import ConfigError

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    conf = {"preset": preset, "backend": backend, "limit": limit, "progress": False, "delta_subset": sweep,
            "panels": 6}
    pconf: dict[str, Any] = dict(extra or {})  # --conf: pipeline settings over the preset's (a variant)
    if "+" in preset:  # "paper+regions": a preset with another segmenter
        preset, seg = preset.split("+", 1)
        pconf["segmenter"] = seg
        conf["preset"] = preset
    try:
        pipeline = make_pipeline({"preset": preset, "backend": backend, "pipeline": pconf})
    except (ConfigError, ImportError, FileNotFoundError, OSError) as e:
        return {"available": False, "reason": str(e).splitlines()[0][:200]}
    scores, trivial, per = [], [], {}
    ms, cannot, wall = [], 0, 0.0
    for ds in datasets:
        r = evaluate(ds, out / ds.name, conf, pipeline=pipeline)
        for fs in r["_scores"]:
            fs.group = f"{ds.name}/{fs.group}"  # per dataset (site + nuisance) in the pooled breakdown
        scores += r["_scores"]
        trivial += r["_trivial"]
        cannot += r["metrics"]["cannot_compare_frames"]
        wall += r["wall_s"]
        ms.append((r["timings_ms"].get("compare_total", {}).get("total", 0.0),
                   r["extract_ms"].get("total", 0.0), r["timings_ms"].get("compare_total", {}).get("n", 0)))
        per[ds.name] = {"delta": r["delta"], "delta_source": r["delta_source"], "f1": r["metrics"]["object"]["f1"],
                        "eps": (r.get("calibration") or {}).get("eps"),
                        "method": (r.get("calibration") or {}).get("method_source", ""),
                        "frames": r["frames_scored"], "cannot_compare": r["cannot_compare"],
                        "problems": len(r["problems"])}
    n_cmp = sum(n for _, _, n in ms)
    import resource

    return {
        "available": True, "backend": pipeline.backend.name,
        # eps is calibrated per dataset (camera): its value is in the per-dataset table, not here
        "components": re.sub(r"eps [0-9.]+ px", "eps calibrated per dataset", getattr(pipeline, "components", "")),
        "pooled": summarize(scores), "trivial": summarize(trivial, by_group=False),
        "per_dataset": per, "cannot_compare": cannot, "wall_s": wall,
        "ms_per_frame": (sum(a for a, _, _ in ms) / n_cmp) if n_cmp else None,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def table(results: dict[str, dict[str, Any]], n_frames: int, command: str) -> str:
    lines = [f"Command: `{command}`", "",
             f"{n_frames} scored query frames pooled over all datasets; object-level scores are one-to-one box "
             "matching at IoU ≥ 0.3 (definitions: `fleetwatch eval`'s report.md).", "",
             "| method | backend | P | R | F1 | frame acc. | false regions / frame | false alarms / change-free frame "
             "| pixel IoU | tolerant F1 | cannot compare | ms / frame (compare) | peak RSS MB |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    trivial = None
    for label, r in results.items():
        if not r.get("available"):
            lines.append(f"| {label} | not available: {r.get('reason', '?')} |" + " |" * 11)
            continue
        m = r["pooled"]
        trivial = trivial or r["trivial"]
        ms = "–" if r["ms_per_frame"] is None else f"{r['ms_per_frame']:.0f}"
        lines.append(
            f"| {label} | {r['backend']} | {fmt(m['object']['precision'])} | {fmt(m['object']['recall'])} | "
            f"{fmt(m['object']['f1'])} | {fmt(m['frame_accuracy'], True)} | {fmt(m.get('false_regions_per_frame'))} | "
            f"{fmt(m['false_alarms_per_change_free_frame'])} | {fmt(m['pixel']['iou'])} | {fmt(m['tolerant']['f1'])} | "
            f"{r['cannot_compare']} | {ms} | {r['peak_rss_mb']:.0f} |")
    if trivial:
        t = trivial
        lines.append(f"| trivial: one full-frame box | – | {fmt(t['object']['precision'])} | "
                     f"{fmt(t['object']['recall'])} | {fmt(t['object']['f1'])} | {fmt(t['frame_accuracy'], True)} | "
                     f"{fmt(t.get('false_regions_per_frame'))} | "
                     f"{fmt(t['false_alarms_per_change_free_frame'])} | {fmt(t['pixel']['iou'])} | "
                     f"{fmt(t['tolerant']['f1'])} | – | – | – |")
    ran = [f"- {label}: {r['components']}" for label, r in results.items() if r.get("components")]
    if ran:
        lines += ["", "Components that ran:", *ran]
    return "\n".join(lines)


def breakdown(label: str, r: dict[str, Any]) -> str:
    """Where a method fails: recall by kind and size, scores by site and by frame tag (nuisance)."""
    m = r["pooled"]
    lines = [f"Breakdown for **{label}** ({r['backend']}):", "", "| group | recall | GT objects |", "|---|---|---|"]
    for title, key in (("kind", "recall_by_kind"), ("size (box area)", "recall_by_size"),
                       ("size label", "recall_by_size_label")):
        for k, v in m[key].items():
            lines.append(f"| {title}: {k} | {fmt(v['recall'])} | {v['n']} |")
    lines += ["", kind_line(m["kind_right"]), "", *group_table(m)]
    lines += ["", "| dataset | Δ | Δ source | DBSCAN eps px | method (check on the clean run) | F1 | frames "
              "| cannot compare |", "|---|---|---|---|---|---|---|---|"]
    for name, d in r["per_dataset"].items():
        cc = "; ".join(f"{k}: {n}" for k, n in d["cannot_compare"].items()) or "0"
        eps = "–" if d.get("eps") is None else f"{d['eps']:.2f}"
        lines.append(f"| {name} | {d['delta']:.2f} | {d['delta_source']} | {eps} | {d.get('method') or '–'} "
                     f"| {fmt(d['f1'])} | {d['frames']} | {cc} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("bench-data"), help="generated datasets are cached here")
    ap.add_argument("--out", type=Path, default=Path("bench-out"), help="reports and results.md go here")
    ap.add_argument("--sites", default=SITES, help="comma-separated SITE:NUISANCES (simulator presets)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--frames", type=int, default=70, help="frames per run and dataset (passed to the exporter)")
    ap.add_argument("--backends", default=None,
                    help="comma-separated backends to run with the default preset (default: all in BACKENDS)")
    ap.add_argument("--only", default=None, help="comma-separated method labels to run (e.g. 'paper,default')")
    ap.add_argument("--limit", type=int, default=0, help="score at most N query frames per dataset (0 = all)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch / OpenCV threads per process (2 oversubscribed a shared 2-core machine badly)")
    ap.add_argument("--sweep", type=int, default=0, help="frames per dataset for the F1-vs-Δ sweep (0 = none)")
    ap.add_argument("--conf", default=None, metavar="JSON",
                    help="pipeline settings merged over every method's preset (a variant, e.g. "
                         "'{\"backend_conf\": {\"depth_confidence\": 0.95}}'); labels gain the JSON")
    ap.add_argument("--worker", nargs=2, metavar=("PRESET", "BACKEND"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    sites = parse_sites(args.sites, args.seed)
    datasets = [args.data / f"{s}-{nz}-seed{sd}-f{args.frames}" for s, nz, sd in sites]
    if args.worker:
        preset, backend = args.worker
        r = worker(preset, None if backend == "-" else backend, datasets, args.out / f"{preset}-{backend}",
                   args.limit, args.threads, args.sweep, json.loads(args.conf) if args.conf else None)
        print(json.dumps(r, default=str))
        return 0
    args.data.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)
    gen_s = {p.name: generate(s, nz, sd, args.frames, p) for (s, nz, sd), p in zip(sites, datasets, strict=True)}
    backends = None if args.backends is None else [b for b in args.backends.split(",") if b]
    todo = methods(backends)
    if args.only:
        keep = set(args.only.split(","))
        todo = [m for m in todo if m[0] in keep]
    results: dict[str, dict[str, Any]] = {}
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads),
           "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])}
    for label, preset, backend in todo:
        t = time.perf_counter()
        cmd = [sys.executable, __file__, "--worker", preset, backend or "-", "--data", str(args.data),
               "--out", str(args.out), "--sites", args.sites, "--seed", str(args.seed), "--frames", str(args.frames),
               "--limit", str(args.limit),
               "--threads", str(args.threads), "--sweep", str(args.sweep)]
        cmd += ["--conf", args.conf] if args.conf else []
        p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT)
        if p.returncode != 0:
            results[label] = {"available": False, "reason": f"crashed: {p.stderr.strip().splitlines()[-1:]}"}
            print(p.stderr[-3000:], file=sys.stderr)
        else:
            results[label] = json.loads(p.stdout.strip().splitlines()[-1])
        results[label]["method_wall_s"] = time.perf_counter() - t
        if args.conf:
            results[f"{label} {args.conf}"] = results.pop(label)
        print(f"{label}: {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)
    n = max((r["pooled"]["frames"] for r in results.values() if r.get("available")), default=0)
    command = "python benchmarks/sim_benchmark.py " + shlex.join(argv if argv is not None else sys.argv[1:])
    text = table(results, n, command.strip())
    for label in ("default", "paper"):
        if results.get(label, {}).get("available"):
            text += "\n\n" + breakdown(label, results[label])
    text += "\n\nDataset generation (s, 0 = cached): " + ", ".join(f"{k} {v:.0f}" for k, v in gen_s.items())
    text += "; evaluation wall time per method (s): " + ", ".join(
        f"{k} {v['method_wall_s']:.0f}" for k, v in results.items()) + "\n"
    print(text)
    (args.out / "results.md").write_text(text)
    (args.out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
