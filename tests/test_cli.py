"""The command line: outputs of `reconstruct`, `evaluate`, and one-line errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

from photostereo import synthetic as sy
from photostereo.cli.main import main
from photostereo.io import read_image


@pytest.fixture(scope="module")
def stack_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("stack")
    scene = sy.render(sy.sphere((40, 36)), sy.grid_lights(6, 4), albedo=0.6, channels=3, shadows="cast")
    sy.write_scene(scene, folder)
    return folder


def test_reconstruct_writes_every_file(stack_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["reconstruct", str(stack_dir), "-o", str(out), "--model", "lambertian-robust"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"normals.npy", "normals.png", "albedo.npy", "albedo.png", "height.npy", "mesh.ply",
            "report.json", "valid.npy", "error.npy"} <= names
    normals = np.load(out / "normals.npy")
    assert normals.shape == (40, 36, 3) and normals.dtype == np.float32
    inside = np.isfinite(normals[..., 0])
    assert np.allclose(np.linalg.norm(normals[inside], axis=1), 1, atol=1e-5)
    height = np.load(out / "height.npy")
    assert height.dtype == np.float32 and np.array_equal(np.isfinite(height), inside)
    png = read_image(out / "normals.png")
    assert png.dtype == np.uint16 and png.shape == (40, 36, 3)
    report = json.loads((out / "report.json").read_text())
    assert report["model"] == "lambertian-robust"
    assert set(report["timings_s"]) >= {"load", "normals", "integrate", "mesh", "total"}
    assert report["pixels"]["mask"] == int(inside.sum()) and report["stack"]["lights"] == 24
    assert report["errors_deg"]["mean"] < 0.1
    assert "estimating normals" in capsys.readouterr().err


def test_quiet_and_non_empty_outdir(stack_dir, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "precious.txt").write_text("keep")
    assert main(["reconstruct", str(stack_dir), "-o", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not empty" in err and str(out) in err
    assert [p.name for p in out.iterdir()] == ["precious.txt"]
    assert main(["reconstruct", str(stack_dir), "-o", str(out), "--quiet", "--force"]) == 0
    assert capsys.readouterr().err == ""
    assert not (out / "precious.txt").exists()


def evaluate_missing_free(normals, stack_dir) -> int:
    """Mask pixels of ``normals`` that have a normal."""
    from photostereo.io import read_mask

    mask = read_mask(stack_dir / "mask.png")
    return int(np.isfinite(normals[mask]).all(axis=1).sum())


def test_evaluate_prints_figures(stack_dir, tmp_path, capsys):
    out = tmp_path / "o"
    main(["reconstruct", str(stack_dir), "-o", str(out), "--quiet"])
    capsys.readouterr()
    assert main(["evaluate", str(out / "normals.npy"), str(stack_dir), "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["mean"] < 0.1 and stats["pixels"] > 500 and stats["missing"] == 0
    holed = np.load(out / "normals.npy")
    holed[holed.shape[0] // 2, :] = np.nan  # a row of pixels without a normal
    np.save(tmp_path / "holed.npy", holed)
    assert main(["evaluate", str(tmp_path / "holed.npy"), str(stack_dir)]) == 0
    table = capsys.readouterr().out
    said = stats["pixels"] - evaluate_missing_free(holed, stack_dir)
    assert f"missing     {said} (no normal: scored 90 deg)" in table and said > 10, table


def test_reconstruct_says_how_many_pixels_its_error_scores_at_90_degrees(stack_dir, tmp_path, capsys):
    import shutil

    import cv2

    folder = shutil.copytree(stack_dir, tmp_path / "blacked")
    for path in sorted(folder.glob("0*.png")):  # a 3x4 patch dark under every light: no normal there
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        image[18:21, 16:20] = 0
        cv2.imwrite(str(path), image)
    assert main(["reconstruct", str(folder), "-o", str(tmp_path / "o")]) == 0
    last = capsys.readouterr().err.splitlines()[-1]
    assert last.startswith("photostereo: angular error: mean ") and last.endswith(
        "(12 pixels without a normal, scored 90 deg)"), last


def test_bad_input_is_one_line_exit_2_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "photostereo.cli.main", "reconstruct",
                           str(tmp_path / "missing"), "-o", str(tmp_path / "o"), "--quiet"],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert "missing: no such file or folder" in proc.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.realdata
def test_ball_16bit_baseline_through_the_cli(data, tmp_path):
    out = tmp_path / "out"
    assert main(["reconstruct", str(data / "DiLiGenT/pmsData/ballPNG"), "-o", str(out),
                 "--model", "lambertian", "--quiet"]) == 0
    from photostereo.evaluate import evaluate_normals
    from photostereo.io import read_mask, read_normals_mat

    gt = read_normals_mat(data / "DiLiGenT/pmsData/ballPNG/Normal_gt.mat")
    mask = read_mask(data / "DiLiGenT/pmsData/ballPNG/mask.png")
    assert evaluate_normals(np.load(out / "normals.npy"), gt, mask)["mean"] == pytest.approx(4.10, abs=0.01)
    report = json.loads((out / "report.json").read_text())
    assert report["errors_deg"]["mean"] == pytest.approx(4.10, abs=0.01)


@pytest.mark.realdata
def test_uw_gray_listing_reconstructs(data, tmp_path):
    out = tmp_path / "gray"
    assert main(["reconstruct", str(data / "UW_psmImages/psmImages/gray.txt"), "-o", str(out), "--quiet"]) == 0
    n = np.load(out / "normals.npy")
    assert n.shape == (340, 512, 3) and np.isfinite(n[..., 2]).sum() > 30000


def test_help_and_each_command_import_only_what_they_run():
    # Which modules a command's start imports: --help none of the solvers (nor numpy),
    # integrate not the estimators.
    script = """
