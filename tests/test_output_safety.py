"""Output safety through the command line: nothing lost, nothing half-written, nothing silent.

Most cases run :func:`photostereo.cli.main.main` in this process and act in the
middle of the run from a hook in the integration stage (a second run, a user making
OUTDIR, a signal, an allocation that fails); one case kills a real process with
``SIGKILL``. Each checks the exit status, that stderr is one line, what is left at
OUTDIR and beside it, and that every input is byte for byte as before.
"""

import os
import resource
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest

import photostereo.integrate
from photostereo import synthetic as sy
from photostereo.cli.main import main
from photostereo.errors import PhotostereoError

SHAPE = (24, 20)
LIGHTS = 8
FAST = ("--quiet", "--model", "lambertian")


@pytest.fixture(scope="module")
def good_stack(tmp_path_factory):
    folder = tmp_path_factory.mktemp("good")
    sy.write_scene(sy.render(sy.sphere(SHAPE), sy.ring_lights(LIGHTS, 35.0), albedo=0.6), folder)
    return folder


@pytest.fixture
def stack(good_stack, tmp_path):
    return shutil.copytree(good_stack, tmp_path / "stack")


def run(capfd, *argv):
    code = main([str(a) for a in argv])
    return code, capfd.readouterr().err


def one_error_line(err: str) -> str:
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("photostereo: error: ") and "Traceback" not in err, err
    return lines[0]


def beside(out):
    """The run's temporary folders and files beside OUTDIR."""
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}."))


def snapshot(folder):
    """Every file under ``folder`` with its bytes (links as their target)."""
    return {str(p.relative_to(folder)): (os.readlink(p) if p.is_symlink() else p.read_bytes())
            for p in sorted(folder.rglob("*")) if p.is_file() or p.is_symlink()}


@pytest.fixture
def during_integration(monkeypatch):
    """``during_integration(action)``: run ``action()`` when the run reaches integration."""
    original = photostereo.integrate.integrate

    def install(action):
        def hooked(*args, **kwargs):
            action()
            return original(*args, **kwargs)

        monkeypatch.setattr(photostereo.integrate, "integrate", hooked)

    return install


# ------------------------------------------------ OUTDIR appearing during the run


def make_folder_with_file(out):
    out.mkdir()
    (out / "important.txt").write_text("mine")


def make_file(out):
    out.write_text("mine")


@pytest.mark.parametrize("appear", [make_folder_with_file, make_file])
@pytest.mark.parametrize("force", [False, True])
def test_an_outdir_that_appears_during_the_run_survives(stack, tmp_path, capfd, during_integration, appear, force):
    out = tmp_path / "out"
    during_integration(lambda: appear(out))
    code, err = run(capfd, "reconstruct", stack, "-o", out, *FAST, *(["--force"] if force else []))
    assert code == 2
    assert "appeared there during the run" in one_error_line(err)
    assert (out / "important.txt" if out.is_dir() else out).read_text() == "mine"
    assert beside(out) == []


def test_force_replaces_only_the_folder_there_at_the_start(stack, tmp_path, capfd, during_integration):
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")

    def replace_outdir():
        shutil.rmtree(out)
        make_folder_with_file(out)

    during_integration(replace_outdir)
    code, err = run(capfd, "reconstruct", stack, "-o", out, *FAST, "--force")
    assert code == 2 and "was changed during the run" in one_error_line(err)
    assert sorted(p.name for p in out.iterdir()) == ["important.txt"]
    assert beside(out) == []


def test_of_two_runs_on_one_outdir_only_one_succeeds(stack, tmp_path, capfd, during_integration):
    out = tmp_path / "out"
    codes = []

    def second_run():  # starts and ends while the first is integrating
        if not codes:
            codes.append(None)
            codes[0] = main(["reconstruct", str(stack), "-o", str(out), *FAST])

    during_integration(second_run)
    codes.append(main(["reconstruct", str(stack), "-o", str(out), *FAST]))
    err = capfd.readouterr().err
    assert codes == [0, 2], err
    assert "appeared there during the run" in one_error_line(err)
    assert (out / "normals.npy").is_file() and beside(out) == []


def test_a_live_run_on_the_same_outdir_is_refused(stack, tmp_path, capfd):
    out = tmp_path / "out"
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / f".out.{other.pid}-abcd1234.part").mkdir()
        code, err = run(capfd, "reconstruct", stack, "-o", out, *FAST)
    finally:
        other.kill()
        other.wait()
    assert code == 2 and f"another photostereo run (PID {other.pid}) is writing it" in one_error_line(err)
    assert not out.exists() and beside(out) == [f".out.{other.pid}-abcd1234.part"]


