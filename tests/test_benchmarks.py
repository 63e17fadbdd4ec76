"""The benchmark suite: its measuring pieces, and a tiny run end to end into a report."""

from __future__ import annotations

import importlib
import json
import re
import shutil
import time

import numpy as np
import pytest

from benchmarks import common, realdata, report, run, scaling, scenes, speed_accuracy, stability
from benchmarks.common import Method, Timeout, loglog_slope, pareto_front, score, time_limit
from photostereo.estimate import NormalEstimate


def test_pareto_front_keeps_only_undominated_points():
    seconds = [1.0, 2.0, 3.0, 0.5, 2.0, float("nan")]
    errors = [5.0, 1.0, 0.5, 9.0, 2.0, 0.1]
    # (2, 2) is beaten by (2, 1); the NaN time is not a point.
    assert pareto_front(seconds, errors) == [True, True, True, True, False, False]


def test_loglog_slope_recovers_the_exponent():
    x = np.array([10.0, 100.0, 1000.0, 10000.0])
    assert loglog_slope(x, 3.0 * x ** 1.5) == pytest.approx(1.5)
    assert loglog_slope([10.0], [1.0]) is None


def test_time_limit_turns_a_hang_into_a_timeout():
    start = time.perf_counter()
    with pytest.raises(Timeout):
        with time_limit(0.2):
            while True:
                time.sleep(0.01)
    assert time.perf_counter() - start < 2.0


def _estimate(normals, valid, converged=None):
    h, w = valid.shape
    return NormalEstimate(normals=normals.astype(np.float32), albedo=np.ones((h, w, 1), np.float32), valid=valid,
                          residual=np.zeros((h, w), np.float32), converged=converged, info={})


def test_score_counts_silent_nan_flagged_and_bad_pixels():
    gt = np.zeros((2, 3, 3))
    gt[..., 2] = 1.0
    est = gt.copy()
    est[0, 0] = np.nan  # marked valid below: a silent NaN
    est[0, 1] = np.nan  # flagged invalid
    tilt = np.radians(20.0)
    est[0, 2] = [np.sin(tilt), 0.0, np.cos(tilt)]  # valid but 20 degrees off
    valid = np.ones((2, 3), bool)
    valid[0, 1] = False
    converged = np.ones((2, 3), bool)
    converged[1, 0] = False
    fig = score(_estimate(est, valid, converged), np.ones((2, 3), bool), gt)
    assert fig["nan_unflagged"] == 1
    assert fig["invalid"] == pytest.approx(1 / 6)
    assert fig["unconverged"] == pytest.approx(1 / 5)
    assert fig["bad_unflagged"] == pytest.approx(2 / 6)  # the silent NaN scores 90 degrees too
    assert fig["failure"] == pytest.approx(4 / 6)
    # DiLiGenT protocol: the two NaN pixels score 90 degrees each.
    assert fig["mean_deg"] == pytest.approx((90 + 90 + 20) / 6)


def test_run_method_records_errors_instead_of_raising():
    built = scenes.build_scene(scenes.SceneSpec(size=16, light_layout="coplanar", coplanar_deg=0.0))
    assert built.refused and "coplanar" in built.refused
    record = common.run_method(Method("lambertian"), built.stack, built.stack.normals_gt, limit_s=30)
    assert record["status"] == "error" and "PhotostereoError" in record["message"]
    robust = common.run_method(Method("lambertian-robust"), built.stack, built.stack.normals_gt, limit_s=30)
    assert robust["status"] == "ok" and robust["invalid"] == 1.0 and robust["nan_unflagged"] == 0
    assert stability.is_broken(record) and stability.is_broken(robust)


def test_perturbed_lights_are_off_by_exactly_the_angle():
    lights = scenes.synthetic.cone_lights(20, 45.0)
    moved = scenes.perturb_directions(lights, 3.0, seed=1)
    angles = np.degrees(np.arccos(np.clip(np.sum(lights * moved, axis=1), -1, 1)))
    np.testing.assert_allclose(angles, 3.0, atol=1e-9)


def test_scene_factors_do_what_they_say():
    base = scenes.SceneSpec(size=24, lights=16)
    clean = scenes.build_scene(base)
    occluded = scenes.build_scene(base.with_(occluded=0.4))
    saturated = scenes.build_scene(base.with_(saturated=0.3))
    lit = 1 - clean.shadowed
    assert occluded.shadowed == pytest.approx(clean.shadowed + 0.4 * lit, abs=0.05)
    assert saturated.saturated == pytest.approx(0.3 * lit, abs=0.05)
    cap = scenes.build_scene(base.with_(cap_deg=10.0)).stack
    nz = cap.normals_gt[cap.mask][:, 2]
    assert nz.min() >= np.cos(np.radians(10.0)) - 1e-6 and cap.mask.sum() > 300


