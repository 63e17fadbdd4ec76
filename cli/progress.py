"""Stage timing and progress on stderr (the only place photostereo talks while working)."""

from __future__ import annotations

import sys
import time
from contextlib import contextmanager


class Progress:
    """Reports stages and their wall times on stderr unless quiet; keeps the timings."""

    def __init__(self, quiet: bool = False, stream=None):
        self.quiet = quiet
        self.stream = stream or sys.stderr
        self.timings: dict[str, float] = {}

    def say(self, message: str) -> None:
        if not self.quiet:
            print(f"photostereo: {message}", file=self.stream, flush=True)

    @contextmanager
    def stage(self, name: str, what: str):
        """Time a stage; print ``what`` when it starts and its wall time when it ends."""
        self.say(f"{what} ...")
        start = time.perf_counter()
        yield self
        self.timings[name] = time.perf_counter() - start
        self.say(f"{what}: {self.timings[name]:.2f} s")

    def fraction(self, label: str):
        """A ``callback(done, total)``: a progress bar with the time remaining on a terminal
        (tqdm), else a line at most every 10% (logs stay short)."""
        if not self.quiet and getattr(self.stream, "isatty", lambda: False)():
            return _TerminalBar(label, self.stream)
        last = [-1]

        def report(done: int, total: int) -> None:
            pct = int(100 * done / max(total, 1)) // 10 * 10
            if pct != last[0]:
                last[0] = pct
                self.say(f"  {label} {pct}%")

        return report


class _TerminalBar:
    """``callback(done, total)`` drawing a tqdm bar on a terminal; closed when done reaches total."""

    def __init__(self, label: str, stream):
        self.label, self.stream, self.bar = label, stream, None

    def __call__(self, done: int, total: int) -> None:
        from tqdm import tqdm

        if self.bar is None:
            self.bar = tqdm(total=total, desc=f"photostereo:   {self.label}", file=self.stream, leave=False,
                            unit="", dynamic_ncols=True)
        self.bar.update(done - self.bar.n)
        if done >= total:
            self.bar.close()


def warn_unconverged(estimate) -> None:
    """Warn when some pixels of a rough fit stopped at the iteration limit, with the count."""
    import warnings

    from photostereo.errors import PhotostereoWarning

    converged = getattr(estimate, "converged", None)
    if converged is None:
        return
    valid = estimate.valid
    stopped = int((valid & ~converged).sum())
    if stopped:
        warnings.warn(f"{stopped} of {int(valid.sum())} pixels ({100 * stopped / max(int(valid.sum()), 1):.1f}%) "
                      f"stopped at the iteration limit before converging; --max-iter raises it "
                      f"(report.json: estimation)", PhotostereoWarning)


# Where each command's report.json keeps the integration's figures, for the warnings to name them:
# reconstruct under "integration", integrate at the top.
INTEGRATION_KEYS = {"reconstruct": "integration.", "integrate": ""}


def warn_integration_parts(integration, method: str, command: str = "reconstruct") -> None:
    """Warn when the integrated pixels form separate parts, whose relative heights the normals do not tell.

    ``command`` (a key of :data:`INTEGRATION_KEYS`) says whose report.json the warning sends
    the reader to.
    """
    import warnings

    from photostereo.errors import PhotostereoWarning

    count = getattr(integration, "components", 1)
    if integration is None or count <= 1:
        return
    sizes = ", ".join(str(n) for n in integration.component_pixels)
    listed = len(integration.component_pixels)
    largest = "" if count == listed else f"the largest {listed}: "
    offsets = {"dct": "set by flat ground across the gaps", "fc": "set by flat ground across the gaps",
               "perspective": "each at the mean depth", "perspective-bilateral": "each at the mean depth"}
    warnings.warn(f"integration ({method}): the integrated pixels form {count} separate parts ({largest}"
                  f"{sizes} pixels); the normals do not tell how high they lie relative to one another, so their "
                  f"offsets in the height map and mesh are arbitrary "
                  f"({offsets.get(integration.method, 'each of zero mean height')}; report.json: "
                  f"{INTEGRATION_KEYS[command]}components)",
                  PhotostereoWarning)


def warn_integration_unconverged(integration, method: str, command: str = "reconstruct") -> None:
    """Warn when the normal integration stopped short of its tolerance (its height is then off); ``command``
    as :func:`warn_integration_parts`'."""
    import warnings

    from photostereo.errors import PhotostereoWarning

    if integration is not None and getattr(integration, "converged", True) is False:
        tolerance = "" if integration.tolerance is None else f" {integration.tolerance:g}"
        warnings.warn(f"integration ({method}) stopped after {integration.iterations} iterations short of its "
                      f"tolerance{tolerance}: the height map and mesh may be off (report.json: "
                      f"{INTEGRATION_KEYS[command]}converged, {INTEGRATION_KEYS[command]}residual)",
                      PhotostereoWarning)


def warn_mirrored_truth(stack, normals, what: str = "the normals") -> None:
    """Warn when ``normals`` ((H, W, 3) float) fit the stack's ground truth far better mirrored: the
    lights or the ground truth are then in another frame, and every error figure measures that."""
    import warnings

    from photostereo.errors import PhotostereoWarning
    from photostereo.evaluate import mirrored_frame_hint

    if stack.normals_gt is None:
        return
    hint = mirrored_frame_hint(normals, stack.normals_gt, stack.mask, what)
    if hint is not None:
        truth = stack.source.get("normals_gt") or "the ground truth"
        warnings.warn(f"{truth}: {hint}", PhotostereoWarning)