# ------------------------------------------------------ --force and the inputs


def calibration_folder(stack, tmp_path):
    folder = tmp_path / "calib"
    folder.mkdir()
    shutil.copy(stack / "light_directions.txt", folder)
    return ["--lights", folder], folder


def mask_folder(stack, tmp_path):
    folder = tmp_path / "masks"
    folder.mkdir()
    shutil.copy(stack / "mask.png", folder / "m.png")
    return ["--mask", folder / "m.png"], folder


def intensities_folder(stack, tmp_path):
    folder = tmp_path / "intens"
    folder.mkdir()
    shutil.copy(stack / "light_intensities.txt", folder / "i.txt")
    return ["--intensities", folder / "i.txt"], folder


def camera_folder(stack, tmp_path):
    folder = tmp_path / "camera"
    folder.mkdir()
    h, w = SHAPE
    np.savetxt(folder / "K.txt", [[500.0, 0, (w - 1) / 2], [0, 500.0, (h - 1) / 2], [0, 0, 1]])
    return ["--K", folder / "K.txt"], folder


@pytest.mark.parametrize("case, words", [
    ("stack", "is the input"),
    ("parent", "contains the input"),
    (calibration_folder, "is the input"),
    (mask_folder, "contains the input"),
    (intensities_folder, "contains the input"),
    (camera_folder, "contains the input"),
    ("cwd", "is the working directory"),
    ("home", "is the home folder"),
])
def test_force_never_deletes_what_the_run_reads(stack, tmp_path, capfd, monkeypatch, case, words):
    extra, out = [], None
    if case == "stack":
        out = stack
    elif case == "parent":
        out = tmp_path
    elif case in ("cwd", "home"):
        place = tmp_path / case
        place.mkdir()
        (place / "notes.txt").write_text("mine")
        monkeypatch.chdir(place) if case == "cwd" else monkeypatch.setenv("HOME", str(place))
        out = "." if case == "cwd" else place
    else:
        extra, out = case(stack, tmp_path)
    before = snapshot(tmp_path)
    code, err = run(capfd, "reconstruct", stack, "-o", out, *FAST, *extra, "--force")
    assert code == 2 and words in one_error_line(err)
    assert snapshot(tmp_path) == before


def test_force_onto_the_inputs_of_compare_integrate_and_calibrate(stack, tmp_path, capfd):
    normals = tmp_path / "n" / "normals.npy"
    normals.parent.mkdir()
    np.save(normals, sy.sphere(SHAPE).normals.astype(np.float32))
    before = snapshot(tmp_path)
    for argv in (["compare", stack, "-o", stack, "--quiet", "--models", "lambertian", "--budgets", ""],
                 ["integrate", normals, "-o", normals.parent, "--quiet"],
                 ["calibrate", "--chrome", stack, "-o", tmp_path, "--quiet"]):
        code, err = run(capfd, *argv, "--force")
        assert code == 2 and "which this run reads; choose another OUTDIR" in one_error_line(err), argv
    assert snapshot(tmp_path) == before


def test_the_root_folder_is_never_an_outdir():
    from photostereo.outdir import check_output_folder

    with pytest.raises(PhotostereoError, match="is the root folder"):
        check_output_folder("/", force=True)


# ---------------------------------------------------------- a symbolic OUTDIR


@pytest.mark.parametrize("existing", [False, True])
def test_a_symlinked_outdir_is_followed_and_stays_a_link(stack, tmp_path, capfd, existing):
    real = tmp_path / "elsewhere"
    if existing:
        real.mkdir()
        (real / "old.txt").write_text("old")
    out = tmp_path / "out"
    out.symlink_to(real)
    code, err = run(capfd, "reconstruct", stack, "-o", out, *FAST, *(["--force"] if existing else []))
    assert code == 0, err
    assert out.is_symlink() and os.readlink(out) == str(real)
    assert (real / "normals.npy").is_file() and not (real / "old.txt").exists()
    assert beside(real) == [] and beside(out) == []


# ------------------------------------------ --force replacement interrupted


