"""Cameras withheld from the policy: a withheld camera reaches the server as a mid-grey image of its
size with the K and pose the simulator gives it, the trial's record says what was withheld, a
withheld trial is a trial of its own for resuming and reporting, and `compare` pairs it with the
same trial seen whole. Records written before withholding read as nothing withheld."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support.cli import REPO, assert_one_line_error
from support.eval_results import results_folder, run_compare, trial_record
from support.fake_policy_server import FakeServer, KnownActions

from cache_schemas.errors import G3VLAError
from evaluation.protocol import EvaluationError, TrialSpec
from evaluation.results import ResultsLog, pending, read_results

SUITE, TASK = "libero_object", 0


@pytest.mark.slow  # the simulator
def test_a_withheld_camera_reaches_the_server_grey_with_its_true_calibration(tmp_path: Path, monkeypatch) -> None:
    """Each request is compared with the frames the simulator gave for it (the real
    `camera_frames`, whose results are kept as they pass)."""
    pytest.importorskip("libero")
    from evaluation.report import load_summary
    from evaluation.trial import EnvPool, EvalRunConfig, run_trial
    from libero_sim import simulator

    rendered = []

    def kept(*args, **kwargs):
        rendered.append(real(*args, **kwargs))
        return rendered[-1]

    real = simulator.camera_frames
    monkeypatch.setattr(simulator, "camera_frames", kept)
    withholds = (("wrist",), ("agentview", "wrist"))  # the wrist alone, every camera (`images`)
    records, envs = {}, EnvPool()
    try:
        for withhold in withholds:
            rendered.clear()
            with FakeServer(KnownActions(horizon=1)) as server:
                config = EvalRunConfig(server=server.url, out=str(tmp_path), max_steps_override=1)
                records[withhold] = run_trial(TrialSpec(SUITE, TASK, 0, withhold=withhold), config, envs)
            request, frames = server.requests[0], rendered[0]
            assert records[withhold]["withhold"] == list(withhold) and records[withhold]["error"] is None
            for camera in ("agentview", "wrist"):
                image = request[f"observation/images/{camera}"]
                assert image.shape == frames[camera].rgb.shape == (256, 256, 3) and image.dtype == np.uint8
                if camera in withhold:
                    assert np.all(image == 128) and not np.all(frames[camera].rgb == 128)
                else:
                    np.testing.assert_array_equal(image, frames[camera].rgb)
                np.testing.assert_array_equal(request[f"observation/intrinsics/{camera}"], frames[camera].K)
                np.testing.assert_array_equal(request[f"observation/extrinsics/{camera}"], frames[camera].c2w)
    finally:
        envs.close()

    # One trial under two withholdings is two trials: neither repeats the other, neither is pending.
    out = tmp_path / "eval"
    with ResultsLog(out) as log:
        for record in records.values():
            log.append(record)
    assert len(read_results(out)) == 2
    assert pending([TrialSpec(SUITE, TASK, 0, withhold=w) for w in withholds], out) == []
    assert pending([TrialSpec(SUITE, TASK, 0)], out) == [TrialSpec(SUITE, TASK, 0)]
    assert list(load_summary(out)["withheld"]) == ["wrist", "agentview+wrist"]
    figure = str(tmp_path / "c.png")
    across = json.loads(
        run_compare(str(out), str(out), "--json", "--a-withheld", "images", "--b-withheld", "wrist", "--figure", figure).stdout
    )
    assert across["all"]["paired"]["pairs"] == 1 and across["a_name"] == "eval (withheld: agentview+wrist)"


def test_withholding_a_camera_the_server_does_not_take_is_refused_before_any_trial(tmp_path: Path) -> None:
    from evaluation.run import run_trials

    refused = pytest.raises(EvaluationError, match="cannot withhold wrist: the policy server takes only agentview")
    with FakeServer(KnownActions(cameras=("agentview",))) as server, refused:
        run_trials([TrialSpec(SUITE, TASK, 0, withhold=("wrist",))], tmp_path / "eval", server=server.url, progress=False)
    assert not (tmp_path / "eval").exists()


@pytest.mark.parametrize(
    "value, needle", [("foo", "'foo' is not a set of cameras to withhold"), ("wrist,wrist", "give distinct conditions")]
)
def test_a_bad_withhold_is_one_error_line(value: str, needle: str) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(
        [sys.executable, "-m", "evaluation.cli", "libero", "--withhold", value, "--suites", SUITE, "--quiet"],
        cwd=REPO,
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    assert_one_line_error(proc.returncode, proc.stderr, "--withhold", needle)


def test_compare_splits_by_withholding_and_pairs_across_it(tmp_path: Path) -> None:
    """One policy's folder: trials 0-9 seen whole (wins 0-7, lines without `withhold`, as written
    before withholding existed) and with the wrist withheld (wins 0-2). Rows by withholding split
    them; every other row is of the trials seen whole."""
    seen = [trial_record(0, k, k < 8) for k in range(10)]
    blind_wrist = [{**trial_record(0, k, k < 3), "withhold": ["wrist"]} for k in range(10)]
    folder = results_folder(tmp_path / "full", seen + blind_wrist)
    both = json.loads(run_compare(str(folder), str(folder), "--json").stdout)
    assert [r["name"] for r in both["withheld"]] == ["none", "wrist"]  # against itself: every trial its own twin
    assert all(r["paired"]["only_a"] == r["paired"]["only_b"] == 0 and r["paired"]["pairs"] == 10 for r in both["withheld"])
    # The rows by task and over all trials are of the trials seen whole, not 11 wins of 20 pooled.
    assert both["rows_withheld"] == "none" and (both["all"]["a"]["successes"], both["all"]["a"]["trials"]) == (8, 10)
    assert [(r["a"]["successes"], r["a"]["trials"]) for r in both["tasks"]] == [(8, 10)]
    across = json.loads(run_compare(str(folder), str(folder), "--json", "--b-withheld", "wrist").stdout)
    assert across["withheld"] == [] and across["all"]["paired"] == {**across["all"]["paired"], "only_a": 5, "only_b": 0, "pairs": 10}
    assert (across["all"]["a"]["successes"], across["all"]["b"]["successes"]) == (8, 3) and "withhold" not in across["pair_fields"]
    missing = run_compare(str(folder), str(folder), "--a-withheld", "agentview")
    assert_one_line_error(missing.returncode, missing.stderr, "holds no trials with agentview withheld")


def test_records_before_withholding_read_as_nothing_withheld() -> None:
    from evaluation.report import load_summary

    folder = REPO / "experiments" / "results" / "libero_viewpoint_small" / "full-seed0"
    assert all("withhold" not in json.loads(line) for line in (folder / "results.jsonl").read_text().splitlines())
    assert load_summary(folder)["withhold"] == []


def test_the_experiment_reports_withheld_trials_apart_paired_seed_by_seed() -> None:
    """Seen whole, seed 0's policy wins trials 0-4 and seed 1's none; with the wrist withheld, seed
    0's wins 0-1 and seed 1's trial 0. Paired within each seed: withheld alone 1, seen alone 3, of 10."""
    from evaluation.seeds import tag
    from evaluation.stats import paired_difference
    from experiment.results import _withheld

    seen = tag([trial_record(0, k, True) for k in range(5)], 0) + tag([trial_record(0, k, False) for k in range(5)], 1)
    wrist = [
        r for seed, wins in ((0, 2), (1, 1)) for r in tag([{**trial_record(0, k, k < wins), "withhold": ["wrist"]} for k in range(5)], seed)
    ]
    (row,) = _withheld(wrist, seen)
    assert (row["name"], row["successes"], row["trials"]) == ("wrist", 3, 10)
    assert row["vs_nothing_withheld_paired"] == paired_difference(1, 3, 10)
    assert [p["rate"] for p in row["seeds"]["per_seed"]] == [0.4, 0.2]


def _plan(folder: Path, withhold: list[str] | None, variants: str | None = None, **evaluation):
    from experiment.plan import plan_experiment
    from experiment.spec import spec_from_dict, with_overrides

    evaluation = {"trials_per_task": 1, **({} if withhold is None else {"withhold": withhold}), **evaluation}
    spec = {
        "data": {"record": {"tasks": ["libero_object:0"], "episodes_per_task": 1}},
        "recipe": "trainer/recipes/small_cpu.json",
        "variants": ["baseline", "blind"],
        "evaluation": evaluation,
    }
    return plan_experiment(with_overrides(spec_from_dict(spec, "withhold", folder), variants=variants), folder / "out")


def test_an_experiment_evaluates_its_final_policies_with_cameras_withheld(tmp_path: Path, libero_loaded) -> None:
    from experiment.step_inputs import keyed

    plain, withheld = _plan(tmp_path, None), _plan(tmp_path, ["wrist", "images"])
    keys = {
        name: {kind: {s.key for s in plan.steps.values() if s.kind == kind} for kind in ("record", "cache", "train", "eval")}
        for name, plan in (("plain", plain), ("withheld", withheld))
    }
    assert all(keys["plain"][kind] == keys["withheld"][kind] for kind in ("record", "cache", "train"))
    assert keys["plain"]["eval"].isdisjoint(keys["withheld"]["eval"])  # new evaluations, the old ones' keys as before withholding
    evals = [s for s in withheld.steps.values() if s.kind == "eval"]
    assert [s.inputs.withhold for s in evals] == [(("wrist",), ("agentview", "wrist"))] * 2
    assert all("withhold" not in keyed(s.inputs) for s in plain.steps.values() if s.kind == "eval")
    for bad, needle in ((["none"], "'none' is the evaluation itself"), (["elbow"], "'elbow' is not a set of cameras")):
        with pytest.raises(G3VLAError, match=needle):
            _plan(tmp_path, bad)


def test_withheld_evaluations_may_be_fewer_trials_and_of_some_variants(tmp_path: Path, libero_loaded) -> None:
    """evaluation.withhold_trials_per_task: the first N of each task's trials, each paired with its
    twin seen whole; evaluation.withhold_variants: the variants evaluated with cameras withheld."""
    from experiment.evaluating import trial_specs

    plan = _plan(tmp_path, ["wrist"], trials_per_task=3, withhold_trials_per_task=2, withhold_variants=["baseline"])
    evals = {s.name: s.inputs for s in plan.steps.values() if s.kind == "eval"}
    assert (evals["baseline-seed0"].withhold, evals["baseline-seed0"].withhold_trials_per_task) == ((("wrist",),), 2)
    assert (evals["blind-seed0"].withhold, evals["blind-seed0"].withhold_trials_per_task) == (None, None)
    i = evals["baseline-seed0"]
    specs = trial_specs(i.tasks, i.trials_per_task, ["none"], [(), *i.withhold], "benchmark", i.withhold_trials_per_task)
    assert [(s.trial, s.withhold) for s in specs] == [(0, ()), (1, ()), (2, ()), (0, ("wrist",)), (1, ("wrist",))]
    # the default: every trial, every variant
    every = {s.name: s.inputs for s in _plan(tmp_path, ["wrist"], trials_per_task=3).steps.values() if s.kind == "eval"}
    assert {n: e.withhold_trials_per_task for n, e in every.items()} == {"baseline-seed0": 3, "blind-seed0": 3}
    # --variants keeps withhold_variants to those still run
    alone = _plan(tmp_path, ["wrist"], variants="blind", withhold_variants=["baseline"])
    assert [s.inputs.withhold for s in alone.steps.values() if s.kind == "eval"] == [None]
    for changes, needle in (
        ({"withhold_trials_per_task": 4, "trials_per_task": 3}, "withhold_trials_per_task 4 is more than trials_per_task 3"),
        ({"withhold_variants": ["full"]}, "evaluation.withhold_variants names full, which the experiment does not run"),
    ):
        with pytest.raises(G3VLAError, match=needle):
            _plan(tmp_path, ["wrist"], **changes)
    with pytest.raises(G3VLAError, match="apply to evaluation.withhold, which is empty"):
        _plan(tmp_path, None, withhold_trials_per_task=1)
