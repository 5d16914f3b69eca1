"""benchmarks/gpu_check.py: its smallest run end to end on the CPU, and its guards (errors, budget, test output)."""

import importlib.util
import json
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "gpu_check.py"


@pytest.fixture(scope="module")
def gpu_check():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("gpu_check", module)  # its dataclasses resolve their annotations through it
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_smallest_run_on_the_cpu_fills_every_section(tmp_path, gpu_check):
    env = dict(os.environ)  # with the suite's cheap compiles (tests/conftest.py): the check's structure is tested here
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--out", str(out), "--small", "--budget-s", "900"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((out / "gpu_check.json").read_text())
    log = (out / "gpu_check.log").read_text()
    assert result["schema"] == gpu_check.SCHEMA and result["size"] == "small"
    sections = result["sections"]
    assert list(sections) == list(gpu_check.SECTIONS)
    for name, record in sections.items():
        assert record["status"] == "ok", (name, record.get("error"), record.get("traceback"))
        assert record["seconds"] >= 0
        assert f"{name}: ok" in log

    env_ = sections["environment"]
    assert env_["versions"]["jax"] and env_["devices"][0]["platform"] == "cpu"
    assert env_["backend_defaults"]["hand_vjp"] is True
    tests = sections["tests"]
    assert tests["passed"] > 0 and tests["failed"] == tests["errors"] == 0 and tests["failures"] == []
    assert (out / "tests.txt").exists()
    parity = sections["parity"]
    assert parity["passed"] is True and parity["results"]["default_precision"]["depth_max_abs_m"] == 0.0
    assert "highest_precision" not in parity["results"]  # a CPU is compared with itself once
    assert set(parity["reference_grad_norms"]) >= {"encoder", "head", "total"}
    rows = sections["paper"]["results"]
    assert set(rows) == {"baseline", "hand_vjp=False"} and not sections["paper"]["errors"]
    base = rows["baseline"]["2"]
    assert base["train_step_ms"] > 0 and base["forward_ms"] > 0 and base["loss_finite"]
    assert base["train_memory"]["temp_mb"] >= 0 and base["peak_device_mb"] is None  # no memory_stats on a CPU
    assert "forward_ms" not in rows["hand_vjp=False"]["2"]  # the rules change the backward only
    assert sections["paper_variants"]["variants"] == []
    forms = sections["formulations"]
    assert forms["polar_gather_b2"]["one_gather_sum"]["max_abs_diff"] < 1e-5
    assert forms["knn_mean_b2"]["one_gather_mean_autodiff"]["max_abs_diff"] < 1e-5
    assert sections["loader"]["images_per_s"] > 0
    recipe = sections["default_recipe"]
    assert recipe["devices"] == env_["device_count"] and recipe["steps"] == 3 and recipe["images_per_s"] > 0
    assert recipe["loss_finite"] and recipe["steps_total"] == 3 + 2 + 2  # the compile, a warm-up, 2 repeats
    assert recipe["formulations"]["hand_vjp"] is True
    summary = result["summary"]
    assert summary["over_baseline"]["hand_vjp=False"]["2"]["train_step_ms"] > 0
    assert summary["loader_over_step_images_per_s"]["default_recipe_step"] > 0


def test_a_failing_section_is_recorded_and_the_budget_skips_the_rest(tmp_path, gpu_check):
    check = gpu_check.Check(tmp_path, 60.0, gpu_check.SMALL, ["--out", str(tmp_path)])

    def fails(_):
        raise RuntimeError("no device")

    check.run("environment", fails)
    check.run("tests", lambda _: {"passed": 1})
    check.budget_s = 0.0
    check.run("parity", lambda _: pytest.fail("a section past the budget must not run"))
    sections = json.loads((tmp_path / "gpu_check.json").read_text())["sections"]
    assert sections["environment"]["status"] == "error"
    assert sections["environment"]["error"] == "RuntimeError: no device"
    assert "RuntimeError" in sections["environment"]["traceback"]
    assert sections["tests"] == {"status": "ok", "passed": 1, "seconds": sections["tests"]["seconds"]}
    assert sections["parity"]["status"] == "skipped" and "budget" in sections["parity"]["note"]
    assert "environment: error" in (tmp_path / "gpu_check.log").read_text()


def test_pytest_lines_are_parsed_with_spaces_in_ids(gpu_check):
    line = "tests/test_knn.py::test_brute_force_other_grids[image_size=32,samples_per_patch=(5, 2)] PASSED [ 10%]"
    m = gpu_check._RESULT.match(line)
    assert m.groups() == ("tests/test_knn.py::test_brute_force_other_grids[image_size=32,samples_per_patch=(5, 2)]",
                          "PASSED")  # fmt: skip
    assert gpu_check._RESULT.match("tests/test_gather.py::test_errors[a-b] FAILED").group(2) == "FAILED"
    m = gpu_check._SUMMARY_LINE.match("FAILED tests/test_gather.py::test_errors[a b] - AssertionError: x - y")
    assert m.group(2) == "tests/test_gather.py::test_errors[a b]" and m.group(3) == "AssertionError: x - y"


def test_the_checked_tests_exist_and_each_module_contributes(gpu_check):
    """The full check's tests section names modules that exist, and its -k keeps tests from every one of them (the
    small check's selection runs in test_smallest_run_on_the_cpu_fills_every_section)."""
    spec = gpu_check.TESTS
    for name in spec["files"]:
        assert (ROOT / name).is_file(), name
    command = [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", *spec["files"]]
    proc = subprocess.run([*command, "-k", spec["k"]], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    selected = {line.split("::")[0] for line in proc.stdout.splitlines() if "::" in line}
    assert selected == set(spec["files"]), set(spec["files"]) - selected