@pytest.fixture
def interruptible():
    """Ctrl-C handled as Python's default, whatever this process inherited: a job started in the
    background of a non-interactive shell inherits SIGINT ignored, which the CLI rightly keeps
    ignored (and this test then saw exit 0 instead of 130)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_a_signal_between_the_two_renames_of_force_waits_for_the_second(stack, tmp_path, capfd, monkeypatch,
                                                                          interruptible):
    import photostereo.outdir

    out = tmp_path / "out"
    assert run(capfd, "reconstruct", stack, "-o", out, *FAST)[0] == 0
    (out / "old.txt").write_text("old")
    monkeypatch.setattr(photostereo.outdir, "_exchange", lambda first, second: False)  # no renameat2
    for name in ("rename", "replace"):
        original = getattr(os, name)

        def move_then_interrupt(src, dst, *args, original=original, **kwargs):
            original(src, dst, *args, **kwargs)
            if os.path.abspath(src) == str(out):  # OUTDIR moved aside: the first of the two
                signal.raise_signal(signal.SIGINT)

        monkeypatch.setattr(os, name, move_then_interrupt)
    code, err = run(capfd, "reconstruct", stack, "-o", out, *FAST, "--force")
    assert code == 130 and err.splitlines() == [f"photostereo: interrupted; {out} had been written in full"]
    assert (out / "normals.npy").is_file() and not (out / "old.txt").exists()
    assert beside(out) == []


def dead_pid() -> int:
    child = subprocess.Popen(["true"])
    child.wait()
    return child.pid


def test_contents_moved_aside_by_a_killed_force_are_put_back(stack, tmp_path, capfd):
    out = tmp_path / "out"
    pid = dead_pid()
    old = tmp_path / f".out.{pid}-abcd1234.old"
    old.mkdir()
    (old / "old.txt").write_text("old")
    (tmp_path / f".out.{pid}-abcd1234.part").mkdir()
    (tmp_path / f".out.{pid}-abcd1234.part" / "normals.npy").write_text("new")
    code, err = run(capfd, "reconstruct", stack, "-o", out, *FAST)
    lines = err.splitlines()
    assert code == 2 and len(lines) == 3, err
    assert lines[0].startswith("photostereo: warning: ")
    assert f"put back the previous contents from {old.name}" in lines[0]
    assert f"removed .out.{pid}-abcd1234.part" in lines[1]
    assert "output folder is not empty" in lines[2]
    assert snapshot(out) == {"old.txt": b"old"} and beside(out) == []


# ------------------------------------------------------------------ signals


@pytest.fixture
def survivable_signals():
    """Python handlers that do nothing, so that a run not handling the signals lets this test go on."""
    previous = {s: signal.signal(s, lambda signum, frame: None) for s in (signal.SIGTERM, signal.SIGHUP)}
    yield
    for number, handler in previous.items():
        signal.signal(number, handler)


@pytest.mark.parametrize("banded", [[], ["--tile-rows", "5"], ["--tile-rows", "5", "--cache-dir", "CACHE"]])
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_and_sighup_clean_up_as_ctrl_c_does(stack, tmp_path, capfd, during_integration, survivable_signals,
                                                    signum, banded):
    runs, cache = tmp_path / "runs", tmp_path / "cache"
    runs.mkdir()
    cache.mkdir()
    out = runs / "out"
    during_integration(lambda: os.kill(os.getpid(), signum))
    extra = [str(cache) if a == "CACHE" else a for a in banded]
    code, err = run(capfd, "reconstruct", stack, "-o", out, *FAST, *extra)
    name = signal.Signals(signum).name
    assert code == 128 + signum
    assert err.splitlines() == [f"photostereo: interrupted by {name}; no partial output was left"]
    assert list(runs.iterdir()) == [] and list(cache.iterdir()) == []


def test_ctrl_c_while_the_parser_is_built_is_one_line(capfd, monkeypatch):
    import photostereo.cli.main

    def interrupted(argv=None):
        raise KeyboardInterrupt

    monkeypatch.setattr(photostereo.cli.main, "build_parser", interrupted)
    try:
        code, err = run(capfd, "reconstruct", "x", "-o", "y")
    except KeyboardInterrupt:
        pytest.fail("Ctrl-C while the parser was built escaped main()")
    assert code == 130 and err.splitlines() == ["photostereo: interrupted; no partial output was left"]


@pytest.mark.parametrize("cache_dir", [False, True])
def test_the_leftovers_of_a_killed_run_are_removed_by_the_next(stack, tmp_path, capfd, cache_dir):
    out, cache = tmp_path / "out", tmp_path / "cache"
    cache.mkdir()
    banded = ["--tile-rows", "5", *(["--cache-dir", cache] if cache_dir else [])]
    killed = ("import os, signal, sys; import photostereo.integrate as i; from photostereo.cli.main import main; "
              "i.integrate = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL); "
              "main(sys.argv[1:])")
    child = subprocess.run([sys.executable, "-c", killed, "reconstruct", str(stack), "-o", str(out), *FAST,
                            *map(str, banded)], capture_output=True, text=True, timeout=120)
    assert child.returncode == -signal.SIGKILL, child.stderr
    left = beside(out)
    assert len(left) == 1 and left[0].endswith(".part")
    caches = list((cache if cache_dir else tmp_path / left[0]).glob(".photostereo-cache-*"))
    assert len(caches) == 1 and (caches[0] / "raw.bin").is_file()  # the banded image cache, 1.2 GB in the issue
    code, err = run(capfd, "reconstruct", stack, "-o", out, *FAST, *banded)
    lines = err.splitlines()
    assert code == 0 and len(lines) == 1 + cache_dir, err
    assert lines[0].startswith(f"photostereo: warning: {out}: removed {left[0]}, left by a photostereo run")
    if cache_dir:
        assert lines[1].startswith(f"photostereo: warning: {cache}: removed the image cache {caches[0].name}")
    assert beside(out) == [] and list(cache.iterdir()) == [] and (out / "normals.npy").is_file()


# ------------------------------------------------------------ one-line messages


def test_a_newline_in_a_file_name_stays_on_one_line(good_stack, tmp_path, capfd):
    stack = shutil.copytree(good_stack, tmp_path / "st\nack")
    lights = np.loadtxt(stack / "light_directions.txt")
    np.savetxt(stack / "light_directions.txt", lights * 1.5)  # repaired with a warning naming the file
    (stack / "003.png").write_bytes(b"not a png")
    code, err = run(capfd, "reconstruct", stack, "-o", tmp_path / "out", *FAST)
    lines = err.splitlines()
    assert code == 2 and len(lines) == 2, err
    assert lines[0].startswith("photostereo: warning: ") and "st\\nack/light_directions.txt" in lines[0]
    assert lines[1].startswith("photostereo: error: ") and "st\\nack/003.png" in lines[1]


def test_a_full_disk_names_the_file(stack, tmp_path, capfd):
    out = tmp_path / "out"
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails instead
    resource.setrlimit(resource.RLIMIT_FSIZE, (3000, limit[1]))  # normals.npy is 5.8 kB
    try:
        code, err = run(capfd, "reconstruct", stack, "-o", out, *FAST)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, limit)
        signal.signal(signal.SIGXFSZ, previous)
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"photostereo: error: {out / 'normals.npy'}: cannot write (")
    assert not out.exists() and beside(out) == []



@pytest.mark.parametrize("cache_dir", [False, True])
def test_a_full_disk_under_the_image_cache_names_the_cache(stack, tmp_path, capfd, cache_dir):
    """The banded image cache (7.5 kB here) cannot be written: the error said only "file system: File too
    large", naming neither the cache nor --cache-dir; now it names the cache file and where to put it."""
    out, cache = tmp_path / "out", tmp_path / "cache"
    cache.mkdir()
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails instead
    resource.setrlimit(resource.RLIMIT_FSIZE, (3000, limit[1]))
    try:
        code, err = run(capfd, "reconstruct", stack, "-o", out, *FAST, "--tile-rows", "5",
                        *(["--cache-dir", cache] if cache_dir else []))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, limit)
        signal.signal(signal.SIGXFSZ, previous)
    line = one_error_line(err)
    assert code == 2 and "raw.bin: cannot write the image cache (" in line and "--cache-dir" in line, line
    assert (str(cache) in line) == cache_dir
    assert not out.exists() and beside(out) == [] and list(cache.iterdir()) == []


