"""Results file and report, without the simulator: torn lines, settings of a resumed run, per task /
suite / macro rows, the PNG and the CLI's one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from support.cli import REPO

from evaluation import report
from evaluation.protocol import EvaluationError
from evaluation.results import ResultsLog, check_camera_shifts, check_run, read_results


def _record(suite: str, task_id: int, trial: int, success: bool, max_steps: int | None = None) -> dict:
    return {
        "suite": suite,
        "task_id": task_id,
        "trial": trial,
        "task": f"task {task_id}",
        "success": success,
        "max_steps": max_steps or report.protocol.MAX_STEPS[suite],
        "error": None,
        "steps": 1,
    }


def test_summary_rows_and_macro(tmp_path: Path) -> None:
    records = [_record("libero_object", 0, k, k < 3) for k in range(4)] + [_record("libero_object", 1, k, True) for k in range(4)]
    records += [_record("libero_spatial", 2, k, k == 0) for k in range(2)]
    summary = report.summarize(records)
    assert [(t["name"], t["successes"], t["trials"]) for t in summary["tasks"]] == [
        ("libero_object task 0", 3, 4),
        ("libero_object task 1", 4, 4),
        ("libero_spatial task 2", 1, 2),
    ]
    assert [(s["suite"], s["successes"], s["trials"]) for s in summary["suites"]] == [("libero_object", 7, 8), ("libero_spatial", 1, 2)]
    assert summary["all"]["successes"] == 8 and summary["all"]["trials"] == 10
    assert summary["macro_rate"] == pytest.approx((7 / 8 + 1 / 2) / 2)  # suites weigh alike, not trials
    assert summary["protocol_step_limits"] is True
    assert report.summarize([_record("libero_object", 0, 0, True, max_steps=3)])["protocol_step_limits"] is False
    table = report.format_table(summary)
    assert "libero_object task 1" in table and "4/4" in table.replace(" ", "") and "68.8%" in table
    png = report.plot(summary, tmp_path / "r.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    none = report.summarize([_record("libero_goal", 0, k, False) for k in range(3)])  # 0 successes: the interval starts at the rate
    report.plot(none, tmp_path / "none.png")


def test_results_log_cuts_a_torn_line_and_keeps_the_rest(tmp_path: Path) -> None:
    with ResultsLog(tmp_path) as log:
        log.append(_record("libero_object", 0, 0, True))
    with open(tmp_path / "results.jsonl", "ab") as f:
        f.write(b'{"suite": "libe')  # killed mid-write
    assert len(read_results(tmp_path)) == 1  # a reader skips the torn last line
    with ResultsLog(tmp_path) as log:
        log.append(_record("libero_object", 0, 1, False))
    assert [r["trial"] for r in read_results(tmp_path)] == [0, 1]
    (tmp_path / "results.jsonl").write_text('not json\n{"a": 1}\n')
    with pytest.raises(EvaluationError):
        read_results(tmp_path)


def test_one_writer_per_results_folder(tmp_path: Path) -> None:
    with ResultsLog(tmp_path):
        with pytest.raises(EvaluationError, match="another g3vla-eval is writing"):
            ResultsLog(tmp_path)
    with ResultsLog(tmp_path) as log:  # released when the first one closed
        log.append(_record("libero_object", 0, 0, True))


def test_rerun_with_other_settings_is_refused(tmp_path: Path) -> None:
    check_run(tmp_path, {"seed": 7, "max_steps_override": None, "policy": {"policy": "scripted"}})
    check_run(tmp_path, {"seed": 7, "max_steps_override": None, "policy": {"policy": "scripted"}})
    with pytest.raises(EvaluationError, match="seed: 7 -> 8"):
        check_run(tmp_path, {"seed": 8, "max_steps_override": None, "policy": {"policy": "scripted"}})


def test_trials_at_several_camera_shifts_are_reported_per_shift(tmp_path: Path) -> None:
    """One folder, one trial list per camera shift: trial k at `none` and at `large` are two trials,
    the report has a table per shift and a success-against-shift line, and an old line without
    the key counts as `none`."""
    old = _record("libero_object", 0, 0, True)  # written before camera shifts: no camera_shift key
    with ResultsLog(tmp_path) as log:
        log.append(old)
        log.append({**_record("libero_object", 0, 1, True), "camera_shift": "none"})
        for k in range(2):
            log.append({**_record("libero_object", 0, k, k == 0), "camera_shift": "large"})
        log.append({**_record("libero_object", 0, 0, False), "camera_shift": "small"})
    summary = report.load_summary(tmp_path)
    by_shift = summary["camera_shifts"]
    assert list(by_shift) == ["none", "small", "large"]  # the levels' order
    assert [(n, s["all"]["successes"], s["all"]["trials"]) for n, s in by_shift.items()] == [
        ("none", 2, 2),
        ("small", 0, 1),
        ("large", 1, 2),
    ]
    table = report.format_table(summary)
    assert "camera shift large:" in table and "by camera shift:" in table
    assert report.plot(summary, tmp_path / "r.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with ResultsLog(tmp_path) as log:
        log.append({**_record("libero_object", 0, 1, True), "camera_shift": "large"})
    with pytest.raises(EvaluationError, match="repeats trial"):
        read_results(tmp_path)


def test_a_trial_written_before_camera_shifts_and_again_at_shift_none_is_one_trial_repeated(tmp_path: Path) -> None:
    """A line without the camera_shift key is the fixed camera's trial: the same trial written again
    under `none` is refused as a repeat, not counted twice."""
    with ResultsLog(tmp_path) as log:
        log.append(_record("libero_object", 0, 0, True))  # written before camera shifts: no camera_shift key
        log.append({**_record("libero_object", 0, 0, True), "camera_shift": "none"})
    with pytest.raises(EvaluationError, match="line 2 repeats trial 0 of libero_object:0 at camera shift none"):
        read_results(tmp_path)


def test_a_camera_shift_redefined_under_its_name_is_refused(tmp_path: Path) -> None:
    check_camera_shifts(tmp_path, {"tilt": {"name": "tilt", "roll_deg": [0, 5]}})
    check_camera_shifts(tmp_path, {"tilt": {"name": "tilt", "roll_deg": [0, 5]}, "none": {"name": "none"}})  # adding one is fine
    with pytest.raises(EvaluationError, match="tilt with other bands"):
        check_camera_shifts(tmp_path, {"tilt": {"name": "tilt", "roll_deg": [0, 9]}})


def test_report_cli(tmp_path: Path) -> None:
    with ResultsLog(tmp_path) as log:
        for k in range(3):
            log.append(_record("libero_spatial", 0, k, k != 1))
    cli = [sys.executable, "-m", "evaluation.cli", "report"]
    proc = subprocess.run([*cli, str(tmp_path), "--json"], cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["all"]["successes"] == 2 and summary["all"]["trials"] == 3
    assert (tmp_path / "report.png").is_file()
    empty = subprocess.run([*cli, str(tmp_path / "nothing")], cwd=REPO, capture_output=True, text=True)
    assert empty.returncode == 1 and empty.stderr.startswith("error: ") and len(empty.stderr.strip().splitlines()) == 1


def _write_lines(folder: Path, *lines: object) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "results.jsonl").write_text("".join((line if isinstance(line, str) else json.dumps(line)) + "\n" for line in lines))
    return folder


def _report(folder: Path, *extra: str) -> SimpleNamespace:
    """`g3vla-eval report FOLDER --json` in this process (the command line itself is tested above)."""
    from click.testing import CliRunner

    from evaluation.cli import main

    result = CliRunner().invoke(main, ["report", str(folder), *extra])
    return SimpleNamespace(returncode=result.exit_code, stdout=result.stdout, stderr=result.stderr)


GOOD = [_record("libero_object", 0, 0, True), _record("libero_object", 0, 1, False)]
BAD_RESULTS = {
    "a duplicated trial": ([*GOOD, GOOD[0]], ["line 3 repeats trial 0 of libero_object:0 at camera shift none (line 1)"]),
    "a success that is a number": ([GOOD[0], {**GOOD[1], "success": 1}], ["line 2: success: input should be a valid boolean (got 1)"]),
    "a success that is a string": ([GOOD[0], {**GOOD[1], "success": "yes"}], ["line 2: success", '"yes"']),
    "a trial record without its steps": ([{k: v for k, v in GOOD[0].items() if k != "steps"}], ["line 1: steps: missing"]),
}


@pytest.mark.parametrize("case", list(BAD_RESULTS))
def test_report_refuses_records_that_would_miscount(tmp_path: Path, case: str) -> None:
    lines, needles = BAD_RESULTS[case]
    proc = _report(_write_lines(tmp_path / "run", *lines), "--json")
    assert proc.returncode == 1 and len(proc.stderr.strip().splitlines()) == 1 and proc.stderr.startswith("error: "), proc.stderr
    assert all(n in proc.stderr for n in needles), proc.stderr
    assert not (tmp_path / "run" / "report.png").exists()
    fixed = _report(_write_lines(tmp_path / "run", *GOOD), "--json")  # the corrected file reports
    assert fixed.returncode == 0 and json.loads(fixed.stdout)["all"]["trials"] == 2


def test_report_skips_and_counts_lines_that_are_no_trial_records(tmp_path: Path) -> None:
    folder = _write_lines(tmp_path, GOOD[0], {"note": "by hand"}, [1, 2], "3", GOOD[1])
    summary = json.loads(_report(folder, "--json").stdout)
    assert summary["all"]["successes"] == 1 and summary["all"]["trials"] == 2 and summary["skipped_lines"] == 3
    assert "note: skipped 3 line(s) of results.jsonl that are no trial records" in _report(folder).stdout
    only_notes = _report(_write_lines(tmp_path / "notes", {"note": 1}))
    assert (
        only_notes.returncode == 1
        and "holds no finished trials" in only_notes.stderr
        and "1 line(s) are no trial records" in only_notes.stderr
    )