@pytest.fixture
def tiny(monkeypatch):
    """Benchmark configurations small enough for a unit test."""
    monkeypatch.setitem(speed_accuracy.QUICK, "size", 14)
    monkeypatch.setitem(speed_accuracy.QUICK, "sigmas", [0.0, 0.6])
    monkeypatch.setitem(speed_accuracy.QUICK, "budgets", [2])
    monkeypatch.setitem(stability.QUICK, "size", 14)
    monkeypatch.setattr(stability, "SWEEPS", stability.SWEEPS[:1] + stability.SWEEPS[7:8])
    monkeypatch.setattr(scaling, "QUICK", {"sides": [16, 24, 32], "lights": [6, 12], "fixed_lights": 8,
                                           "fixed_side": 16, "samples": 1, "limit_s": 20.0,
                                           "integration_sides": [16, 24], "budget_s": 60.0})
    few = [Method("lambertian"), Method("lambertian-robust"), Method("oren-nayar", "scene", 2), Method("oren-nayar")]
    monkeypatch.setattr(speed_accuracy, "methods", lambda **kwargs: few)
    monkeypatch.setattr(stability, "methods", lambda **kwargs: few[:2] + few[3:])
    monkeypatch.setattr(importlib.import_module("photostereo.integrate"), "METHODS", ("lsq", "dct"))
    monkeypatch.setattr(realdata, "data_root", lambda: None)
    monkeypatch.setattr(speed_accuracy, "warm_up", lambda methods: None)
    monkeypatch.setattr(stability, "warm_up", lambda methods: None)


def test_quick_run_writes_json_charts_and_a_report_from_them(tiny, tmp_path):
    assert run.main(["--quick", "--only", "speed_accuracy", "realdata", "stability", "scaling",
                     "--out", str(tmp_path)]) == 0
    pages = [tmp_path / "BENCHMARKS.md"] + [tmp_path / f"{name}.md" for name in report.PAGES]
    text = "\n".join(page.read_text() for page in pages)
    run_info = json.loads((tmp_path / "run.json").read_text())
    sa = json.loads((tmp_path / "speed_accuracy.json").read_text())
    st = json.loads((tmp_path / "stability.json").read_text())
    sc = json.loads((tmp_path / "scaling.json").read_text())

    assert run_info["machine_start"]["cpu"] in text and "python -m benchmarks.run --quick" in text
    for section in ("## Machine", "## Speed against accuracy", "## Stability", "## Scaling",
                    "## Real data: Lambertian against Oren–Nayar", "Skipped: real data not found"):
        assert section in text
    # The tables hold the JSON's numbers.
    rough = next(s for s in sa["scenes"] if s["sigma"] == 0.6)
    lam = next(r for r in rough["records"] if r["method"] == "lambertian")
    assert f"| lambertian | {report.fmt(sa['scenes'][0]['records'][0]['mean_deg'])}" in text
    assert report.fmt(lam["mean_deg"]) in text
    assert lam["mean_deg"] > 3.0  # Lambertian least squares is biased on a rough sphere
    assert any(r["pareto"] for r in rough["records"])
    # Every run is accounted for: no NaN normals hide behind a valid flag.
    nan_total, runs = report.silent_nan_count({"speed_accuracy": sa, "stability": st})
    assert runs > 0 and f"{nan_total} in {runs} runs" in text
    coplanar = next(s for s in st["sweeps"] if s["name"] == "coplanar")
    assert coplanar["points"][-1]["loader_refused"] and "The loader refuses the lights at 0" in text
    lsq = next(c for c in sc["curves"]["estimation"] if c["label"] == "lambertian" and c["x_name"] == "pixels")
    assert lsq["time_exponent"] is not None and all(p["peak_mib"] > 0 for p in lsq["points"])
    for png in ("speed_accuracy_synthetic.png", "stability_lights.png", "stability_coplanar.png", "scaling.png"):
        assert (tmp_path / png).stat().st_size > 10_000 and f"({png})" in text


