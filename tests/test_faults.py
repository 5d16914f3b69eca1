"""Fault injection: every fault once found is a test that injects it (as SQLite's fault-injection suites do).

Two processes on one run folder, damaged checkpoint steps (random bytes, truncation; with and without their
checksums), folders nobody can write in, garbage calibration files, resume with other lengths, bad --set values.
Each asserts the exit status, the one-line message, and that nothing a user saved was changed.
"""

import hashlib
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

import cv2
import numpy as np
import pytest

from darswin_jax.rundir import LOCK_FILE, RunConfig, run_lock
from darswin_jax.train.cli import evaluate_main, predict_main, pretrain_main, train_main

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = [
    "--xi-band", "medium", "--set", "depths=2,2", "--set", "num_heads=1,1", "--batch-size", "4",
    "--panoramas", "8", "--render-size", "64", "--val-images", "0", "--no-progress", "--init-from", "none",
]  # fmt: skip
# Holds the run lock of argv[1] as a training would, until killed.
HOLD = """
import os, sys, time
from darswin_jax.rundir import run_lock
with run_lock(sys.argv[1]):
    print(os.getpid(), flush=True)
    time.sleep(120)
"""


def snapshot(folder: pathlib.Path, skip: tuple[str, ...] = ()) -> dict[str, str]:
    """{relative path: sha256} of every file under `folder` (the lock file, which only says who trains, aside)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder).as_posix()
        if p.is_file() and p.name != LOCK_FILE and not rel.startswith(skip):
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def one_line(err: str) -> str:
    """The one line a command wrote to stderr (absl's orbax notices aside)."""
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("WARNING:absl:")]
    assert len(lines) == 1, err
    return lines[0]


@pytest.fixture
def holder():
    """holder(folder) → the PID of another process holding `folder`'s run lock (killed with -9 at the end)."""
    procs = []

    def start(folder: pathlib.Path) -> int:
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE, text=True, env=env)
        procs.append(proc)
        return int(proc.stdout.readline())

    yield start
    for proc in procs:
        proc.kill()
        proc.wait()
        proc.stdout.close()


@pytest.fixture
def read_only(tmp_path):
    """An existing folder nobody can write in, root included. This sandbox runs as root, whom permission bits do not
    stop (chmod 555 changes nothing for it): `chattr +i` makes the folder immutable, which the kernel refuses to root
    too. Where chattr is missing or the filesystem has no such flag, chmod 555 (which stops any other user); skipped
    when neither stops a write."""
    folder = tmp_path / "read-only"
    folder.mkdir()
    immutable = (
        shutil.which("chattr") and subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0
    )
    if not immutable:
        folder.chmod(0o555)
    try:
        try:
            tempfile.TemporaryFile(dir=folder).close()
        except OSError:
            yield folder
        else:
            pytest.skip("no way to make a folder read-only for this user here")
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(folder)], check=True)
        folder.chmod(0o755)


