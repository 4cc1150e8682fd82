"""`g3vla-experiment` as a user runs it, on a micro spec: 2 recorded episodes of 5 steps, a
3 + 3-step run of a tiny recipe per variant, one evaluation trial of 5 steps at each of two camera
shifts. One experiment folder serves the module: it is SIGKILLed in the middle of training, then in
the middle of evaluation, and run to the end; then a variant on demonstrations of its own is added
to it. Bad input is one `error:` line before anything runs."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import psutil
import pytest

pytest.importorskip("libero")

from click.testing import CliRunner
from support.builds import outlived
from support.cli import REPO, assert_one_line_error
from support.experiment import (
    assert_new_from,
    cache_change,
    evaluation_change,
    micro_recipe,
    micro_spec,
    planned_keys,
    planned_steps,
    record_change,
    spec_change,
)
from support.waits import exited, wait_until

from evaluation.results import read_results
from experiment.cli import main

# One worker runs the module: its tests share one experiment folder (a module fixture).
pytestmark = pytest.mark.xdist_group("experiment")

EXPERIMENT = [sys.executable, "-m", "experiment.cli"]
TRAIN_STEPS = 6
SHIFTS = ["none", "small"]
# The variant added to the experiment: full, on demonstrations from a moving camera.
MOVING = {"name": "full_moving", "like": "full", "record": {"camera_randomization": "small"}}


def evaluation_at_shifts() -> dict:
    return {**micro_spec()["evaluation"], "camera_shifts": SHIFTS}


def write_spec(folder: Path, **changes) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "recipe.json").write_text(json.dumps(micro_recipe()))
    path = folder / "micro.json"
    path.write_text(json.dumps(micro_spec(**changes)))
    return path


def start(spec: Path, out: Path, log: Path, *args: str) -> subprocess.Popen:
    with open(log, "w") as sink:
        return subprocess.Popen(
            [*EXPERIMENT, "run", str(spec), "--out", str(out), "--quiet", *args], cwd=REPO, stdout=subprocess.DEVNULL, stderr=sink
        )


def run_to_end(spec: Path, out: Path, log: Path, *args: str) -> str:
    proc = start(spec, out, log, *args)
    assert proc.wait(timeout=900) == 0, log.read_text()[-3000:]
    return log.read_text()


def one(out: Path, pattern: str) -> Path:
    found = list(out.glob(pattern))
    assert len(found) == 1, (pattern, found)
    return found[0]


def done_mtimes(out: Path) -> dict[str, int]:
    return {p.parent.name: p.stat().st_mtime_ns for p in out.glob("*/done.json")}


@pytest.fixture(scope="module")
def experiment(tmp_path_factory) -> SimpleNamespace:
    """The micro experiment, SIGKILLed once in the middle of training and once in the middle of
    evaluation, then run to the end; with each run's stderr."""
    from trainer.checkpoint import latest_checkpoint

    base = tmp_path_factory.mktemp("experiment")
    spec, out = write_spec(base / "spec", evaluation=evaluation_at_shifts()), base / "out"

    # 1. Killed in the middle of training: the first checkpoint exists, the run is not finished.
    proc = start(spec, out, base / "1.log")
    wait_until(
        lambda: any(latest_checkpoint(p) for p in out.glob("train-full-seed0-*")), "a training checkpoint", exited(proc, base / "1.log")
    )
    psutil.Process(proc.pid).suspend()
    assert not (one(out, "train-full-seed0-*") / "policy.safetensors").exists()
    proc.kill()
    proc.wait()

    # 2. Killed in the middle of evaluation: its policy server is up, no trial is finished.
    proc = start(spec, out, base / "2.log")
    wait_until(
        lambda: any("serving" in p.read_text() for p in out.glob("eval-full-seed0-*/server.log")),
        "a serving policy server",
        exited(proc, base / "2.log"),
    )
    experiment_process = psutil.Process(proc.pid)
    experiment_process.suspend()
    servers = [p for p in experiment_process.children(recursive=True) if "serving.cli" in " ".join(p.cmdline())]
    assert len(servers) == 1 and read_results(one(out, "eval-full-seed0-*")) == []
    proc.kill()
    proc.wait()
    alive = outlived(servers)  # they die at once

    # 3. Run to the end, publishing each evaluation as it finishes.
    last = run_to_end(spec, out, base / "3.log", "--publish", str(base / "records"))
    return SimpleNamespace(
        base=base,
        spec=spec,
        out=out,
        logs=[(base / f"{k}.log").read_text() for k in (1, 2)] + [last],
        servers_left=alive,
        results=json.loads((out / "results.json").read_text()),  # as they were before a variant was added
    )


@pytest.fixture(scope="module")
def added(experiment) -> SimpleNamespace:
    """The experiment with MOVING added to its spec and run again: each step folder's done.json
    mtime before and after, and the run's stderr."""
    before = done_mtimes(experiment.out)
    spec = write_spec(experiment.base / "added", variants=["full", "baseline", MOVING], evaluation=evaluation_at_shifts())
    log = run_to_end(spec, experiment.out, experiment.base / "added.log")
    return SimpleNamespace(before=before, after=done_mtimes(experiment.out), log=log)


