"""docs/results.md is what the committed trial records give: regenerated from experiments/results/
it is the committed file, its numbers are the records' own counts, a variant whose baseline has no
records says so, a folder without records is one error line, and the README's results table is
the document's."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner
from support.eval_results import results_folder, trial_record

from experiment.cli import main
from experiment.results_document import write_document

REPO = Path(__file__).resolve().parent.parent
RECORDS = Path("experiments/results")  # as the document names it: relative to the repository


def test_the_committed_document_is_what_the_records_give(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(REPO)
    text = write_document(RECORDS, tmp_path / "results.md")
    committed = (REPO / "docs/results.md").read_text()
    assert text == committed, "docs/results.md is stale: rerun `g3vla-experiment results experiments/results --out docs/results.md`"
    for figure in sorted((tmp_path / "results").iterdir()):
        assert f"](results/{figure.name})" in committed and (REPO / "docs/results" / figure.name).is_file()


def test_a_pooled_rate_is_the_count_in_the_records(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(REPO)
    lines = [json.loads(t) for t in (RECORDS / "libero_viewpoint_small/full-seed0/results.jsonl").read_text().splitlines() if t.strip()]
    wins = sum(r["success"] for r in lines)
    text = write_document(RECORDS, tmp_path / "results.md")
    section = text.split("\n## libero_viewpoint_small\n", 1)[1]  # other experiments have a `full` too
    row = next(line for line in section.splitlines() if line.startswith("| `full` | 0 |"))
    assert f"| {wins}/{len(lines)} ({wins / len(lines):.1%})" in row


def test_a_variant_without_its_baseline_records_says_so(tmp_path: Path) -> None:
    records = tmp_path / "experiments/results"
    shutil.copytree(REPO / RECORDS / "libero_viewpoint_small/full-seed0", records / "libero_viewpoint_small/full-seed0")
    shutil.copy(REPO / "experiments/libero_viewpoint_small.json", tmp_path / "experiments")
    text = write_document(records, tmp_path / "docs/results.md")
    assert "no trial records of `baseline`, `full_fixed`, `baseline_fixed`" in text
    assert "no difference of `full` to their baseline `baseline`, whose records are not committed" in text
    assert "### `full` against" not in text
    assert (tmp_path / "docs/results/libero_viewpoint_small_camera_shift.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


SHORT = "`full` ran 2 withheld trials per task, seed and camera shift, where the spec asks for 1"


@pytest.mark.parametrize(("withheld_asked", "note"), [(2, None), (1, SHORT)])
def test_withheld_trials_are_counted_against_the_withheld_count(tmp_path: Path, withheld_asked: int, note: str | None) -> None:
    """Three trials per task seen whole and the first two with the wrist withheld: what a spec with
    withhold_trials_per_task 2 asks for, and short of nothing; against 1, the note says so."""
    spec = {
        "data": {"record": {"tasks": ["libero_object:0"], "episodes_per_task": 1}},
        "recipe": str(REPO / "trainer/recipes/small_cpu.json"),
        "variants": ["full"],
        "evaluation": {"trials_per_task": 3, "withhold": ["wrist"], "withhold_trials_per_task": withheld_asked},
    }
    (tmp_path / "experiments").mkdir()
    (tmp_path / "experiments/w.json").write_text(json.dumps(spec))
    whole = [trial_record(0, k, True) for k in range(3)]
    results_folder(tmp_path / "experiments/results/w/full-seed0", whole + [{**r, "withhold": ["wrist"]} for r in whole[:2]])
    text = write_document(tmp_path / "experiments/results", tmp_path / "results.md")
    assert ("ran 2 withheld trials" in text) == (note is not None) and "ran 3 trials" not in text
    if note:
        assert note in text


def test_a_runs_training_records_give_its_row_and_loss_curve(tmp_path: Path) -> None:
    """100 steps logged every 10: 0.5 s a step but one 30 s pause (a checkpoint, a suspended
    process), action loss 1.0 until the last logged step's 0.2. The row's step time is the median,
    not the mean the pause would drag to 3.2 s; the final loss is over the last 10 steps alone."""
    found = results_folder(tmp_path / "records/x/full-seed0", [trial_record(0, k, k < 2) for k in range(3)])
    results_folder(tmp_path / "records/x/baseline-seed0", [trial_record(0, k, k < 1) for k in range(3)])
    logged = [
        {"step": s, "stage": 1, "loss": 1.0, "loss_act": 0.2 if s == 100 else 1.0, "step_time_s": 30.0 if s == 50 else 0.5}
        for s in range(10, 101, 10)
    ]
    (found / "training.jsonl").write_text("".join(json.dumps(r) + "\n" for r in logged))
    text = write_document(tmp_path / "records", tmp_path / "results.md")
    assert "| `full` | 0 | 100 | 0.500 s | 0.8 min | 0.2000 |" in text
    assert "| `baseline` | 0 |" not in text.split("Training, from", 1)[1]  # no training records: no row
    assert (tmp_path / "results/x_loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_an_evaluations_time_is_the_clock_time_its_trials_ran(tmp_path: Path) -> None:
    """Two clients: trials 0 and 1 at once (0-10 s and 5-15 s), then a 1,000 s pause (an
    interrupted run) before trial 2 resumes alone (1,015-1,035 s). Running: 15 + 20 = 35 s, not
    the 1,035 s span nor the 40 s the trials sum to; the simulator's share is of those 40 s."""
    starts, walls = (0.0, 5.0, 1015.0), (10.0, 10.0, 20.0)
    records = [
        {**trial_record(0, k, True), "started_at": 1e9 + t0, "wall_s": w, "timing": {"env_step": w / 2, "request": w / 4, "reset": 2.0}}
        for k, (t0, w) in enumerate(zip(starts, walls, strict=True))
    ]
    results_folder(tmp_path / "records/x/full-seed0", records)
    results_folder(tmp_path / "records/x/baseline-seed0", [trial_record(0, k, False) for k in range(3)])  # no times: no row
    text = write_document(tmp_path / "records", tmp_path / "results.md")
    table = text.split("Evaluation time, from", 1)[1]
    assert "| `full` | 0 | 3 | 0.6 min | 13.3 s | 1.14 | 50% | 25% | 15% |" in table
    assert "| `baseline` |" not in table