# ------------------------------------------------------------------- memory


def opencv_runs_out_of_memory():
    """An OpenCV allocation of 400 MB with the address space limited to 64 MB more than is in use."""
    import cv2

    in_use = next(int(line.split()[1]) * 1024 for line in open("/proc/self/status") if line.startswith("VmSize:"))
    limit = resource.getrlimit(resource.RLIMIT_AS)
    resource.setrlimit(resource.RLIMIT_AS, (in_use + 64 * 2**20, limit[1]))
    try:
        cv2.resize(np.zeros((4, 4), np.uint8), (20000, 20000))
    finally:
        resource.setrlimit(resource.RLIMIT_AS, limit)


@pytest.mark.parametrize("allocate, words", [
    (lambda: np.empty(2**62, np.uint8), "out of memory (Unable to allocate 4.00 EiB"),
    (opencv_runs_out_of_memory, "out of memory (OpenCV: Failed to allocate"),
])
def test_running_out_of_memory_names_the_memory_option(stack, tmp_path, capfd, during_integration, allocate, words):
    out = tmp_path / "out"
    during_integration(allocate)
    code, err = run(capfd, "reconstruct", stack, "-o", out, *FAST, "--memory", "2G")
    line = one_error_line(err)
    assert code == 2 and words in line and "lower --memory (now 2G)" in line
    assert not out.exists() and beside(out) == []


