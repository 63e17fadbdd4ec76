"""The other developers' benchmark scripts (``benchmarks/bench_*.py``), run as subprocesses.

Contract with those scripts: ``python -m benchmarks.bench_NAME [--quick]
--output FILE`` (or ``--out FILE``) writes the script's JSON to FILE (a script
that only prints its JSON to stdout works too). Options for a quick run are
taken from :data:`QUICK_ARGS` when listed there, else ``--quick`` when the
script's source mentions it; a script with neither is left out of quick runs.
Each runs under a time limit in its own process, so one failing script cannot
stop the others. A script may offer ``markdown(result) -> str`` for its part
of the report.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.common import REPO, Deadline

EXPECTED = ("bench_oren_nayar", "bench_integration", "bench_calibration", "bench_memory", "bench_speed")
QUICK_ARGS = {"bench_oren_nayar": ["--pixels", "5000", "--repeats", "2", "--reference-pixels", "20"],
              "bench_memory": ["--sizes", "256x192", "--lights", "24"]}
SCRIPT_ENV = {"bench_integration": {"OPENBLAS_NUM_THREADS": "1"}, "bench_depth": {"OPENBLAS_NUM_THREADS": "1"}}
"""Environment of a script beyond ours: bench_integration and bench_depth compare CPU
times with figures measured on one core, which BLAS threads (in SciPy's CG) would inflate."""
LIMIT_S = {"full": 900.0, "quick": 120.0}
"""Time limit of one script."""
BUDGET_S = {"full": 1800.0, "quick": 180.0}
"""Time limit of all scripts together; a script starts only with at least a minute of it left."""


def discover() -> list[str]:
    """Module names of the ``benchmarks/bench_*.py`` scripts present, expected ones first."""
    present = sorted(p.stem for p in (REPO / "benchmarks").glob("bench_*.py"))
    return [m for m in EXPECTED if m in present] + [m for m in present if m not in EXPECTED]


def _arguments(name: str, quick: bool) -> list[str] | None:
    if not quick:
        return []
    if name in QUICK_ARGS:
        return QUICK_ARGS[name]
    source = (REPO / "benchmarks" / f"{name}.py").read_text()
    return ["--quick"] if "--quick" in source else None


def _output_flag(name: str) -> str:
    source = (REPO / "benchmarks" / f"{name}.py").read_text()
    return "--output" if '"--output"' in source or "--output" not in source and '"--out"' not in source else "--out"


def run_script(name: str, output: Path, quick: bool, limit: float | None = None) -> dict:
    """Run one script; return its entry: command, status, elapsed_s, message and result (its JSON)."""
    args = _arguments(name, quick)
    if args is None:
        return {"command": None, "status": "skipped", "message": "no quick mode", "elapsed_s": 0.0, "result": None}
    output.parent.mkdir(parents=True, exist_ok=True)
    output.unlink(missing_ok=True)
    flag = _output_flag(name)
    command = [sys.executable, "-m", f"benchmarks.{name}", *args, flag, str(output)]
    extra_env = SCRIPT_ENV.get(name, {})
    shown = " ".join([*(f"{key}={value}" for key, value in extra_env.items()), "python", "-m", f"benchmarks.{name}",
                      *args, flag, str(output.relative_to(REPO)) if output.is_relative_to(REPO) else str(output)])
    env = {**os.environ, **extra_env, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    limit = limit or LIMIT_S["quick" if quick else "full"]
    start = time.perf_counter()
    entry = {"command": shown, "status": "ok", "message": None, "result": None}
    try:
        proc = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=limit)
    except subprocess.TimeoutExpired:
        entry.update(status="timeout", message=f"ran past {limit:.0f} s")
        proc = None
    entry["elapsed_s"] = time.perf_counter() - start
    if proc is not None and proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()
        entry.update(status="error", message=f"exit status {proc.returncode}: {tail[-1][:300] if tail else ''}")
    if proc is not None and proc.returncode == 0:
        entry["result"] = _read_result(output, proc.stdout)
        if entry["result"] is None:
            entry.update(status="error", message="wrote no JSON")
    return entry


def _read_result(output: Path, stdout: str):
    if output.exists():
        try:
            return json.loads(output.read_text())
        except json.JSONDecodeError:
            return None
    try:
        return json.loads(stdout)
    except json.JSONDecodeError:
        return None


def run(quick: bool = False, progress=print, out_dir: Path | None = None, scripts: list[str] | None = None,
        previous: dict | None = None) -> dict:
    """Every script present, or only ``scripts`` (the others keep their entries from ``previous``).

    Parameters
    ----------
    scripts : list of str, optional
        Module names (``bench_trimming``) to run; the rest are taken from the
        earlier run's ``previous["modules"]`` as they were, command included.
    previous : dict, optional
        The earlier ``external.json``.

    Returns
    -------
    results : dict
        ``modules``: per script its entry (see :func:`run_script`); ``missing``:
        the expected scripts not present.
    """
    out_dir = out_dir or REPO / "benchmarks" / "results"
    mode = "quick" if quick else "full"
    deadline = Deadline(BUDGET_S[mode])
    modules = {}
    kept = (previous or {}).get("modules", {})
    for name in discover():
        if scripts is not None and name not in scripts:
            if name in kept:
                modules[name] = kept[name]
            continue
        if deadline.remaining() < 60:
            modules[name] = {"command": None, "status": "skipped", "message": "the time budget of the scripts ran out",
                             "elapsed_s": 0.0, "result": None}
            continue
        progress(f"external: {name}")
        modules[name] = run_script(name, out_dir / "external" / f"{name}.json", quick, deadline.limit(LIMIT_S[mode]))
        progress(f"  {modules[name]['status']} in {modules[name]['elapsed_s']:.1f} s"
                 + (f": {modules[name]['message']}" if modules[name]["message"] else ""))
    return {"modules": modules, "missing": [m for m in EXPECTED if m not in modules]}