def test_a_folder_without_records_is_one_error_line(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    result = CliRunner().invoke(main, ["results", str(tmp_path / "empty"), "--out", str(tmp_path / "results.md")])
    assert result.exit_code == 1
    assert result.output.strip().count("\n") == 0 and "holds no trial records" in result.output


def test_the_readme_table_is_the_documents() -> None:
    readme = (REPO / "README.md").read_text().split("## Results", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in readme.splitlines() if line.startswith("|")]
    document = (REPO / "docs/results.md").read_text().splitlines()
    assert len(rows) > 3 and all(row in document for row in rows), "README's results table is not docs/results.md's: copy it from there"
    assert "](docs/results/libero_object_wide_success.png)" in readme


def test_a_placements_start_is_the_picked_objects_with_each_seeds_outcome(libero_loaded) -> None:
    """libero_object task 0 picks the alphabet soup: its start, not the basket's or a distractor's,
    is the point, and the two seeds' trials of one placement are one point with one success of two.
    Seeds whose trial started elsewhere, or a record without the picked object, are one error line."""
    from cache_schemas.errors import G3VLAError
    from experiment.starts import Start, starts

    def trial(seed_won: bool, trial_id: int, soup: list[float]) -> dict:
        scene = {"basket_1_main": [0.3, 0.2, 0.0, 0.0], "alphabet_soup_1_main": soup, "milk_1_main": [-0.3, -0.3, 0.0, 0.0]}
        return {**trial_record(0, trial_id, seed_won), "objects_start": scene}

    soup, other = [-0.08, -0.2, 0.01, 1.0], [-0.1, -0.25, 0.01, 0.0]
    points = starts([trial(True, 0, soup), trial(False, 0, soup), trial(False, 1, other)])
    assert points == {("libero_object", 0): [Start(-0.08, -0.2, 1, 2), Start(-0.1, -0.25, 0, 1)]}
    with pytest.raises(G3VLAError, match="trial 0: its trials started from different places"):
        starts([trial(True, 0, soup), trial(False, 0, other)])
    without = trial(True, 0, soup)
    del without["objects_start"]["alphabet_soup_1_main"]
    with pytest.raises(G3VLAError, match="objects_start has no alphabet_soup_1_main"):
        starts([without])