@pytest.fixture
def under_a_file(tmp_path):
    """A path below a regular file: no one, root included, can create it (mkdir says ENOTDIR)."""
    (tmp_path / "file").write_text("a regular file")
    return tmp_path / "file" / "sub"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One tiny run of 2 steps, checkpoints at steps 1 and 2 (each with its SHA256SUMS); the tests copy it."""
    root = tmp_path_factory.mktemp("faults")
    run = root / "run"
    assert (
        train_main([*TINY, "--steps", "2", "--checkpoint-every", "1", "--log-every", "1", "--workdir", str(run)]) == 0
    )
    photo = root / "photo.png"
    cv2.imwrite(str(photo), (np.random.default_rng(0).random((48, 64, 3)) * 255).astype(np.uint8))
    return {"run": run, "photo": photo}


def copy_run(trained, tmp_path, name="run") -> pathlib.Path:
    dst = tmp_path / name
    shutil.copytree(trained["run"], dst)
    return dst


def damage(step_dir: pathlib.Path, how: str) -> None:
    """Overwrite every array data file of the model item with random bytes, cut each to half its size, or remove it."""
    files = [p for p in (step_dir / "model").rglob("*") if p.is_file() and p.parent.name == "d"]
    assert files
    rng = np.random.default_rng(1)
    for f in files:
        size = f.stat().st_size
        if how == "random":
            f.write_bytes(rng.integers(0, 256, size, dtype=np.uint8).tobytes())
        elif how == "remove":
            f.unlink()
        else:
            with open(f, "r+b") as h:
                h.truncate(size // 2)


def fake_run(tmp_path) -> pathlib.Path:
    """A run folder with only its run.json (the tiny model of TINY): enough for every check that must come before
    a model or checkpoint is read."""
    run = tmp_path / "fake"
    run.mkdir()
    config = RunConfig(xi_range=(0.5, 0.7), config="default", overrides={"depths": [2, 2], "num_heads": [1, 1]})
    (run / "run.json").write_text(json.dumps(config.to_json()))
    return run


# ---------------------------------------------------------------------------------------------------------------------
# One process per run folder.


def test_a_training_into_a_held_run_folder_exits_2_naming_it_and_the_holder(tmp_path, holder, run_cli):
    workdir = tmp_path / "run"
    pid = holder(workdir)
    before = snapshot(workdir)
    code, err = run_cli(train_main, [*TINY, "--steps", "2", "--workdir", str(workdir)])
    line = one_line(err)
    assert code == 2 and str(workdir) in line and f"process {pid}" in line and f"kill {pid}" in line, err
    code, err = run_cli(pretrain_main, ["--xi-band", "medium", "--workdir", str(workdir), "--no-progress"])
    assert code == 2 and f"process {pid}" in one_line(err)
    assert snapshot(workdir) == before


def test_the_lock_dies_with_its_holder_and_is_reentrant_in_one_process(tmp_path, holder):
    workdir = tmp_path / "run"
    pid = holder(workdir)
    os.kill(pid, 9)  # no clean exit: the kernel drops its flock, so no stale lock remains
    for _ in range(100):
        try:
            with run_lock(workdir):
                break
        except RuntimeError:
            time.sleep(0.05)
    else:
        pytest.fail("the lock of a killed process was not freed")
    # train.py takes the lock before the pre-training and train() takes it again; the cached pre-training's own lock
    # (a file beside its folder) is another file: neither waits for the other.
    from darswin_jax._lock import file_lock

    with file_lock(workdir.with_name(workdir.name + ".lock"), blocking=False) as held, run_lock(workdir):
        assert held
        with run_lock(workdir):
            pass


def test_a_command_refused_inside_the_lock_leaves_no_run_folder(tmp_path, monkeypatch, run_cli):
    """train.py refuses --pretrain-steps for a --config paper run after it has locked its default run folder: the
    folders the lock made (runs/ and the run's) go again, while a folder that existed and one written in stay."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("DARSWIN_CACHE", str(tmp_path / "cache"))
    argv = ["--xi-band", "medium", "--model", "cnn-unet", "--config", "paper", "--init-from", "auto",
            "--pretrain-steps", "10"]  # fmt: skip
    code, err = run_cli(train_main, argv)
    assert code == 2 and "no --init-from auto pre-training here" in err
    assert not (tmp_path / "runs").exists()
    (tmp_path / "old").mkdir()
    with pytest.raises(KeyError), run_lock(tmp_path / "old"):
        raise KeyError
    assert (tmp_path / "old" / LOCK_FILE).is_file()
    with run_lock(tmp_path / "runs" / "new"):
        (tmp_path / "runs" / "new" / "run.json").write_text("{}")
    assert sorted(p.name for p in (tmp_path / "runs" / "new").iterdir()) == [LOCK_FILE, "run.json"]


@pytest.mark.slow
def test_resume_into_a_held_run_exits_2(trained, tmp_path, holder, run_cli):
    run = copy_run(trained, tmp_path)
    pid = holder(run)
    before = snapshot(run)
    code, err = run_cli(train_main, ["--resume", "--workdir", str(run), "--extend-to", "3"])
    assert code == 2 and f"process {pid}" in one_line(err) and str(run) in err
    assert snapshot(run) == before


# ---------------------------------------------------------------------------------------------------------------------
# Damaged checkpoints.


@pytest.mark.slow
@pytest.mark.parametrize("how", ["random", "truncate", "remove"])
@pytest.mark.parametrize("checksums", [True, False], ids=["checksums", "orbax-only"])
def test_a_damaged_latest_step_is_found_and_the_run_falls_back_to_the_intact_one(
    trained, tmp_path, how, checksums, capfd
):
    """Checked against SHA256SUMS before orbax reads a byte; without it (a step saved before it existed), orbax's
    own read errors (measured: "ZSTD_decompressStream() failed" for random bytes, "Requested byte range ... is not
    valid" for a truncated file, "NOT_FOUND" for removed ones) are recognised, and its "Event loop is closed" noise
    does not reach the user."""
    from darswin_jax.checkpoint import CheckpointDamaged
    from darswin_jax.models.io import load_run

    run = copy_run(trained, tmp_path)
    damage(run / "checkpoints" / "2", how)
    if not checksums:
        for manifest in run.rglob("SHA256SUMS"):
            manifest.unlink()
    before = snapshot(run)
    capfd.readouterr()
    _, _, _, step = load_run(run, fallback=True)
    assert step == 1
    with pytest.raises(CheckpointDamaged, match="checkpoint step 2 in .* is damaged") as damaged:
        load_run(run, step=2)
    assert damaged.value.step == 2
    time.sleep(0.5)  # tensorstore's late errors come from its own threads
    err = capfd.readouterr().err
    line = one_line(err)
    assert line.startswith("warning: checkpoint step 2 in ") and "using step 1, the newest intact one" in line
    if checksums:
        expected = "is missing" if how == "remove" else "differs from its checksum in SHA256SUMS"
    else:
        expected = {"random": "does not decode", "truncate": "truncated", "remove": "is missing"}[how]
    assert expected in line and "Event loop is closed" not in err
    assert snapshot(run) == before


@pytest.mark.slow
def test_predict_and_evaluate_fall_back_and_name_a_damaged_step(trained, tmp_path, holder, run_cli):
    """They also take no lock: they read the run while a training holds it."""
    run = copy_run(trained, tmp_path)
    damage(run / "checkpoints" / "2", "random")
    holder(run)
    before = snapshot(run, skip=("eval/",))
    out = tmp_path / "depth"
    code, err = run_cli(predict_main, [str(trained["photo"]), "--xi", "0.5", "--workdir", str(run), "--out", str(out)])
    assert code == 0 and "checkpoint step 2 in" in one_line(err) and "using step 1" in err
    assert out.with_suffix(".npy").is_file()
    code, err = run_cli(predict_main, [str(trained["photo"]), "--xi", "0.5", "--workdir", str(run), "--step", "2"])
    line = one_line(err)
    assert code == 2 and "checkpoint step 2 in" in line and "choose another step (the run has 1)" in line
    ev = [
        "--workdir",
        str(run),
        "--xi",
        "0.5",
        "--num-images",
        "1",
        "--no-floor",
        "--render-size",
        "64",
        "--no-progress",
    ]
    code, err = run_cli(evaluate_main, [*ev, "--step", "2"])
    assert code == 2 and "checkpoint step 2 in" in one_line(err)
    code, err = run_cli(evaluate_main, ev)
    assert code == 0 and "using step 1" in one_line(err)
    assert json.loads((run / "eval" / "metrics.json").read_text())["step"] == 1
    assert snapshot(run, skip=("eval/",)) == before


@pytest.mark.slow
def test_resume_refuses_a_damaged_step_and_says_how_to_continue(trained, tmp_path, run_cli):
    """The advice moves the damaged step out of checkpoints/ (kept, not deleted): a plain --resume then continues from
    the intact step, so resume keeps one meaning; a --from-step flag would have to decide what becomes of the newer
    steps and log rows."""
    from darswin_jax.checkpoint import latest_checkpoint_step

    run = copy_run(trained, tmp_path)
    damage(run / "checkpoints" / "2", "truncate")
    before = snapshot(run)
    code, err = run_cli(train_main, ["--resume", "--workdir", str(run), "--extend-to", "4"])
    line = one_line(err)
    advice = f"to continue from step 1: mv {run}/checkpoints/2 {run}/damaged-step-2 && python train.py --resume"
    assert code == 2 and "checkpoint step 2 in" in line and advice in line, err
    assert snapshot(run) == before
    shutil.move(run / "checkpoints" / "2", run / "damaged-step-2")  # as the advice says
    assert latest_checkpoint_step(run / "checkpoints") == 1


# ---------------------------------------------------------------------------------------------------------------------
# Resume means resume.


@pytest.mark.slow
def test_resume_keeps_the_runs_length_unless_extended(trained, tmp_path, run_cli, capsys):
    run = copy_run(trained, tmp_path)
    before = snapshot(run)
    code, err = run_cli(train_main, ["--resume", "--workdir", str(run), "--steps", "5"])
    line = one_line(err)
    assert code == 2 and "its own 2 steps" in line and "--steps 5" in line and "--extend-to N" in line
    code, err = run_cli(train_main, ["--resume", "--workdir", str(run), "--extend-to", "2"])
    assert code == 2 and "--extend-to 2: the run has 2 steps already" in one_line(err)
    code, err = run_cli(train_main, [*TINY, "--workdir", str(tmp_path / "new"), "--extend-to", "5"])
    assert code == 2 and "use it with --resume" in one_line(err)
    assert train_main(["--resume", "--workdir", str(run), "--no-progress"]) == 0
    assert "is complete (step 2 of 2): nothing to resume" in capsys.readouterr().out
    assert snapshot(run) == before

    assert train_main(["--resume", "--workdir", str(run), "--extend-to", "3", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "the learning-rate schedule changes at step 2 (poly decay refitted to 3 steps" in out
    saved = json.loads((run / "run.json").read_text())
    assert saved["steps"] == 3 and saved["schedule_changes"] == [{"at_step": 2, "steps": 3}]
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert rows[2]["elapsed_s"] > rows[1]["elapsed_s"]  # the run's time continues, not restarted
    from darswin_jax.checkpoint import Checkpointer

    with Checkpointer(run / "checkpoints", read_only=True) as ck:
        assert ck.restore_meta(3)["elapsed_s"] >= rows[1]["elapsed_s"]


# ---------------------------------------------------------------------------------------------------------------------
# Bad input: one clear line, exit 2, before any work.


@pytest.mark.parametrize(
    "value, message",
    [
        ("depths=abc", "--set depths=abc: depths takes integers, e.g. depths=2,2,2,2"),
        ("depths=a,b,c,d", "--set depths=a,b,c,d: depths takes integers, e.g. depths=2,2,2,2"),
        ("qkv_bias=3", "--set qkv_bias=3: qkv_bias takes true or false, e.g. qkv_bias=true"),
        ("window_size=1,2,3", "--set window_size=1,2,3: window_size takes 2 integers, e.g. window_size=1,16"),
    ],
)
def test_set_names_the_field_and_the_value(value, message, tmp_path, run_cli):
    code, err = run_cli(train_main, [*TINY, "--set", value, "--workdir", str(tmp_path / "run")])
    assert code == 2 and one_line(err) == f"train.py: error: {message}"
    assert not (tmp_path / "run").exists()


def test_outputs_that_cannot_be_written_are_named_before_any_work(
    tmp_path, read_only, under_a_file, monkeypatch, run_cli
):
    for workdir, why in ((under_a_file, "is a file, not a folder"), (read_only / "run", "cannot create it in")):
        code, err = run_cli(train_main, [*TINY, "--workdir", str(workdir)])
        assert code == 2 and f"--workdir {workdir}: " in one_line(err) and why in err
    run = fake_run(tmp_path)
    photo = tmp_path / "photo.png"
    cv2.imwrite(str(photo), np.zeros((32, 32, 3), np.uint8))
    code, err = run_cli(predict_main, [str(photo), "--xi", "0.5", "--workdir", str(run), "--out", f"{read_only}/x/d"])
    assert code == 2 and f"--out {read_only}/x: cannot create it in {read_only}" in one_line(err)
    code, err = run_cli(evaluate_main, ["--workdir", str(run), "--out", str(read_only), "--no-progress"])
    assert code == 2 and f"--out {read_only}: cannot write in it" in one_line(err)
    monkeypatch.setenv("DARSWIN_CACHE", str(read_only))  # an empty cache nobody can write in
    code, err = run_cli(train_main, [*TINY, "--workdir", str(tmp_path / "new")])
    assert code == 2 and f"DARSWIN_CACHE {read_only}: cannot write in it" in one_line(err)
    code, err = run_cli(evaluate_main, ["--workdir", str(run), "--no-progress"])
    assert code == 2 and "DARSWIN_CACHE" in one_line(err)
    assert not (tmp_path / "new").exists() and sorted(p.name for p in run.iterdir()) == ["run.json"]


@pytest.mark.parametrize(
    "name, text, message",
    [
        ("a.yaml", "%YAML:1.0\n---\nK: [1, 2\nD: {{{\n", "a.yaml: corrupt or unknown calibration file: line 4"),
        ("b.xml", '<?xml version="1.0"?>\n<opencv_storage>\n<K>1 2\n</opencv_storage>\n', "b.xml: corrupt or unknown "
         "calibration file: line 4: Mismatched closing tag (OpenCV's XML parser"),
        ("c.json", '{"K": [1, 2,\n 3', "c.json: corrupt JSON (Expecting"),
        ("d.yaml", bytes(range(256)), "d.yaml: not a text calibration file"),
    ],
)  # fmt: skip
def test_a_garbage_calibration_names_the_file_and_the_line(name, text, message, tmp_path, run_cli):
    calib = tmp_path / name
    calib.write_bytes(text if isinstance(text, bytes) else text.encode())
    photo = tmp_path / "photo.png"
    cv2.imwrite(str(photo), np.zeros((32, 32, 3), np.uint8))
    code, err = run_cli(predict_main, [str(photo), "--calib", str(calib), "--workdir", str(tmp_path / "none")])
    assert code == 2 and message in one_line(err), err


def test_fov_errors_are_plain_and_checked_before_the_model_loads(tmp_path, run_cli):
    photo = tmp_path / "photo.png"
    cv2.imwrite(str(photo), np.zeros((96, 128, 3), np.uint8))
    code, err = run_cli(predict_main, [str(photo), "--xi", "0.5", "--fov-deg", "400"])
    last = err.splitlines()[-1]  # after argparse's usage lines
    assert code == 2 and last.endswith("--fov-deg: a field of view lies between 0 and 360 degrees, got 400")
    # k1 = -0.3 folds at θ = 60.4°, inside both the image circle and the 175° the model reads. The run has no
    # checkpoint at all: the error comes before any model is built.
    calib = tmp_path / "fold.yaml"
    calib.write_text(
        "%YAML:1.0\n---\nK: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n"
        "  data: [40., 0., 64., 0., 40., 48., 0., 0., 1.]\n"
        "D: !!opencv-matrix\n  rows: 4\n  cols: 1\n  dt: d\n  data: [-0.3, 0., 0., 0.]\n"
        "image_width: 128\nimage_height: 96\n"
    )
    code, err = run_cli(predict_main, [str(photo), "--calib", str(calib), "--workdir", str(fake_run(tmp_path))])
    line = one_line(err)
    assert code == 2 and "fold.yaml: its lens KannalaBrandt(k1=-0.3" in line
    assert "folds at a 120.8° field of view (r(θ) stops growing at θ = 60.4°), inside the 175° the model" in line


def test_too_few_panoramas_for_a_batch_names_batch_size(tmp_path, run_cli):
    code, err = run_cli(train_main, [*TINY, "--batch-size", "16", "--workdir", str(tmp_path / "run")])
    line = one_line(err)
    assert code == 2 and "fewer than one batch of 16: pass --batch-size 7 or less" in line and "--panoramas" in line
