"""What every benchmark section shares: the machine, timing, the methods and scoring.

Timings are wall-clock medians of repeated runs (the machine is shared and
noisy); methods compared with each other are measured in the same process, one
after another, and reported as ratios as well as seconds.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import platform
import signal
import subprocess
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
QUICK_RESULTS = RESULTS / "tmp" / "quick"
"""Quick runs (CI smoke) write here, an ignored folder, so they never replace the full results."""

BAD_PIXEL_DEG = 10.0
"""A pixel whose normal is off by more than this counts as failed (trusted or not)."""

BREAK_MEAN_DEG = 3.0
"""A method breaks where its mean angular error over its valid pixels passes this..."""

BREAK_FAILURE = 0.10
"""...or where more than this fraction of pixels failed (flagged, unconverged or bad)."""


# ------------------------------------------------------------------------ machine


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def _blas() -> str:
    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        return f"{blas.get('name')} {blas.get('version')}"
    except Exception:  # numpy's config layout varies between releases
        return "unknown"


def _git_revision() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return rev + ("+uncommitted changes" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def machine_info() -> dict:
    """The machine and software the numbers were measured on."""
    import scipy

    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "cores_available": affinity,
        "memory_gib": _memory_gib(),
        "os": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "blas": _blas(),
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS") or os.environ.get("OMP_NUM_THREADS") or "default",
        "load_average": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
        "git": _git_revision(),
        "date": time.strftime("%Y-%m-%d %H:%M %Z"),
    }


# -------------------------------------------------------------------------- files


def data_root() -> Path | None:
    """The real-data folder ($PHOTOSTEREO_DATA, default ../shared/data), or None when absent."""
    root = Path(os.environ.get("PHOTOSTEREO_DATA", REPO.parent / "shared" / "data"))
    return root if root.is_dir() else None


def _clean(value):
    """JSON-safe copy: numpy scalars to Python, NaN and inf to None."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.part")
    tmp.write_text(json.dumps(_clean(data), indent=1) + "\n")
    tmp.replace(path)


def read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


# ------------------------------------------------------------------------- timing


class Timeout(Exception):
    """A benchmarked call ran past its time limit."""


@contextmanager
def time_limit(seconds: float | None):
    """Raise :class:`Timeout` in the block after ``seconds`` (main thread, POSIX).

    The solvers iterate in Python, so the alarm lands between numpy calls; a
    benchmark therefore records a hang as a timeout instead of hanging.
    """
    if not seconds or not hasattr(signal, "setitimer"):
        yield
        return

    def alarm(signum, frame):
        raise Timeout(f"ran past {seconds:.0f} s")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


class Deadline:
    """A section's time budget: what is left of it bounds each run, and past it work is skipped."""

    def __init__(self, seconds: float | None):
        self.seconds = seconds
        self.start = time.perf_counter()

    def remaining(self) -> float | None:
        return None if self.seconds is None else self.seconds - (time.perf_counter() - self.start)

    def expired(self) -> bool:
        left = self.remaining()
        return left is not None and left <= 0

    def limit(self, per_run: float | None) -> float | None:
        """The time limit of the next run: ``per_run``, cut to what is left (at least 1 s)."""
        left = self.remaining()
        if left is None:
            return per_run
        return max(1.0, left if per_run is None else min(per_run, left))