def _row(text: str, first_cell: str, after: str = "") -> list[str]:
    """The cells of the first table row of ``text`` (after the line ``after``) that starts with ``first_cell``."""
    lines = text.splitlines()
    start = lines.index(after) if after else 0
    row = next(line for line in lines[start:] if line.startswith(f"| {first_cell} |"))
    return [cell.strip() for cell in row.strip("|").split("|")]


def test_report_top_page_is_short_and_its_detail_pages_hold_every_table(tmp_path, monkeypatch):
    results = tmp_path / "results"
    shutil.copytree(common.RESULTS, results, ignore=shutil.ignore_patterns("*.png", "*.md", "tmp"))
    charts = importlib.import_module("benchmarks.charts")
    for chart in ("speed_accuracy_chart", "stability_chart", "scaling_chart"):
        # Drawing is not what this test is about: a chart's name is all a page needs.
        monkeypatch.setattr(charts, chart, lambda *args: args[1].name)
    top = report.build_report(results, tmp_path / "BENCHMARKS.md")
    text = top.read_text()
    assert len(text.splitlines()) < 300

    linked = {(top.parent / link).resolve() for link in re.findall(r"\]\(([^)#]+\.md)\)", text)}
    assert linked == {(results / f"{name}.md").resolve() for name in report.PAGES}
    pages = {name: (results / f"{name}.md").read_text() for name in report.PAGES}
    real = json.loads((results / "realdata.json").read_text())
    stacks = [s for s in real["stacks"] if s.get("truth")]
    for method in dict.fromkeys(r["method"] for s in stacks for r in s["records"]):
        errors = [next(r for r in s["records"] if r["method"] == method).get("mean_deg") for s in stacks]
        cells = _row(pages["realdata"], method)[1:1 + len(stacks)]
        assert [cell.rstrip(" ★") for cell in cells] == [report.fmt(e) for e in errors]
    crops = [s for s in stacks if s["kind"] == "diligent-crop"]
    lam_mean = np.mean([next(r for r in s["records"] if r["method"] == "lambertian")["mean_deg"] for s in crops])
    assert _row(text, f"**mean of {len(crops)} crops**")[2] == f"**{report.fmt(float(lam_mean))}**"

    sa = json.loads((results / "speed_accuracy.json").read_text())
    for method in dict.fromkeys(r["method"] for s in sa["scenes"] for r in s["records"]):
        records = [next((r for r in s["records"] if r["method"] == method), {}) for s in sa["scenes"]]
        assert [c.rstrip(" ★") for c in _row(pages["synthetic"], method)[1:]] == [
            report.fmt(r.get("mean_deg")) if r.get("status") == "ok" else r.get("status", "–") for r in records]

    st = json.loads((results / "stability.json").read_text())
    for sweep in st["sweeps"]:
        heads = _row(pages["stability"], sweep["axis"], after=f"### {sweep['title']}")
        for point in sweep["points"]:
            cells = _row(pages["stability"], f"{point['value'] * sweep.get('display_scale', 1.0):g}",
                         after=f"### {sweep['title']}")
            for r in point["records"]:
                if r["status"] == "ok":
                    assert cells[heads.index(r["method"])] == f"{report.fmt(r.get('mean_valid_deg'))}° / " \
                                                              f"{report.pct(r.get('failure', 0))}"

    sc = json.loads((results / "scaling.json").read_text())
    for stage, curves in sc["curves"].items():
        for curve in curves:
            row = f"| {stage} | {curve['label']} | {curve['x_name']} | {report.fmt(curve.get('time_exponent'))} |"
            assert row in pages["scaling"]
    external = json.loads((results / "external.json").read_text())
    for name, entry in external["modules"].items():
        if entry.get("result"):
            assert f"Command: `{entry['command']}`" in pages[report.SCRIPT_PAGES.get(name, "external")]


def test_report_renders_json_it_has_no_renderer_for():
    lines = report.render_generic({"seconds": {"a": 1.23456}, "cases": [{"size": 64, "peak": 0.5}], "ok": True})
    text = "\n".join(lines)
    assert "| seconds.a | 1.235 |" in text and "| 64 | 0.500 |" in text and "| ok | True |" in text


# ------------------------------------------------ bench_integration and the paper's form


