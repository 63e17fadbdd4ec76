"""Run the benchmarks and generate BENCHMARKS.md: ``python -m benchmarks.run [--quick]``.

Full mode (``make bench``) writes the JSON, the PNG charts and the report's
detail pages to ``benchmarks/results/`` and the report's top page to
``BENCHMARKS.md`` (:func:`benchmarks.report.build_report`). Quick mode
(``make bench-quick``, the CI smoke test: small images, a few points per sweep,
a few minutes on 2 cores) writes all of it to ``benchmarks/results/tmp/quick/``,
an ignored folder, so it never replaces the committed full results.

Sections (``--only`` picks some; the report then uses the JSON of the others
from an earlier run): ``speed_accuracy`` (synthetic), ``realdata`` (DiLiGenT,
UW), ``stability``, ``scaling``, ``external`` (the ``bench_*.py`` scripts).
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from benchmarks import external, realdata, scaling, speed_accuracy, stability
from benchmarks.common import QUICK_RESULTS, REPO, RESULTS, machine_info, read_json, write_json
from benchmarks.report import SECTIONS, build_report

RUNNERS = {
    "speed_accuracy": speed_accuracy.run,
    "realdata": realdata.run,
    "stability": stability.run,
    "scaling": scaling.run,
}


def _progress(start: float):
    def say(message: str) -> None:
        print(f"[{time.perf_counter() - start:7.1f} s] {message}", file=sys.stderr, flush=True)

    return say


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes and few points: a smoke test")
    parser.add_argument("--only", nargs="+", choices=SECTIONS, help="run only these sections")
    parser.add_argument("--scripts", nargs="+", metavar="bench_NAME",
                        help="with --only external: run only these scripts, keep the others' earlier results")
    parser.add_argument("--out", type=Path, default=None,
                        help="results folder (default benchmarks/results, or benchmarks/results/tmp/quick with --quick)")
    parser.add_argument("--report", type=Path, default=None,
                        help="Markdown file (default BENCHMARKS.md, or OUT/BENCHMARKS.md for quick or --out runs)")
    args = parser.parse_args(argv)
    out = args.out or (QUICK_RESULTS if args.quick else RESULTS)
    report = args.report or (REPO / "BENCHMARKS.md" if out.resolve() == RESULTS.resolve() else out / "BENCHMARKS.md")
    sections = args.only or list(SECTIONS)
    start = time.perf_counter()
    say = _progress(start)
    command = shlex.join(["python", "-m", "benchmarks.run", *(sys.argv[1:] if argv is None else argv)])
    previous = read_json(out / "run.json") if args.only else None
    run = {"command": command, "quick": args.quick, "results_dir": str(out),
           "machine_start": machine_info(), "sections": sections,
           "elapsed_s": dict((previous or {}).get("elapsed_s", {})),
           # A partial run keeps the other sections' results: say which runs made them.
           "earlier_commands": ([*previous.get("earlier_commands", []), previous["command"]]
                                if previous and previous.get("command") else [])}
    run["elapsed_s"].pop("total", None)
    for name in sections:
        t0 = time.perf_counter()
        say(f"section {name}")
        if name == "external":
            result = external.run(quick=args.quick, progress=say, out_dir=out, scripts=args.scripts,
                                  previous=read_json(out / "external.json") if args.scripts else None)
        else:
            result = RUNNERS[name](quick=args.quick, progress=say)
        run["elapsed_s"][name] = time.perf_counter() - t0
        write_json(out / f"{name}.json", {"quick": args.quick, **result})
    run["elapsed_s"]["total"] = sum(run["elapsed_s"].values())
    run["machine_end"] = machine_info()
    write_json(out / "run.json", run)
    path = build_report(out, report)
    say(f"wrote {path} and the charts in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