def timed(fn, *args, **kwargs):
    """(result, seconds) of one call."""
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def loglog_slope(x, y) -> float | None:
    """Exponent b of the least-squares fit y = a x^b on positive values (None if < 2 points)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = (x > 0) & (y > 0) & np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 2:
        return None
    return float(np.polyfit(np.log(x[ok]), np.log(y[ok]), 1)[0])


def pareto_front(seconds, errors) -> list[bool]:
    """Which points no other point beats in both time and error (both smaller is better)."""
    t, e = np.asarray(seconds, float), np.asarray(errors, float)
    ok = np.isfinite(t) & np.isfinite(e)
    front = []
    for i in range(len(t)):
        if not ok[i]:
            front.append(False)
            continue
        dominated = ok & (t <= t[i]) & (e <= e[i]) & ((t < t[i]) | (e < e[i]))
        front.append(not dominated.any())
    return front


# ------------------------------------------------------------------------ methods


def rough_solver_available() -> bool:
    """Whether the Oren-Nayar solver module is installed."""
    return importlib.util.find_spec("photostereo.estimate.oren_nayar") is not None


@dataclass(frozen=True)
class Method:
    """One way of estimating normals: a model, a roughness mode and an iteration budget."""

    model: str
    roughness_mode: str = "scene"
    max_iter: int | None = None

    @property
    def rough(self) -> bool:
        return self.model not in ("lambertian", "lambertian-robust")

    @property
    def label(self) -> str:
        if not self.rough or self.model == AUTO:
            return self.model
        budget = "" if self.max_iter is None else f" it{self.max_iter}"
        return f"{self.model} {self.roughness_mode}{budget}"

    def estimate(self, stack):
        from photostereo.estimate import estimate_normals

        if not self.rough or self.model == AUTO:
            return estimate_normals(stack, self.model)
        return estimate_normals(stack, self.model, roughness_mode=self.roughness_mode, max_iter=self.max_iter)


AUTO = "auto"
"""Automatic model selection (issue 8), benchmarked when the estimator offers it."""

LAMBERTIAN_METHODS = (Method("lambertian"), Method("lambertian-robust"))
ROUGH_MODELS = ("oren-nayar", "oren-nayar-full", "fujii", "eon")


def auto_available() -> bool:
    from photostereo.estimate import MODELS

    return AUTO in MODELS


def methods(budgets=(), pixel_mode: bool = True, models=ROUGH_MODELS, auto: bool = True) -> list[Method]:
    """The Lambertian methods, then each rough model per scene (at each budget and the
    default) and per pixel, when the rough solver is installed; then ``auto`` when offered."""
    out = list(LAMBERTIAN_METHODS)
    if not rough_solver_available():
        return out
    for model in models:
        out += [Method(model, "scene", b) for b in budgets]
        out.append(Method(model, "scene"))
        if pixel_mode:
            out.append(Method(model, "pixel"))
    if auto and auto_available():
        out.append(Method(AUTO))
    return out


# ------------------------------------------------------------------------ scoring


def _finite_median(values) -> float | None:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else None


def score(estimate, mask: np.ndarray, normals_gt=None) -> dict:
    """Accuracy and trust figures of one estimate.

    Parameters
    ----------
    estimate : NormalEstimate
    mask : (H, W) bool
        Pixels to score (the stack's mask, or where the truth is defined).
    normals_gt : (H, W, 3) float, optional

    Returns
    -------
    figures : dict
        ``pixels``; ``invalid`` (fraction the solver flagged), ``unconverged``
        (fraction of valid pixels not converged), ``nan_unflagged`` (count of
        valid pixels with a non-finite normal: must be 0); with truth:
        ``mean_deg`` (DiLiGenT protocol, flagged pixels score 90 degrees),
        ``median_deg``, ``mean_valid_deg`` (over valid pixels), ``bad_unflagged``
        (fraction valid but off by more than :data:`BAD_PIXEL_DEG`) and
        ``failure`` (flagged, unconverged or bad); the residual and roughness.
    """
    from photostereo.evaluate import angular_error

    valid = estimate.valid & mask
    finite = np.all(np.isfinite(estimate.normals), axis=-1)
    converged = valid if estimate.converged is None else (estimate.converged & valid)
    pixels = int(mask.sum())
    out = {
        "pixels": pixels,
        "invalid": float((mask & ~valid).sum() / max(pixels, 1)),
        "unconverged": float((valid & ~converged).sum() / max(valid.sum(), 1)),
        "nan_unflagged": int((valid & ~finite).sum()),
        "residual_median": _finite_median(estimate.residual[valid]),
    }
    if estimate.roughness is not None:
        out["roughness_median"] = _finite_median(estimate.roughness[valid])
        out["roughness_p10_p90"] = [float(np.nanpercentile(estimate.roughness[valid], q)) for q in (10, 90)] \
            if valid.any() else None
    scene = estimate.info.get("roughness")
    if isinstance(scene, (int, float)):
        out["roughness_scene"] = float(scene)
    evidence = estimate.info.get("roughness_evidence")
    if evidence is not None and not evidence["admitted"]:  # fitted, then declined as no evidence of roughness
        out["roughness_declined"] = float(evidence["fitted_roughness"])
    for key in ("iterations_mean", "iterations_max", "condition"):
        if key in estimate.info:
            out[key] = estimate.info[key]
    decision = (estimate.info.get("selection") or {}).get("decision")
    if isinstance(decision, dict):  # what automatic model selection chose
        plain = {"lambertian-robust": "lambertian"}
        out["chosen"] = (plain.get(decision.get("model"), decision.get("model"))
                         if decision.get("granularity") == "none"
                         else f"{decision.get('model')} {decision.get('granularity')}")
    if normals_gt is not None:
        err = angular_error(estimate.normals, np.asarray(normals_gt, np.float64), mask)[mask]
        err_valid = err[valid[mask] & finite[mask]]
        bad = valid[mask] & (err > BAD_PIXEL_DEG)
        failed = ~valid[mask] | ~converged[mask] | (err > BAD_PIXEL_DEG)
        out.update(
            mean_deg=float(err.mean()) if err.size else None,
            median_deg=float(np.median(err)) if err.size else None,
            mean_valid_deg=float(err_valid.mean()) if err_valid.size else None,
            p90_valid_deg=float(np.percentile(err_valid, 90)) if err_valid.size else None,
            bad_unflagged=float(bad.sum() / max(pixels, 1)),
            failure=float(failed.sum() / max(pixels, 1)),
        )
    return out


def run_method(method: Method, stack, normals_gt=None, eval_mask=None, limit_s: float | None = None) -> dict:
    """Run one method on a stack under a time limit; never raises.

    Returns
    -------
    record : dict
        ``method`` (label), ``model``, ``roughness_mode``, ``max_iter``,
        ``status`` ("ok", "timeout" or "error"), ``message``, ``seconds`` (a list
        of samples; :func:`add_timing_samples` adds more) and the :func:`score`
        figures when it ran.
    """
    from photostereo.errors import PhotostereoError

    record = {"method": method.label, "model": method.model, "roughness_mode": method.roughness_mode,
              "max_iter": method.max_iter, "status": "ok", "message": None, "seconds": []}
    t0 = time.perf_counter()
    try:
        with time_limit(limit_s):
            estimate = method.estimate(stack)
    except Timeout as exc:
        record.update(status="timeout", message=str(exc), seconds=[time.perf_counter() - t0])
        return record
    except (PhotostereoError, np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
        record.update(status="error", message=f"{type(exc).__name__}: {exc}".splitlines()[0][:200],
                      seconds=[time.perf_counter() - t0])
        return record
    record["seconds"].append(time.perf_counter() - t0)
    record.update(score(estimate, stack.mask if eval_mask is None else eval_mask, normals_gt))
    return record


def add_timing_samples(records: list[dict], methods_: list[Method], stack, samples: int,
                       cheap_s: float, limit_s: float | None = None) -> None:
    """Re-time the cheap methods, interleaved, until each has ``samples`` timings.

    Methods slower than ``cheap_s`` keep their single timing. Round-robin order
    spreads the machine's drifts over all methods alike.
    """
    todo = [(r, m) for r, m in zip(records, methods_) if r["status"] == "ok" and r["seconds"][0] < cheap_s]
    for _ in range(samples - 1):
        for record, method in todo:
            try:
                with time_limit(limit_s):
                    _, seconds = timed(method.estimate, stack)
                record["seconds"].append(seconds)
            except Exception:  # a retiming failure leaves the first figures standing
                continue


def finish_timing(records: list[dict], baseline: str = "lambertian") -> None:
    """Set each record's ``time_s`` (median of its samples) and ``time_ratio`` to the baseline."""
    for r in records:
        r["time_s"] = float(np.median(r["seconds"])) if r["seconds"] else None
    base = next((r["time_s"] for r in records if r["method"] == baseline and r["status"] == "ok"), None)
    for r in records:
        r["time_ratio"] = r["time_s"] / base if base and r["time_s"] is not None else None