def _three_planes(h=32, w=48):
    """Three planes side by side with jumps between them: (height, normals, mask, segment)."""
    from photostereo.synthetic import stepped_planes

    planes = [(0.3, 0.1, 0.0), (-0.3, 0.6, 15.0), (0.2, -0.4, -5.0)]
    surface, segment = stepped_planes((h, w), planes, [w // 3, 2 * w // 3])
    return surface.height, surface.normals, surface.mask, segment


def test_slope_error_is_zero_for_the_true_height_and_charges_a_smoothed_jump():
    from benchmarks.bench_integration import slope_error_deg
    from photostereo.integrate import integrate

    z, normals, mask, _ = _three_planes()
    exact = slope_error_deg(z, normals, mask)
    assert exact["one_sided_mean"] < 1e-6 and exact["one_sided_median"] < 1e-6
    # Central differences are exact on the planes and charge only the two jump lines.
    assert exact["central_median"] < 1e-6 and exact["central_mean"] > 0.1
    # Least squares bends the planes toward each other across the jumps.
    smoothed = slope_error_deg(integrate(normals, mask, method="lsq")[0], normals, mask)
    assert smoothed["one_sided_mean"] > 1.0 and smoothed["central_median"] > 1.0
    # A height outside the mask is never looked at.
    masked = mask.copy()
    masked[:, :4] = False
    garbage = np.where(masked, z, 1e9)
    assert slope_error_deg(garbage, normals, masked)["one_sided_mean"] < 1e-6


def test_paper_form_keeps_the_jumps_and_agrees_with_ours_on_a_smooth_surface():
    from benchmarks.bini_paper import bini_paper
    from photostereo.conventions import gradients_to_normals
    from photostereo.integrate import integrate

    z, normals, mask, segment = _three_planes()
    height, info = bini_paper(normals, mask)
    assert np.isnan(height).sum() == 0 and info["steps"] >= 2
    lsq, _ = integrate(normals, mask, method="lsq")
    ours, _ = integrate(normals, mask, method="bilateral")

    def segment_errors(h):
        return np.array([np.std((h - z)[segment == k]) for k in range(3)])

    # The paper's form beats least squares on every segment, but glues the
    # steeper middle plane's boundary to its neighbour, which ours does not
    # (the reason for our departures, photostereo.integrate.integrate_bilateral).
    paper_errors, lsq_errors, our_errors = (segment_errors(h) for h in (height, lsq, ours))
    assert np.all(paper_errors < lsq_errors)
    assert our_errors[1] < paper_errors[1] / 3
    # A smooth bump, no discontinuity: both forms give the least-squares surface.
    rows, cols = np.mgrid[0:24, 0:30]
    bump = 4.0 * np.exp(-((rows - 12.0) ** 2 + (cols - 15.0) ** 2) / 40.0)
    gy, gx = np.gradient(bump)
    bump_normals = gradients_to_normals(gx, -gy)
    square = np.ones(bump.shape, bool)
    paper, _ = bini_paper(bump_normals, square, tol=1e-8, cg_rtol=1e-10)
    smooth_ours, _ = integrate(bump_normals, square, method="bilateral")
    assert np.sqrt(np.mean((paper - smooth_ours) ** 2)) < 0.02 * np.ptp(smooth_ours)


def test_external_runs_only_the_named_scripts_and_keeps_the_others(monkeypatch, tmp_path):
    from benchmarks import external

    ran = []

    def fake_run_script(name, output, quick, limit=None):
        ran.append(name)
        return {"command": f"run {name}", "status": "ok", "message": None, "elapsed_s": 0.0, "result": {"new": 1}}

    monkeypatch.setattr(external, "run_script", fake_run_script)
    monkeypatch.setattr(external, "discover", lambda: ["bench_a", "bench_b", "bench_c"])
    previous = {"modules": {"bench_a": {"command": "old a", "result": {"old": 1}},
                            "bench_c": {"command": "old c", "result": {"old": 3}}}}
    result = external.run(progress=lambda message: None, out_dir=tmp_path, scripts=["bench_b"], previous=previous)
    assert ran == ["bench_b"]
    assert result["modules"]["bench_a"] == previous["modules"]["bench_a"]
    assert result["modules"]["bench_b"]["result"] == {"new": 1}
    assert result["modules"]["bench_c"]["command"] == "old c"


def test_the_cast_shadow_sweep_is_at_one_percent_noise_and_reaches_thirty_percent_shadowed():
    sweep = next(s for s in stability.SWEEPS if s.name == "cast_shadows")
    spec = stability.BASE.with_(**dict(sweep.base_changes))
    assert spec.noise == 0.01 and sweep.field == "occluded"
    hardest = scenes.build_scene(spec.with_(size=24, occluded=sweep.values[-1]))
    assert hardest.shadowed >= 0.30
    assert set(sweep.quick_values) <= set(sweep.values) and len(sweep.quick_values) <= 2