@pytest.mark.parametrize("inside", [False, True])
def test_an_image_cache_inside_outdir_is_refused_before_the_work(stack, tmp_path, capfd, inside):
    """A cache made and removed inside the OUTDIR that --force replaces changed that folder: the whole run's
    results were discarded at the end ('was changed during the run'). It is refused up front instead."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("old")
    cache = out / "cache" if inside else out
    cache.mkdir(exist_ok=True)
    before = snapshot(tmp_path)
    code, err = run(capfd, "reconstruct", stack, "-o", out, *FAST, "--tile-rows", "5", "--cache-dir", cache,
                    "--force")
    line = one_error_line(err)
    assert code == 2 and "--cache-dir" in line and "OUTDIR" in line, line
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("banded", [False, True])
def test_a_mask_too_thin_to_mesh_keeps_the_other_results(stack, tmp_path, capfd, banded):
    """A mask whose valid pixels hold no 2x2 block cannot be meshed. The mesher's error came after the
    estimation and integration and threw their results away (exit 2, nothing written); now the mesh alone
    is left out, said in a warning and in report.json."""
    import json

    import cv2

    mask = np.zeros(SHAPE, np.uint8)
    mask[SHAPE[0] // 2, 3:-3] = 255  # one row of pixels
    cv2.imwrite(str(stack / "mask.png"), mask)
    out = tmp_path / "out"
    code, err = run(capfd, "reconstruct", stack, "-o", out, *FAST, *(["--tile-rows", "5"] if banded else []))
    warnings = [line for line in err.splitlines() if line.startswith("photostereo: warning: no mesh: ")]
    assert code == 0 and len(warnings) == 1 and "2x2 block" in warnings[0], err
    names = sorted(p.name for p in out.iterdir())
    assert not [name for name in names if name.startswith("mesh.")]
    assert {"normals.npy", "albedo.npy", "height.npy", "valid.npy", "report.json"} <= set(names)
    normals = np.load(out / "normals.npy")
    assert np.isfinite(normals[SHAPE[0] // 2, 3:-3]).all() and np.isfinite(np.load(out / "height.npy")).sum() > 0
    report = json.loads((out / "report.json").read_text())
    assert "2x2 block" in report["mesh_skipped"] and not [n for n in report["outputs"] if n.startswith("mesh.")]


def test_integrate_keeps_the_height_of_a_mask_too_thin_to_mesh(tmp_path, capfd):
    """``photostereo integrate`` on the same kind of mask: the height is written, the mesh left out and said."""
    import json

    import cv2

    normals = np.zeros(SHAPE + (3,), np.float32)
    normals[..., 2] = 1.0
    np.save(tmp_path / "normals.npy", normals)
    mask = np.zeros(SHAPE, np.uint8)
    mask[3:-3, SHAPE[1] // 2] = 255  # one column of pixels
    cv2.imwrite(str(tmp_path / "mask.png"), mask)
    out = tmp_path / "out"
    code, err = run(capfd, "integrate", tmp_path / "normals.npy", "--mask", tmp_path / "mask.png", "-o", out,
                    "--quiet")
    assert code == 0 and "photostereo: warning: no mesh: " in err, err
    names = sorted(p.name for p in out.iterdir())
    assert "height.npy" in names and not [name for name in names if name.startswith("mesh.")]
    assert np.isfinite(np.load(out / "height.npy")).sum() == SHAPE[0] - 6
    report = json.loads((out / "report.json").read_text())
    assert "2x2 block" in report["mesh_skipped"]
    assert sorted(report["files"]) == names  # report.json among them, as reconstruct's outputs list it