import sys
from photostereo.cli.main import build_parser, SUBCOMMANDS
argv = sys.argv[1:]
parser = build_parser(argv)
listed = parser._subparsers._group_actions[0].choices
assert sorted(listed) == sorted(SUBCOMMANDS), listed
print(" ".join(m for m in ("numpy", "numba", "photostereo.integrate", "photostereo.estimate", "scipy")
               if m in sys.modules))
"""
    def imported(*argv):
        done = subprocess.run([sys.executable, "-c", script, *argv], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr[-2000:]
        return set(done.stdout.split())

    assert imported("--help") == set()
    assert imported() == set()
    assert "photostereo.estimate" not in imported("integrate", "n.npy", "-o", "x")
    assert "photostereo.estimate" in imported("reconstruct", "s", "-o", "o")  # its --model choices


def test_help_lists_every_command_with_its_help(capsys):
    from photostereo.cli.main import SUBCOMMANDS

    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    for name, text in SUBCOMMANDS.items():
        assert name in out and text[:30] in out


def test_report_names_every_file_written_the_frame_and_how_it_was_run(stack_dir, tmp_path, monkeypatch, capsys):
    from photostereo.conventions import FRAME

    monkeypatch.chdir(stack_dir.parent)
    out = tmp_path / "out"
    argv = ["reconstruct", stack_dir.name, "-o", str(out), "--model", "oren-nayar", "--quiet"]
    assert main(argv) == 0
    names = sorted(p.name for p in out.iterdir())
    report = json.loads((out / "report.json").read_text())
    assert sorted(report["outputs"]) == names
    assert {"residual.npy", "roughness.npy", "roughness.png", "uncertainty.npy", "error.png", "height.png"} <= set(names)
    assert all(report["outputs"].values())  # each described
    assert report["frame"] == FRAME and FRAME.count("y up") == 1
    assert report["invocation"]["command_line"] == ["photostereo", *argv]
    assert report["invocation"]["inputs"]["stack"] == str(stack_dir.resolve())
    for name in ("height.png", "roughness.png", "error.png"):  # figures with a colour bar, wider than the map
        assert read_image(out / name).shape[1] > 36 * 2


def test_a_constant_map_gets_a_readable_scale():
    from photostereo.figures import shared_range

    low, high = shared_range([np.zeros((4, 4))], floor=0.0)
    assert low == 0.0 and high >= 0.1


def test_progress_draws_a_bar_on_a_terminal_and_lines_in_a_log():
    import io

    from photostereo.cli.progress import Progress

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    log, terminal = io.StringIO(), Terminal()
    for stream in (log, terminal):
        report = Progress(stream=stream).fraction("bands")
        for done in range(1, 21):
            report(done, 20)
    assert log.getvalue().count("bands") == 11 and "100%" in log.getvalue()  # 0%, 10%, ..., 100%
    assert "photostereo:   bands:" in terminal.getvalue() and "/20 [" in terminal.getvalue()  # a tqdm bar


def test_pixels_stopped_at_the_iteration_limit_are_warned_about():
    from types import SimpleNamespace

    from photostereo.cli.progress import warn_unconverged
    from photostereo.errors import PhotostereoWarning

    valid = np.ones((4, 5), bool)
    converged = valid.copy()
    converged[0, :3] = False
    with pytest.warns(PhotostereoWarning, match=r"3 of 20 pixels \(15.0%\) stopped at the iteration limit"):
        warn_unconverged(SimpleNamespace(valid=valid, converged=converged))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_unconverged(SimpleNamespace(valid=valid, converged=valid))
        warn_unconverged(SimpleNamespace(valid=valid, converged=None))


def test_an_integration_short_of_its_tolerance_is_warned_about():
    import warnings

    from photostereo.cli.progress import warn_integration_unconverged
    from photostereo.errors import PhotostereoWarning
    from photostereo.integrate import IntegrationResult

    stopped = IntegrationResult(method="lsq", iterations=5, residual=0.2, seconds=0.1, tolerance=1e-8,
                                converged=False)
    with pytest.warns(PhotostereoWarning, match=r"integration \(lsq\) stopped after 5 iterations short of its "
                                                 r"tolerance 1e-08: the height map and mesh may be off "
                                                 r"\(report.json: integration.converged, integration.residual\)$"):
        warn_integration_unconverged(stopped, "lsq")
    with pytest.warns(PhotostereoWarning, match=r"may be off \(report.json: converged, residual\)$"):
        warn_integration_unconverged(stopped, "lsq", command="integrate")  # its report: at the top
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_integration_unconverged(IntegrationResult(method="dct", iterations=0, residual=0.2, seconds=0.1,
                                                       tolerance=None, converged=True), "dct")
        warn_integration_unconverged(None, "lsq")


class _Terminal:
    """A stderr that says it is a terminal, so that the progress bars are drawn (tqdm)."""

    def __init__(self):
        import io

        self.buffer = io.StringIO()

    def isatty(self):
        return True

    def write(self, text):
        return self.buffer.write(text)

    def flush(self):
        pass


def test_integration_and_write_stages_draw_bars_unless_quiet(stack_dir, tmp_path, monkeypatch):
    import inspect

    from photostereo.integrate import integrate_bilateral

    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    assert main(["reconstruct", str(stack_dir), "-o", str(tmp_path / "a"), "--model", "lambertian-robust",
                 "--integrator", "bilateral"]) == 0
    drawn = terminal.buffer.getvalue()
    steps = inspect.signature(integrate_bilateral).parameters["max_iter"].default + 2  # first and last solve
    assert "photostereo:   integration (bilateral):" in drawn and f"/{steps} [" in drawn
    files = len(list((tmp_path / "a").iterdir()))
    assert "photostereo:   files written:" in drawn and f"/{files} [" in drawn
    quiet = _Terminal()
    monkeypatch.setattr(sys, "stderr", quiet)
    assert main(["reconstruct", str(stack_dir), "-o", str(tmp_path / "b"), "--model", "lambertian-robust",
                 "--integrator", "bilateral", "--quiet"]) == 0
    assert quiet.buffer.getvalue() == ""


def test_auto_draws_the_model_decision_bar_unless_quiet(stack_dir, tmp_path, monkeypatch):
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    assert main(["reconstruct", str(stack_dir), "-o", str(tmp_path / "a"), "--model", "auto"]) == 0
    drawn = terminal.buffer.getvalue()
    assert "photostereo:   model decision:" in drawn
    quiet = _Terminal()
    monkeypatch.setattr(sys, "stderr", quiet)
    assert main(["reconstruct", str(stack_dir), "-o", str(tmp_path / "b"), "--model", "auto", "--quiet"]) == 0
    assert quiet.buffer.getvalue() == ""


def test_integrate_command_draws_the_integrator_bar(tmp_path, monkeypatch):
    normals = sy.sphere((30, 34)).normals
    np.save(tmp_path / "n.npy", normals)
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    assert main(["integrate", str(tmp_path / "n.npy"), "-o", str(tmp_path / "o")]) == 0
    assert "photostereo:   integration (lsq):" in terminal.buffer.getvalue()
    quiet = _Terminal()
    monkeypatch.setattr(sys, "stderr", quiet)
    assert main(["integrate", str(tmp_path / "n.npy"), "-o", str(tmp_path / "q"), "--quiet"]) == 0
    assert quiet.buffer.getvalue() == ""


@pytest.mark.parametrize("banded", [False, True])
def test_reconstruct_warns_when_the_normals_fit_the_ground_truth_far_better_mirrored(tmp_path, capfd, banded):
    """Ground truth saved with y down beside y-up lights: ``reconstruct`` printed a mean error of
    about 54 deg on a sphere it fits exactly, with nothing said (``evaluate`` and ``compare``
    warn); now it warns that n_y negated scores 0 deg, and the figures stay as measured."""
    import json

    import scipy.io

    from photostereo import synthetic

    scene = synthetic.render(synthetic.sphere((24, 24)), synthetic.ring_lights(6, polar_deg=45.0), albedo=0.6)
    stack_dir = synthetic.write_scene(scene, tmp_path / "stack")
    truth = scipy.io.loadmat(stack_dir / "Normal_gt.mat")["Normal_gt"]
    scipy.io.savemat(stack_dir / "Normal_gt.mat", {"Normal_gt": truth * [1.0, -1.0, 1.0]})
    out = tmp_path / "out"
    assert main(["reconstruct", str(stack_dir), "-o", str(out), "--model", "lambertian-robust", "--quiet",
                 *(["--tile-rows", "8"] if banded else [])]) == 0
    said = [line for line in capfd.readouterr().err.splitlines() if "negated" in line]
    assert len(said) == 1 and "Normal_gt.mat" in said[0] and "with n_y negated (mean 0.00 deg" in said[0], said
    assert json.loads((out / "report.json").read_text())["errors_deg"]["mean"] > 50


STRICT_NUMBER_OPTIONS = [
    ("reconstruct", "--white-level", 1), ("reconstruct", "--mean-depth", 1), ("reconstruct", "--max-iter", 1),
    ("reconstruct", "--tile-rows", 1), ("compare", "--white-level", 1), ("integrate", "--mean-depth", 1),
    ("integrate", "--k", 1), ("view", "--light", 3), ("view", "--azimuth", 1), ("view", "--elevation", 1),
    ("view", "--size", 2), ("calibrate", "--min-contrast", 1), ("calibrate", "--max-saturated", 1),
]
"""Each numeric option of the parsers, and how many numbers it takes."""

REQUIRED = {"reconstruct": ["s", "-o", "o"], "compare": ["s", "-o", "o"], "integrate": ["n.npy", "-o", "o"],
            "view": ["o"], "calibrate": ["--chrome", "c", "-o", "o"]}


def _parsed(command, *words):
    from photostereo.cli.main import build_parser

    argv = [command, *REQUIRED[command], *words]
    return build_parser(argv).parse_args(argv)


@pytest.mark.parametrize("command,option,count", STRICT_NUMBER_OPTIONS)
@pytest.mark.parametrize("token", ["1_5", "\uff11\uff15", " 15", "15 "])
def test_numeric_options_refuse_what_float_and_int_misread(command, option, count, token):
    """``float`` and ``int`` read ``1_5`` as 15, full-width digits as ASCII ones and ignore
    surrounding spaces: ``--max-iter 1_5`` ran 15 iterations and ``--k 2_0`` a sharpness of 20,
    with nothing said. Now one line naming the option and the token, as the files' numbers."""
    from photostereo.errors import PhotostereoError

    tokens = ["1"] * (count - 1) + [token]
    with pytest.raises(PhotostereoError, match=rf"^{option}: {token!r} is not an? (number|integer) "):
        _parsed(command, option, *tokens)