@pytest.mark.slow
def test_results_hold_every_variant_with_wilson_intervals(experiment) -> None:
    out, results = experiment.out, experiment.results
    assert [v["name"] for v in results["variants"]] == ["full", "baseline"]
    for v in results["variants"]:
        assert v["complete"] and v["pooled"]["trials"] == len(SHIFTS)
        lo, hi = v["pooled"]["ci95"]
        assert 0.0 <= lo <= v["pooled"]["rate"] <= hi <= 1.0 and hi > lo
        assert [(t["suite"], t["task_id"], t["trials"]) for t in v["tasks"]] == [("libero_object", 0, len(SHIFTS))]
        assert v["training"][0]["steps"] == TRAIN_STEPS and v["training"][0]["loss_curve"] == f"runs/{v['name']}-seed0/loss.png"
    full = results["variants"][0]
    assert full["vs_baseline"]["ci95"][0] <= full["vs_baseline"]["difference"] <= full["vs_baseline"]["ci95"][1]
    assert results["variants"][1]["vs_baseline"] is None
    assert all(s["status"] == "done" and s["wall_s"] > 0 for s in results["steps"])
    assert {s["kind"] for s in results["steps"]} == {"record", "cache", "train", "eval"}
    for figure in ("ablation.png", "loss_curves.png"):
        assert (out / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| full |" in (out / "results.md").read_text() and (out / "runs/baseline-seed0/policy.safetensors").is_file()

    from evaluation.cli import main as eval_cli

    report = CliRunner().invoke(eval_cli, ["report", str(out / "evals/full-seed0")])
    assert report.exit_code == 0 and "libero_object task 0" in report.output, report.output
    again = CliRunner().invoke(main, ["report", str(out), "--json"])
    assert again.exit_code == 0 and json.loads(again.stdout)["variants"][0]["pooled"] == full["pooled"]


@pytest.mark.slow
def test_publish_copies_each_finished_runs_records_and_never_loses_a_trial(experiment, tmp_path) -> None:
    """Every finished run is published, also when the folder's index (steps.json) no longer names
    full."""
    from experiment.index import INDEX, read_index, write_index
    from experiment.plan import plan_experiment
    from experiment.results_document import write_document
    from experiment.spec import load_spec, with_overrides

    out, records = experiment.out, tmp_path / "experiments/results"
    runs = sorted(f"{r['variant']}-seed{r['seed']}" for r in read_index(out)["runs"])
    whole_plan = (out / INDEX).read_bytes()
    try:
        # `run --variants baseline` keeps full in the index (the same experiment); an index that no
        # longer names it (a changed spec's) leaves its links, which publish follows.
        write_index(plan_experiment(with_overrides(load_spec(experiment.spec), variants="baseline"), out), out)
        index = read_index(out)
        assert sorted(f"{r['variant']}-seed{r['seed']}" for r in index["runs"]) == runs
        (out / INDEX).write_text(json.dumps({**index, "runs": [r for r in index["runs"] if r["variant"] == "baseline"]}))
        published = CliRunner().invoke(main, ["publish", str(out), "--records", str(records)])
    finally:
        (out / INDEX).write_bytes(whole_plan)
    assert published.exit_code == 0, published.output
    assert published.output.split() == [str(records / "micro" / run) for run in runs]
    for run in runs:
        folder = records / "micro" / run
        assert (folder / "results.jsonl").read_bytes() == (out / "evals" / run / "results.jsonl").read_bytes()
        assert (folder / "run.json").read_bytes() == (out / "evals" / run / "run.json").read_bytes()
        assert (folder / "training.jsonl").read_bytes() == (out / "runs" / run / "metrics.jsonl").read_bytes()
    # Publishing again copies nothing: every file there is as published.
    copied_at = {f: f.stat().st_mtime_ns for f in records.rglob("*") if f.is_file()}
    unchanged = CliRunner().invoke(main, ["publish", str(out), "--records", str(records)])
    assert unchanged.exit_code == 0 and unchanged.output == "", unchanged.output
    assert {f: f.stat().st_mtime_ns for f in records.rglob("*") if f.is_file()} == copied_at
    text = write_document(records, tmp_path / "results.md", specs=experiment.spec.parent)
    assert f"| `full` | 0 | {TRAIN_STEPS} |" in text and "training records" not in text

    # A trial the experiment folder lacks (an earlier evaluation's) is kept, not overwritten.
    kept = records / "micro" / runs[0] / "results.jsonl"
    before = kept.read_text() + json.dumps({**json.loads(kept.read_text().splitlines()[0]), "trial": 99}) + "\n"
    kept.write_text(before)
    again = CliRunner().invoke(main, ["publish", str(out), "--records", str(records)])
    assert_one_line_error(again.exit_code, again.output, "holds 1 trial(s) that", "publishing would lose them")
    assert kept.read_text() == before


@pytest.mark.slow
def test_run_publishes_each_evaluation_as_it_finishes(experiment) -> None:
    """`run --publish RECORDS` copies full's records before the baseline's training starts, not only
    at the end, so a session cut off later keeps them; the records are the evaluation's own."""
    last = experiment.logs[-1]
    records = experiment.base / "records" / "micro"
    full_line = f"publish full-seed0 into {records}"
    full_published = last.index(full_line)
    assert last.index("done  eval full-seed0") < full_published < last.index("start train baseline-seed0")
    # The baseline's end publishes the baseline alone: full's records there are as published.
    assert f"publish baseline-seed0 into {records}" in last[full_published:]
    assert "full-seed0 into" not in last[full_published + len(full_line) :]
    for run in ("full-seed0", "baseline-seed0"):
        assert (records / run / "results.jsonl").read_bytes() == (experiment.out / "evals" / run / "results.jsonl").read_bytes()


@pytest.mark.slow
def test_a_sigkilled_experiment_resumes_where_it_was(experiment) -> None:
    from trainer.metrics import read_metrics

    training_killed, evaluation_killed, last = experiment.logs
    assert "done  record libero" in training_killed and "done  cache sim_depth" in training_killed
    # The rerun after the kill in training: the data steps are not redone, training goes on from its checkpoint.
    assert "skip  record libero" in evaluation_killed and "skip  cache sim_depth" in evaluation_killed
    assert "start train full-seed0 (resuming)" in evaluation_killed and "resuming train-full-seed0-" in evaluation_killed
    assert "done  train full-seed0" in evaluation_killed
    # The rerun after the kill in evaluation: training is not redone, the evaluation step is finished.
    assert "skip  train full-seed0" in last and "start eval full-seed0 (resuming)" in last and "done  eval full-seed0" in last
    assert experiment.servers_left == [], "the policy server outlived its SIGKILLed experiment"
    steps = [r["step"] for r in read_metrics(experiment.out / "runs/full-seed0/metrics.jsonl")]
    assert steps == list(range(1, TRAIN_STEPS + 1))
    assert len(read_results(experiment.out / "evals/full-seed0")) == len(SHIFTS)


@pytest.mark.slow
def test_an_added_variant_runs_alone(experiment, added) -> None:
    """Only the added variant's steps run (its recording, cache, training and evaluation); every
    step done before is skipped and left as it was."""
    out = experiment.out
    assert {name: added.after[name] for name in added.before} == added.before
    new = sorted(set(added.after) - set(added.before))
    cache = [p.parent.name for p in out.glob("cache-sim_depth-*/done.json") if p.parent.name not in added.before]
    assert new == sorted(
        [
            one(out, "record-libero-camera-small-*").name,
            *cache,
            one(out, "train-full_moving-seed0-*").name,
            one(out, "eval-full_moving-seed0-*").name,
        ]
    )
    assert len(cache) == 1 and added.log.count("start ") == 4 and added.log.count("skip  ") == len(added.before)
    results = json.loads((out / "results.json").read_text())
    assert [v["name"] for v in results["variants"]] == ["full", "baseline", "full_moving"]


@pytest.mark.slow
def test_a_changed_recipe_is_a_new_training_step(experiment) -> None:
    """The plan of the same experiment with a changed recipe: the same data steps, new training and
    evaluation folders; a recipe key that does not change what is computed keeps them."""
    from experiment.plan import plan_experiment
    from experiment.spec import load_spec

    def folders(spec) -> dict[str, set[str]]:
        plan = plan_experiment(spec, experiment.out)
        return {kind: {s.folder_name for s in plan.steps.values() if s.kind == kind} for kind in ("record", "cache", "train", "eval")}

    spec = load_spec(experiment.spec)
    old = folders(spec)
    assert all((experiment.out / f).is_dir() for names in old.values() for f in names)
    new = folders(dataclasses.replace(spec, recipe_overrides={"peak_lr": 5e-3}))
    assert new["record"] == old["record"] and new["cache"] == old["cache"]
    assert new["train"].isdisjoint(old["train"]) and new["eval"].isdisjoint(old["eval"])
    assert not any((experiment.out / f).exists() for f in new["train"] | new["eval"])
    assert folders(dataclasses.replace(spec, recipe_overrides={"log_every": 7})) == old


@pytest.mark.slow
def test_a_viewpoint_experiment_compares_each_variant_with_its_own_datas_baseline_at_each_shift(experiment, added) -> None:
    """full and baseline on fixed-camera demonstrations, full_moving on a moving camera's; every
    policy evaluated at shifts none and small. A variant is compared with the baseline trained on
    its own data (full_moving has none), at each shift; the figure of success against shift is made."""
    from libero_sim.recording_parts import recording_record

    out = experiment.out
    moved = recording_record(one(out, "record-libero-camera-small-*") / "dataset")
    (fixed_recording,) = [p for p in out.glob("record-libero-*") if "camera" not in p.name]
    still = recording_record(fixed_recording / "dataset")
    assert all(e["camera"] is not None for e in moved["episodes"]) and all(e["camera"] is None for e in still["episodes"])
    results = json.loads((out / "results.json").read_text())
    by_name = {v["name"]: v for v in results["variants"]}
    # full_moving's data has no baseline trained on it; full's has
    assert {n: v["baseline"] for n, v in by_name.items()} == {"full": "baseline", "baseline": "baseline", "full_moving": None}
    assert results["camera_shifts"] == ["none", "small"]
    for v in by_name.values():
        assert {k: r["trials"] for k, r in v["by_shift"].items()} == {"none": 1, "small": 1}
    assert set(by_name["full"]["vs_baseline_by_shift"]) == {"none", "small"}
    # the two policies ran the same trial (init state and camera) at each shift, so the trials pair up
    assert {k: d["pairs"] for k, d in by_name["full"]["vs_baseline_paired_by_shift"].items()} == {"none": 1, "small": 1}
    assert by_name["full"]["vs_baseline_paired"]["pairs"] == 2
    assert by_name["full_moving"]["vs_baseline_by_shift"] == {} and by_name["baseline"]["vs_baseline_by_shift"] == {}
    assert by_name["full_moving"]["vs_baseline_paired"] is None and by_name["baseline"]["vs_baseline_paired_by_shift"] == {}
    trials = read_results(out / "evals" / "full-seed0")
    cameras = {r["camera_shift"]: r["camera"]["c2w"] for r in trials}
    assert cameras.keys() == {"none", "small"} and cameras["none"] != cameras["small"]
    markdown = (out / "results.md").read_text()
    assert (out / "camera_shift.png").is_file() and "## Success by camera shift" in markdown
    assert "| full - baseline | paired |" in markdown and "| full - baseline | Newcombe |" in markdown


@pytest.mark.slow
def test_a_run_evaluated_at_a_checkpoint_trains_as_one_run(experiment, tmp_path) -> None:
    """With evaluation.checkpoints the run stops at each checkpoint, writes its policy and goes on:
    a policy the server loads, and the same final weights as the run trained in one go."""
    from safetensors.torch import load_file

    from experiment.training import checkpoint_policy_path, train_run
    from trainer.inference import load_policy

    out = experiment.out
    full = one(out, "train-full-seed0-*")
    step = json.loads((full / "step.json").read_text())
    cache = one(out, f"cache-*-{step['deps'][0][:12]}") / "cache"  # a step folder ends in its key's first 12 digits
    train_run(tmp_path / "run", cache, Path(step["options"]["dataset_root"]), step["options"]["recipe"], [3], progress=False)
    assert load_policy(checkpoint_policy_path(tmp_path / "run", 3), "cpu").metadata["action_dim"] == 7
    ours, theirs = load_file(str(tmp_path / "run/policy.safetensors")), load_file(str(full / "policy.safetensors"))
    assert ours.keys() == theirs.keys() and all(ours[k].equal(theirs[k]) for k in ours)


def test_side_by_side_steps_wait_for_their_inputs_and_lanes(tmp_path, monkeypatch) -> None:
    """`--parallel`: an evaluation runs while the next variant trains; two runs never train at once
    on this machine; every step starts after the steps it reads. Judged by the order of the steps'
    starts and ends, not by clocks: the evaluation of a and the training of b meet at a barrier,
    which only two steps running at once can pass (its timeout only ends a hang)."""
    import threading

    from experiment import scheduler
    from experiment.context import Context
    from experiment.plan import Plan
    from experiment.step_inputs import EvalInputs, RecordInputs, TrainInputs
    from experiment.steps import ExperimentStep, is_done

    events: list[tuple[str, str]] = []  # ("start" | "end", step folder), in the order they happened
    lock = threading.Lock()
    side_by_side = threading.Barrier(2, timeout=300)
    training = [0, 0]  # running now, most at once

    def act(step: ExperimentStep, ctx) -> None:
        with lock:
            events.append(("start", step.folder_name))
            if step.kind == "train":
                training[0] += 1
                training[1] = max(training)
        if (step.kind, step.name) in (("eval", "a"), ("train", "b")):
            side_by_side.wait()
        with lock:
            events.append(("end", step.folder_name))
            if step.kind == "train":
                training[0] -= 1

    monkeypatch.setattr(scheduler, "ACTIONS", {"record": act, "train": act, "eval": act})
    plan = Plan(spec=None)
    data = plan.add(
        ExperimentStep(
            "data",
            RecordInputs(tasks=(("libero_object", 0),), episodes_per_task=1, placements="fresh", keep="all", max_steps=5, seed=0, size=128),
        )
    )
    steps = [data]
    for variant in ("a", "b"):
        train = plan.add(ExperimentStep(variant, TrainInputs(cache=data.key, recipe={"v": variant}, checkpoints=())))
        evaluation = EvalInputs(
            train=train.key,
            checkpoint=None,
            tasks=(("libero_object", 0),),
            trials_per_task=1,
            seed=7,
            max_steps=5,
            videos_per_task=0,
            device="cpu",
        )
        steps += [train, plan.add(ExperimentStep(variant, evaluation))]
    scheduler.run_plan(Context(tmp_path, plan, progress=False), parallel=True)
    for step in steps:
        assert is_done(tmp_path / step.folder_name)
        for dep in step.deps:
            assert events.index(("start", step.folder_name)) > events.index(("end", plan.steps[dep].folder_name)), (
                f"{step.folder_name} started before {dep}"
            )
    assert training[1] == 1, "two training runs at once"
    assert not side_by_side.broken, "the evaluation of a did not run beside the training of b"


def test_variants_override_keeps_checkpoint_evaluations_only_for_variants_still_run() -> None:
    """The committed spec evaluates full at checkpoints; `--variants no_ray,no_prope` must run, with no
    checkpoint evaluations, and `--variants full,no_ray` keeps them for full alone."""
    from experiment.spec import load_spec, with_overrides

    spec = load_spec(REPO / "experiments/libero_object_small.json")
    assert spec.evaluation.checkpoint_variants == ("full",)
    assert with_overrides(spec, variants="no_ray,no_prope").evaluation.checkpoint_variants == ()
    assert with_overrides(spec, variants="full,no_ray").evaluation.checkpoint_variants == ("full",)


def test_seed_flags_plan_only_the_seeds_named_with_the_same_steps(libero_loaded, tmp_path) -> None:
    """`--seed 2` (e.g. the seed a lost folder still lacks) plans seed 2 alone, as the very step
    `--seeds 3` plans for it, so either command resumes the other's training."""
    from experiment.plan import plan_experiment
    from experiment.spec import load_spec, with_overrides

    spec = load_spec(REPO / "experiments/libero_object_wide.json")

    def train_keys(seeds: int | tuple[int, ...]) -> set[str]:
        plan = plan_experiment(with_overrides(spec, variants="baseline", seeds=seeds), tmp_path)
        return {step.key for step in plan.steps.values() if step.kind == "train"}

    trains = {label: train_keys(seeds) for label, seeds in (("count", 3), ("one", (2,)), ("two", (1, 2)))}
    assert len(trains["count"]) == 3 and len(trains["one"]) == 1 and len(trains["two"]) == 2
    assert trains["one"] < trains["two"] < trains["count"]
    assert with_overrides(spec, seeds=(2, 1)).seeds == (2, 1)


def test_a_broken_index_is_one_error_line_for_run_and_report(libero_loaded, tmp_path) -> None:
    """`run` reads the folder's earlier index to keep its runs: a broken one is named, not a traceback."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "steps.json").write_text("{not json")
    spec = str(REPO / "experiments/libero_object_wide.json")
    for args in (["run", spec, "--out", str(out), "--variants", "baseline", "--seed", "0"], ["report", str(out)]):
        result = CliRunner().invoke(main, args)
        assert_one_line_error(result.exit_code, result.output, "experiment index", "steps.json is not valid JSON")
    assert (out / "steps.json").read_text() == "{not json"


def test_the_index_keeps_earlier_runs_of_the_same_experiment_and_drops_a_changed_ones(libero_loaded, tmp_path) -> None:
    """`run --seed 1` after `run --seed 0` and `run --variants baseline` after that: the folder's
    index (what `report` reads) holds every run, variants in the order first run; a changed recipe
    is another experiment, whose index holds its own runs alone."""
    from experiment.index import read_index, write_index
    from experiment.plan import plan_experiment
    from experiment.spec import load_spec, with_overrides

    spec, out = load_spec(REPO / "experiments/libero_object_wide.json"), tmp_path / "out"
    out.mkdir()

    def index_after(changed, **overrides) -> dict:
        plan = plan_experiment(with_overrides(changed, **overrides), out)
        write_index(plan, out)
        return read_index(out)

    def runs(index: dict) -> set[tuple[str, int]]:
        return {(r["variant"], r["seed"]) for r in index["runs"]}

    index_after(spec, variants="full,baseline", seeds=(0,))
    index_after(spec, variants="full,baseline", seeds=(1,))
    index = index_after(spec, variants="baseline", seeds=(2,))
    ordered = [(r["variant"], r["seed"]) for r in index["runs"]]
    assert ordered == [("full", 0), ("full", 1), ("baseline", 0), ("baseline", 1), ("baseline", 2)]
    assert index["variants"] == ["full", "baseline"] and index["baselines"] == {"full": "baseline", "baseline": "baseline"}
    folders = [s["folder"] for s in index["steps"]]
    assert len(folders) == len(set(folders)) and {r["train"] for r in index["runs"]} <= set(folders)
    assert {p.name for p in (out / "evals").iterdir()} == {f"{v}-seed{s}" for v, s in runs(index)}
    changed = dataclasses.replace(spec, recipe_overrides={**spec.recipe_overrides, "peak_lr": 5e-3})
    assert runs(index_after(changed, variants="full", seeds=(0,))) == {("full", 0)}


COMMITTED_SPECS = sorted(p for p in (REPO / "experiments").glob("*.json") if "variants" in json.loads(p.read_text()))


@pytest.mark.parametrize("path", COMMITTED_SPECS, ids=lambda p: p.name)
def test_every_committed_spec_plans(path: Path, libero_loaded, tmp_path) -> None:
    """A committed spec that no longer loads or plans (a renamed recipe, a key the schema dropped)
    fails here, not after a user's hours of recording: one training run per variant and seed."""
    from experiment.plan import plan_experiment
    from experiment.spec import load_spec

    spec = load_spec(path)
    plan = plan_experiment(spec, tmp_path / "out")
    trains = [s for s in plan.steps.values() if s.kind == "train"]
    assert len(trains) == len(spec.variants) * len(spec.seeds) and {s.kind for s in plan.steps.values()} >= {"record", "cache", "eval"}


# The plan's keys, without running a step (support/experiment.py plans them).
TINY_DA3 = {"random_init": True, "teacher_size": "tiny"}
OWN_VARIANT = {"name": "mine", "like": "full", "overrides": {"peak_lr": 2e-3}}

# name: (the spec as it was, the change); None: the micro spec
RECORDING_CHANGES = {
    "more tasks": (None, record_change(tasks=["libero_object:0", "libero_object:1"])),
    "more episodes": (None, record_change(episodes_per_task=3)),
    "benchmark placements": (None, record_change(placements="benchmark")),
    "keep successful": (None, record_change(keep="successful")),
    "longer episodes": (None, record_change(max_steps=6)),
    "another seed": (None, record_change(seed=1)),
    "a moving camera": (None, record_change(camera_randomization="small")),
    "another moving camera": (record_change(camera_randomization="small"), record_change(camera_randomization="medium")),
}
CACHE_CHANGES = {
    "another teacher": (None, cache_change(teacher="da3", options=TINY_DA3)),
    "a teacher option": (cache_change(teacher="da3", options=TINY_DA3), cache_change(options={**TINY_DA3, "da3_resolution": 518})),
    "another shard size": (None, cache_change(shard_size=16)),
    "another device": (None, cache_change(device="cuda")),
}
TRAINING_CHANGES = {
    "a recipe override": (None, spec_change(recipe_overrides={"peak_lr": 5e-3})),
    "the recipe file": (None, lambda spec, recipe: recipe["stages"][1].update(steps=4)),
    "another seed": (None, spec_change(seeds=[1])),
    "checkpoints evaluated": (spec_change(variants=["full"]), evaluation_change(checkpoints=[3])),  # the baseline is one stage: no step 3
    "a variant's overrides": (spec_change(variants=[OWN_VARIANT]), spec_change(variants=[{**OWN_VARIANT, "overrides": {"peak_lr": 3e-3}}])),
    "blind images": (None, spec_change(recipe_overrides={"blind": True})),
}
EVALUATION_CHANGES = {
    "another task": (None, evaluation_change(tasks=["libero_object:1"])),
    "more trials": (None, evaluation_change(trials_per_task=2)),
    "another seed": (None, evaluation_change(seed=8)),
    "another step limit": (None, evaluation_change(max_steps=6)),
    "videos": (None, evaluation_change(videos_per_task=1)),
    "another server device": (None, evaluation_change(device="cuda")),
    "camera shifts": (None, evaluation_change(camera_shifts=["none", "small"])),
    "withheld cameras": (None, evaluation_change(withhold=["wrist"])),
}


def _planned_before_and_after(folder: Path, case) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    base, change = case
    base = [base] if base is not None else []
    return planned_keys(folder, *base), planned_keys(folder, *base, change)


@pytest.mark.parametrize("change", list(RECORDING_CHANGES))
def test_a_changed_recording_makes_new_cache_training_and_evaluation_steps(tmp_path, libero_loaded, change) -> None:
    assert_new_from("record", *_planned_before_and_after(tmp_path, RECORDING_CHANGES[change]))


@pytest.mark.parametrize("change", list(CACHE_CHANGES))
def test_a_changed_cache_makes_new_training_and_evaluation_steps(tmp_path, libero_loaded, change) -> None:
    assert_new_from("cache", *_planned_before_and_after(tmp_path, CACHE_CHANGES[change]))


@pytest.mark.parametrize("change", list(TRAINING_CHANGES))
def test_a_changed_training_input_makes_new_training_and_evaluation_steps(tmp_path, libero_loaded, change) -> None:
    assert_new_from("train", *_planned_before_and_after(tmp_path, TRAINING_CHANGES[change]))


@pytest.mark.parametrize("change", list(EVALUATION_CHANGES))
def test_a_changed_evaluation_input_makes_new_evaluation_steps_only(tmp_path, libero_loaded, change) -> None:
    assert_new_from("eval", *_planned_before_and_after(tmp_path, EVALUATION_CHANGES[change]))


# The micro experiment's data steps keyed as they were when step inputs were dicts (they read no
# recipe, so only a change of their own inputs, or of steps.FORMAT, moves them).
DATA_KEYS = {
    "fixed camera": (
        None,
        {
            ("record", "libero"): "c07946ccdcca24699428a68557b8f9534538d69f5ab0ecbdd70097c348459f77",
            ("cache", "sim_depth"): "cf9804e6fa7ee7056e1fa84683daefcdd651c5aa0115282f25c4b6d73be91b3a",
        },
    ),
    "moving camera": (
        record_change(camera_randomization="small"),
        {
            ("record", "libero-camera-small"): "262c5b5e47e95c7f158963c9a5dcef252241a598ac1668949ca66456a027773d",
            ("cache", "sim_depth"): "0683d41163efecb4e7d42cd55835dcbbaff99e49be24eae38e1cd6847be54f50",
        },
    ),
}


@pytest.mark.parametrize("case", list(DATA_KEYS))
def test_data_steps_keep_the_keys_they_had(tmp_path, libero_loaded, case) -> None:
    edit, keys = DATA_KEYS[case]
    steps = planned_steps(tmp_path, *([edit] if edit else []))
    assert {step: key for step, key in steps.items() if step[0] in ("record", "cache")} == keys


def test_inputs_added_before_the_format_rule_are_keyed_only_when_set(tmp_path, libero_loaded) -> None:
    """experiment/step_inputs.py: a fixed camera, the nominal camera alone, nothing withheld and the
    benchmark's init states leave their fields out of the key; set, they are in it (a recipe's
    blind is tests/test_blind.py's)."""
    from experiment.plan import plan_experiment
    from experiment.spec import load_spec
    from experiment.step_inputs import keyed

    def fields(*edits) -> dict[str, set[str]]:
        planned_steps(tmp_path, *edits)
        plan = plan_experiment(load_spec(tmp_path / "micro.json"), tmp_path / "out")
        return {s.kind: set(keyed(s.inputs)) for s in plan.steps.values()}

    plain = fields()
    assert plain["record"] == {"tasks", "episodes_per_task", "placements", "keep", "max_steps", "seed", "size"}
    assert plain["eval"] == {
        "train",
        "checkpoint",
        "tasks",
        "trials_per_task",
        "seed",
        "max_steps",
        "videos_per_task",
        "device",
        "withhold_trials_per_task",  # added after the rule: keyed always
    }
    every = fields(
        record_change(camera_randomization="small"),
        evaluation_change(camera_shifts=["none", "small"], withhold=["wrist"], placements="wide"),
    )
    assert every["record"] == plain["record"] | {"camera"}
    assert every["eval"] == plain["eval"] | {"camera_shifts", "withhold", "placements"}


def test_a_rewritten_teacher_checkpoint_makes_new_cache_training_and_evaluation_steps(tmp_path, libero_loaded) -> None:
    """A checkpoint option is keyed by its file's path, size and modification time: new weights at
    the same path are a new cache."""
    checkpoint = tmp_path / "model.safetensors"
    checkpoint.write_bytes(b"old weights")
    uses_it = cache_change(teacher="da3", options={"checkpoint": checkpoint.name})
    before = planned_keys(tmp_path, uses_it)
    assert planned_keys(tmp_path, uses_it) == before
    checkpoint.write_bytes(b"the new, longer weights")
    assert_new_from("cache", before, planned_keys(tmp_path, uses_it))


def test_a_rewritten_pi3x_checkpoint_makes_new_pi3x_cache_alignment_training_and_evaluation(tmp_path, libero_loaded) -> None:
    """pi3x_aligned reads the pi3x cache aligned to the simulator-depth one: new pi3x weights make a
    new pi3x cache, alignment, run and evaluation; the recording and the simulator-depth cache stay."""
    checkpoint = tmp_path / "pi3x.safetensors"
    checkpoint.write_bytes(b"old weights")
    aligned = spec_change(variants=["pi3x_aligned"], pi3x_checkpoint=checkpoint.name)
    before = planned_steps(tmp_path, aligned)
    checkpoint.write_bytes(b"the new, longer weights")
    after = planned_steps(tmp_path, aligned)
    assert after.keys() == before.keys()
    changed = {step for step in after if after[step] != before[step]}
    assert changed == {("cache", "pi3x"), ("align", "pi3x"), ("train", "pi3x_aligned-seed0"), ("eval", "pi3x_aligned-seed0")}


def test_what_changes_only_how_a_step_runs_keeps_every_key(tmp_path, libero_loaded) -> None:
    """Worker counts, executors, batch sizes of the teacher, clients and the recipe keys the
    trainer's own resume ignores change how a step runs, not what it writes."""
    before = planned_keys(tmp_path)
    after = planned_keys(
        tmp_path,
        record_change(workers=2),
        cache_change(executor="local", workers=2, batch_size=4),
        evaluation_change(clients=2),
        lambda spec, recipe: recipe.update(workers=3, log_every=7, checkpoint_every=500, grad_accum=2),
    )
    assert after == before


def test_a_variants_own_recording_gives_its_run_its_own_data_cache_training_and_evaluation(tmp_path, libero_loaded) -> None:
    """A variant whose `record` moves the camera trains on its own recording: none of its steps is
    the full variant's, though the two recipes are the same."""
    from experiment.plan import plan_experiment
    from experiment.spec import load_spec

    variants = ["full", {"name": "full_moving", "like": "full", "record": {"camera_randomization": "small"}}]
    plan = plan_experiment(load_spec(write_spec(tmp_path, variants=variants)), tmp_path / "out")

    def steps(run) -> set[str]:
        cache = plan.steps[run.train].deps[0]
        return {plan.steps[cache].deps[0], cache, run.train, *run.evals.values()}

    full, moving = (steps(r) for r in plan.runs)
    assert len(full) == len(moving) == 4 and full.isdisjoint(moving)


@pytest.mark.parametrize("change", ["more episodes", "another profile"])
def test_a_changed_dataset_makes_new_cache_training_and_evaluation_steps(tmp_path, libero_loaded, synthetic_dataset, change) -> None:
    """data.dataset: the cache's key holds the dataset's fingerprint and its profile, so a dataset
    that changed at the same path (more episodes) or is read through another profile is new data."""
    import shutil

    from support.synthetic_scene import profile_json

    from cache_schemas.camera import ImageTransform

    def place(episodes: int, stored: ImageTransform) -> None:
        root, _ = synthetic_dataset(ImageTransform.ROT180, episodes=episodes, frames=3)
        shutil.rmtree(tmp_path / "dataset", ignore_errors=True)
        shutil.copytree(root, tmp_path / "dataset")
        (tmp_path / "profile.json").write_text(json.dumps(profile_json(stored)))

    reads_it = spec_change(data={"dataset": "dataset", "profile": "profile.json"})
    place(1, ImageTransform.ROT180)
    before = planned_keys(tmp_path, reads_it)
    if change == "more episodes":
        place(2, ImageTransform.ROT180)
    else:
        place(1, ImageTransform.FLIP_X)
    assert_new_from("cache", before, planned_keys(tmp_path, reads_it))


def test_a_step_folder_holding_another_step_is_refused(tmp_path) -> None:
    """A folder's step.json names its step's whole key; a step whose folder name is the same (a
    12-digit prefix) but whose key is not must not take the folder over."""
    from cache_schemas.errors import G3VLAError
    from experiment.step_inputs import TrainInputs
    from experiment.steps import STEP_FILE, ExperimentStep, claim

    mine, other = (ExperimentStep("full-seed0", TrainInputs(cache="c", recipe={"peak_lr": lr}, checkpoints=())) for lr in (1e-3, 2e-3))
    folder = tmp_path / mine.folder_name
    assert claim(folder, mine) is False and claim(folder, mine) is True  # started, then resumed
    written = (folder / STEP_FILE).read_text()
    with pytest.raises(G3VLAError, match="holds another step"):
        claim(folder, other)
    assert (folder / STEP_FILE).read_text() == written


@pytest.mark.parametrize(
    ("changes", "args", "needles"),
    [
        ({"evaluaton": {}}, [], ["unknown key 'evaluaton'"]),
        ({}, ["--variants", "full,no_such"], ["unknown variant 'no_such'"]),
        ({}, ["--trials-per-task", "0"], ["--trials-per-task", "greater than or equal to 1"]),
        ({}, ["--variants", "full,pi3x"], ["pi3x", "pi3x_checkpoint"]),
        ({"recipe": "no_such_recipe.json"}, [], ["no_such_recipe.json does not exist", "looked beside the spec"]),
        ({}, ["--tasks", "libero_goal:0"], ["libero_goal:0", "the scripted recorder cannot do it"]),
        ({"evaluation": {"checkpoints": [4]}}, [], ["step 4 is not a checkpoint", "[3, 6]"]),
        ({"evaluation": {"tasks": ["libero_object:0", "libero_object:0"]}}, [], ["evaluation.tasks names a task twice"]),
        (
            {
                "data": {"record": {**micro_spec()["data"]["record"], "tasks": ["libero_object:0", "libero_object:0"]}},
                "evaluation": {"tasks": ["libero_object:0"]},
            },
            [],
            ["data.record.tasks names a task twice"],
        ),
        ({"variants": ["full", "baseline", "full"]}, [], ["a variant is named twice"]),
        ({"seeds": [0, 0]}, [], ["seeds: give distinct seeds"]),
        ({}, ["--seed", "1", "--seed", "1"], ["--seed: give distinct seeds"]),
        ({}, ["--seeds", "2", "--seed", "1"], ["give --seeds N or --seed K, not both"]),
        ({"evaluation": {"camera_shifts": ["none", "small", "none"]}}, [], ["evaluation.camera_shifts: give distinct shifts"]),
        ({"evaluation": {"withhold": ["wrist", "agentview", "wrist"]}}, [], ["evaluation.withhold: give distinct conditions"]),
    ],
    ids=[
        "unknown-key",
        "unknown-variant",
        "zero-trials",
        "pi3x-without-checkpoint",
        "missing-recipe",
        "task-not-recordable",
        "not-a-checkpoint",
        "evaluation-task-twice",
        "recorded-task-twice",
        "variant-twice",
        "seed-twice",
        "seed-flag-twice",
        "seeds-and-seed",
        "camera-shift-twice",
        "withheld-camera-twice",
    ],
)
def test_bad_input_is_one_error_line_before_anything_runs(tmp_path, libero_loaded, changes, args, needles) -> None:
    spec, out = write_spec(tmp_path / "spec", **changes), tmp_path / "out"
    result = CliRunner().invoke(main, ["run", str(spec), "--out", str(out), *args])
    assert_one_line_error(result.exit_code, result.stderr, *needles)
    assert not out.exists()


def test_a_spec_reads_each_form_a_field_may_take(tmp_path) -> None:
    """Seeds as a count or a list, variants by name or as objects, tasks as SUITE:ID, data as a
    recording or a dataset: each held in one form; a seed given twice or a task not SUITE:ID is one line."""
    from cache_schemas.errors import G3VLAError
    from experiment.spec import DatasetData, Variant, spec_from_dict

    own = {"name": "mine", "like": "full", "overrides": {"peak_lr": 1e-3}}
    spec = spec_from_dict(micro_spec(seeds=3, variants=["full", own]), "micro", tmp_path, "micro.json")
    assert spec.seeds == (0, 1, 2) and spec.folder == tmp_path and spec.data.tasks == (("libero_object", 0),)
    assert spec.variants == (Variant("full"), Variant("mine", {"peak_lr": 1e-3}, "full"))
    listed = spec_from_dict(
        micro_spec(seeds=[4, 1], data={"dataset": "ds", "profile": "p.json"}, evaluation={"tasks": ["libero_object:2"]}), "micro", tmp_path
    )
    assert (
        listed.seeds == (4, 1) and listed.data == DatasetData(Path("ds"), "p.json") and listed.evaluation.tasks == (("libero_object", 2),)
    )
    with pytest.raises(G3VLAError, match=r"^micro.json: seeds: give distinct seeds, at least one \(got \[1, 1\]\)$"):
        spec_from_dict(micro_spec(seeds=[1, 1]), "micro", tmp_path, "micro.json")
    with pytest.raises(
        G3VLAError, match=r"^micro.json: evaluation.tasks\[0\]: expected SUITE:ID, e.g. libero_object:0 \(got \"object0\"\)$"
    ):
        spec_from_dict(micro_spec(evaluation={"tasks": ["object0"]}), "micro", tmp_path, "micro.json")
    with pytest.raises(G3VLAError, match=r"^micro.json: unknown key 'folder' \(known: name, data, recipe,"):
        spec_from_dict(micro_spec(folder="elsewhere"), "micro", tmp_path, "micro.json")