@pytest.mark.parametrize("command,option,count", STRICT_NUMBER_OPTIONS)
def test_numeric_options_keep_their_plain_spellings(command, option, count):
    kind = int if option in ("--max-iter", "--tile-rows", "--size") else float
    spellings = ["15", "+15", "-1", "007"] if kind is int else ["15", "0.5", ".5", "5.", "1e-3", "2E+2", "-1", "inf"]
    for token in spellings:
        value = getattr(_parsed(command, option, *[token] * count), option.lstrip("-").replace("-", "_"))
        assert value == ([kind(token)] * count if count > 1 else kind(token))
        assert all(type(v) is kind for v in (value if count > 1 else [value]))


def test_numeric_options_read_by_hand_are_strict_too():
    """``--trim 0.1,0.0_5`` trimmed a bright fraction of 0.05, ``--budgets 1_0`` ran 10
    iterations, ``--memory 1_6G`` budgeted 16 GiB: each token of --trim, --budgets,
    --held-out, --focal-length and --memory is a plain number now, as the options'."""
    from photostereo.cli.calibrate import _focal_length
    from photostereo.cli.compare import _held_out_choice, _int_list
    from photostereo.cli.reconstruct import parse_trim
    from photostereo.errors import PhotostereoError
    from photostereo.tiles import parse_memory

    cases = [(parse_trim, "0.1,0.0_5", "--trim"), (parse_trim, "0.1, 0.5", "--trim"),
             (lambda t: _int_list(t, "--budgets"), "1_0,20", "--budgets"), (_held_out_choice, "1_0", "--held-out"),
             (_held_out_choice, "\uff13", "--held-out"), (_focal_length, "5_00", "--focal-length"),
             (parse_memory, "1_6G", "--memory"), (parse_memory, " 8G", "--memory")]
    for parse, text, option in cases:
        with pytest.raises(PhotostereoError, match=rf"^{option}: .*{text!r}"):
            parse(text)
    assert parse_trim("0.1,0.5") == (0.1, 0.5) and _int_list("1,2,5,", "--budgets") == [1, 2, 5]
    assert _held_out_choice("3") == 3 and _focal_length("1.2e3") == 1200.0
    assert parse_memory("6.9 GiB") == int(6.9 * 2**30) and parse_memory("512MiB") == 512 * 2**20


def test_a_bad_number_is_one_line_and_exit_2(capsys):
    assert main(["integrate", "n.npy", "-o", "o", "--method", "bilateral", "--k", "2_0"]) == 2
    err = capsys.readouterr().err
    assert err == "photostereo: error: --k: '2_0' is not a number (ASCII digits, e.g. 15, 0.5 or 1e-3)\n"
