"""`g3vla-experiment` as a user runs it, on a micro spec: 2 recorded episodes of 5 steps, a
3 + 3-step run of a tiny recipe per variant, one evaluation trial of 5 steps. One experiment folder
serves the module: it is SIGKILLed in the middle of training, then in the middle of evaluation, and
run to the end; later tests add a variant to it. Bad input is one `error:` line before anything runs."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import psutil
import pytest

pytest.importorskip("libero")

from click.testing import CliRunner
from conftest import REPO, assert_one_line_error, outlived

from evaluation.results import read_results
from experiment.cli import main

# One worker runs the module: its tests share one experiment folder (a module fixture).
pytestmark = pytest.mark.xdist_group("experiment")

EXPERIMENT = [sys.executable, "-m", "experiment.cli"]
TRAIN_STEPS = 6


def micro_recipe() -> dict:
    """trainer/recipes/small_cpu.json shrunk to seconds: tiny sizes, 3 + 3 steps, checkpoints at the stage ends."""
    recipe = json.loads((REPO / "trainer/recipes/small_cpu.json").read_text())
    recipe.update(name="micro", batch_size=2, chunk_size=4, log_every=1, checkpoint_every=1000)
    recipe["stages"][0].update(steps=3, warmup=1)
    recipe["stages"][1].update(steps=3, warmup=1)
    recipe["geometry"].update(heads=2)
    recipe["point_head"] = {"width": 32, "depth": 1, "heads": 2, "mlp_ratio": 4.0, "layerscale": 0.01, "channels": [16, 8, 8]}
    recipe["small"] = {"width": 32, "depth": 1, "heads": 2, "prefix_depth": 1, "expert_width": 32, "expert_depth": 1, "expert_heads": 2,
                       "text_length": 24, "patch": 14}
    return recipe


def micro_spec(**changes) -> dict:
    spec = {
        "name": "micro",
        "data": {"record": {"tasks": ["libero_object:0"], "episodes_per_task": 2, "placements": "fresh", "keep": "all", "max_steps": 5, "workers": 1}},
        "cache": {"teacher": "sim_depth", "shard_size": 8, "executor": "serial"},
        "recipe": "recipe.json",  # beside the spec
        "variants": ["full", "baseline"],
        "seeds": 1,
        "evaluation": {"trials_per_task": 1, "clients": 1, "max_steps": 5, "videos_per_task": 0},
    }
    spec.update(changes)
    return spec


def write_spec(folder: Path, **changes) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "recipe.json").write_text(json.dumps(micro_recipe()))
    path = folder / "micro.json"
    path.write_text(json.dumps(micro_spec(**changes)))
    return path


def start(spec: Path, out: Path, log: Path, *args: str) -> subprocess.Popen:
    with open(log, "w") as sink:
        return subprocess.Popen([*EXPERIMENT, "run", str(spec), "--out", str(out), "--quiet", *args], cwd=REPO, stdout=subprocess.DEVNULL, stderr=sink)


def run_to_end(spec: Path, out: Path, log: Path, *args: str) -> str:
    proc = start(spec, out, log, *args)
    assert proc.wait(timeout=900) == 0, log.read_text()[-3000:]
    return log.read_text()


def wait_for(condition, proc: subprocess.Popen, log: Path, what: str, timeout: float = 600) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        if proc.poll() is not None:
            raise AssertionError(f"the experiment exited ({proc.returncode}) before {what}:\n{log.read_text()[-3000:]}")
        time.sleep(0.05)
    raise AssertionError(f"no {what} within {timeout} s")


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
    spec, out = write_spec(base / "spec"), base / "out"

    # 1. Killed in the middle of training: the first checkpoint exists, the run is not finished.
    proc = start(spec, out, base / "1.log")
    wait_for(lambda: any(latest_checkpoint(p) for p in out.glob("train-full-seed0-*")), proc, base / "1.log", "a training checkpoint")
    psutil.Process(proc.pid).suspend()
    assert not (one(out, "train-full-seed0-*") / "policy.safetensors").exists()
    proc.kill()
    proc.wait()

    # 2. Killed in the middle of evaluation: its policy server is up, no trial is finished.
    proc = start(spec, out, base / "2.log")
    wait_for(lambda: any("serving" in p.read_text() for p in out.glob("eval-full-seed0-*/server.log")), proc, base / "2.log", "a serving policy server")
    experiment_process = psutil.Process(proc.pid)
    experiment_process.suspend()
    servers = [p for p in experiment_process.children(recursive=True) if "serving.cli" in " ".join(p.cmdline())]
    assert len(servers) == 1 and read_results(one(out, "eval-full-seed0-*")) == []
    proc.kill()
    proc.wait()
    alive = outlived(servers, timeout_s=30)

    # 3. Run to the end.
    last = run_to_end(spec, out, base / "3.log")
    return SimpleNamespace(base=base, spec=spec, out=out, logs=[(base / f"{k}.log").read_text() for k in (1, 2)] + [last], servers_left=alive)


@pytest.mark.slow
def test_results_hold_every_variant_with_wilson_intervals(experiment) -> None:
    out = experiment.out
    results = json.loads((out / "results.json").read_text())
    assert [v["name"] for v in results["variants"]] == ["full", "baseline"]
    for v in results["variants"]:
        assert v["complete"] and v["pooled"]["trials"] == 1
        lo, hi = v["pooled"]["ci95"]
        assert 0.0 <= lo <= v["pooled"]["rate"] <= hi <= 1.0 and hi > lo
        assert [(t["suite"], t["task_id"], t["trials"]) for t in v["tasks"]] == [("libero_object", 0, 1)]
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
    assert len(read_results(experiment.out / "evals/full-seed0")) == 1


@pytest.mark.slow
def test_an_added_variant_runs_alone(experiment) -> None:
    out = experiment.out
    before = done_mtimes(out)
    log = run_to_end(experiment.spec, out, experiment.base / "added.log", "--variants", "full,baseline,no_ray")
    after = done_mtimes(out)
    assert {name: after[name] for name in before} == before
    assert sorted(set(after) - set(before)) == sorted([one(out, "train-no_ray-seed0-*").name, one(out, "eval-no_ray-seed0-*").name])
    assert log.count("start ") == 2 and log.count("skip  ") == len(before)
    results = json.loads((out / "results.json").read_text())
    assert [v["name"] for v in results["variants"]] == ["full", "baseline", "no_ray"]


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
def test_a_viewpoint_experiment_compares_each_variant_with_its_own_datas_baseline_at_each_shift(tmp_path) -> None:
    """Demonstrations with a moving camera for full, fixed-camera ones for full_fixed and
    baseline_fixed; every policy evaluated at shifts none and small. A variant is compared with the
    baseline trained on its own data (full has none), at each shift; the figure of success against
    shift is made."""
    from libero_sim.recorder import recording_record

    fixed = {"camera_randomization": "none"}
    variants = ["full", {"name": "full_fixed", "like": "full", "record": fixed}, {"name": "baseline_fixed", "like": "baseline", "record": fixed}]
    record = {**micro_spec()["data"]["record"], "camera_randomization": "small"}
    spec = write_spec(tmp_path / "spec", data={"record": record}, variants=variants,
                      evaluation={**micro_spec()["evaluation"], "camera_shifts": ["none", "small"]})
    out = tmp_path / "out"
    run_to_end(spec, out, tmp_path / "run.log")
    moved = recording_record(one(out, "record-libero-camera-small-*") / "dataset")
    (fixed_recording,) = [p for p in out.glob("record-libero-*") if "camera" not in p.name]
    still = recording_record(fixed_recording / "dataset")
    assert all(e["camera"] is not None for e in moved["episodes"]) and all(e["camera"] is None for e in still["episodes"])
    results = json.loads((out / "results.json").read_text())
    by_name = {v["name"]: v for v in results["variants"]}
    # full's data has no baseline trained on it; full_fixed's has
    assert {n: v["baseline"] for n, v in by_name.items()} == {"full": None, "full_fixed": "baseline_fixed", "baseline_fixed": "baseline_fixed"}
    assert results["camera_shifts"] == ["none", "small"]
    for v in by_name.values():
        assert {k: r["trials"] for k, r in v["by_shift"].items()} == {"none": 1, "small": 1}
    assert set(by_name["full_fixed"]["vs_baseline_by_shift"]) == {"none", "small"}
    # the two policies ran the same trial (init state and camera) at each shift, so the trials pair up
    assert {k: d["pairs"] for k, d in by_name["full_fixed"]["vs_baseline_paired_by_shift"].items()} == {"none": 1, "small": 1}
    assert by_name["full_fixed"]["vs_baseline_paired"]["pairs"] == 2
    assert by_name["full"]["vs_baseline_by_shift"] == {} and by_name["baseline_fixed"]["vs_baseline_by_shift"] == {}
    assert by_name["full"]["vs_baseline_paired"] is None and by_name["baseline_fixed"]["vs_baseline_paired_by_shift"] == {}
    trials = read_results(out / "evals" / "full-seed0")
    cameras = {r["camera_shift"]: r["camera"]["c2w"] for r in trials}
    assert cameras.keys() == {"none", "small"} and cameras["none"] != cameras["small"]
    markdown = (out / "results.md").read_text()
    assert (out / "camera_shift.png").is_file() and "## Success by camera shift" in markdown
    assert "| full_fixed - baseline_fixed | paired |" in markdown and "| full_fixed - baseline_fixed | Newcombe |" in markdown


@pytest.mark.slow
def test_a_run_evaluated_at_a_checkpoint_trains_as_one_run(experiment, tmp_path) -> None:
    """With evaluation.checkpoints the run stops at each checkpoint, writes its policy and goes on:
    a policy the server loads, and the same final weights as the run trained in one go."""
    from safetensors.torch import load_file

    from experiment.training import checkpoint_policy_path, train_run
    from trainer.inference import load_policy

    out = experiment.out
    full = one(out, "train-full-seed0-*")
    recipe = json.loads((full / "step.json").read_text())["options"]["recipe"]
    dataset = one(out, "record-libero-*") / "dataset"
    train_run(tmp_path / "run", one(out, "cache-sim_depth-*") / "cache", dataset, recipe, [3], progress=False)
    assert load_policy(checkpoint_policy_path(tmp_path / "run", 3), "cpu").metadata["action_dim"] == 7
    ours, theirs = load_file(str(tmp_path / "run/policy.safetensors")), load_file(str(full / "policy.safetensors"))
    assert ours.keys() == theirs.keys() and all(ours[k].equal(theirs[k]) for k in ours)


def test_side_by_side_steps_wait_for_their_inputs_and_lanes(tmp_path, monkeypatch) -> None:
    """`--parallel`: an evaluation runs while the next variant trains; two runs never train at once
    on this machine; every step starts after the steps it reads."""
    from experiment import scheduler
    from experiment.context import Context
    from experiment.plan import Plan
    from experiment.steps import Step, is_done

    spans: dict[str, tuple[float, float]] = {}

    def act(step: Step, ctx) -> None:
        t0 = time.monotonic()
        time.sleep(0.3)
        spans[step.folder_name] = (t0, time.monotonic())

    monkeypatch.setattr(scheduler, "ACTIONS", {"record": act, "train": act, "eval": act})
    plan = Plan(spec=None)
    data = plan.add(Step("record", "data", {}))
    steps = [data]
    for variant in ("a", "b"):
        train = plan.add(Step("train", variant, {"v": variant}, deps=(data.key,), lane="train"))
        steps += [train, plan.add(Step("eval", variant, {"v": variant}, deps=(train.key,), lane="eval"))]
    scheduler.run_plan(Context(tmp_path, plan, progress=False), parallel=True)
    _, train_a, eval_a, train_b, _ = (spans[s.folder_name] for s in steps)
    for step in steps:
        assert is_done(tmp_path / step.folder_name)
        assert all(spans[step.folder_name][0] >= spans[plan.steps[d].folder_name][1] for d in step.deps)
    assert train_b[0] >= train_a[1], "two training runs at once"
    assert eval_a[0] < train_b[1] and train_b[0] < eval_a[1], "the evaluation of a did not run beside the training of b"


def test_variants_override_keeps_checkpoint_evaluations_only_for_variants_still_run() -> None:
    """The committed spec evaluates full at checkpoints; `--variants no_ray,no_prope` must run, with no
    checkpoint evaluations, and `--variants full,no_ray` keeps them for full alone."""
    from experiment.spec import load_spec, with_overrides

    spec = load_spec(REPO / "experiments/libero_object_small.json")
    assert spec.evaluation.checkpoint_variants == ("full",)
    assert with_overrides(spec, variants="no_ray,no_prope").evaluation.checkpoint_variants == ()
    assert with_overrides(spec, variants="full,no_ray").evaluation.checkpoint_variants == ("full",)


# The plan's keys, without running a step: each input of a step, changed alone, gives that step and
# every step after it new keys (so new folders, never a reused run), and the steps before it the same
# ones. The evaluation's tasks are given, so a recording's tasks reach the evaluation only through the steps.
STEP_KINDS = ("record", "cache", "train", "eval")


def planned_steps(folder: Path, *edits) -> dict[tuple[str, str], str]:
    """The micro experiment's planned steps, (kind, name) -> key, its spec and recipe changed by
    each `edit(spec, recipe)` in turn; written to `folder` (a later call there rewrites them)."""
    from experiment.plan import plan_experiment
    from experiment.spec import load_spec

    spec, recipe = micro_spec(), micro_recipe()
    spec["evaluation"]["tasks"] = ["libero_object:0"]
    for edit in edits:
        edit(spec, recipe)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "recipe.json").write_text(json.dumps(recipe))
    (folder / "micro.json").write_text(json.dumps(spec))
    plan = plan_experiment(load_spec(folder / "micro.json"), folder / "out")
    return {(s.kind, s.name): s.key for s in plan.steps.values()}


def planned_keys(folder: Path, *edits) -> dict[str, set[str]]:
    """planned_steps' keys by step kind."""
    steps = planned_steps(folder, *edits)
    return {kind: {key for (k, _), key in steps.items() if k == kind} for kind in STEP_KINDS}


def assert_new_from(first: str, before: dict[str, set[str]], after: dict[str, set[str]]) -> None:
    """The steps before kind `first` kept their keys; every step of `first` and after it has a new one."""
    k = STEP_KINDS.index(first)
    for kind in STEP_KINDS[:k]:
        assert after[kind] == before[kind], f"the {kind} steps changed"
    for kind in STEP_KINDS[k:]:
        assert after[kind] and after[kind].isdisjoint(before[kind]), f"a {kind} step kept its key: it would be reused"


def record_change(**changes):
    return lambda spec, recipe: spec["data"]["record"].update(changes)


def cache_change(**changes):
    return lambda spec, recipe: spec["cache"].update(changes)


def evaluation_change(**changes):
    return lambda spec, recipe: spec["evaluation"].update(changes)


def spec_change(**changes):
    return lambda spec, recipe: spec.update(changes)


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
    after = planned_keys(tmp_path, record_change(workers=2), cache_change(executor="local", workers=2, batch_size=4),
                         evaluation_change(clients=2), lambda spec, recipe: recipe.update(workers=3, log_every=7, checkpoint_every=500))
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

    from cache_schemas.camera import ImageTransform
    from synthetic_scene import profile_json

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
    from experiment.steps import STEP_FILE, Step, claim

    mine, other = Step("train", "full-seed0", {"recipe": 1}), Step("train", "full-seed0", {"recipe": 2})
    folder = tmp_path / mine.folder_name
    assert claim(folder, mine) is False and claim(folder, mine) is True  # started, then resumed
    written = (folder / STEP_FILE).read_text()
    with pytest.raises(G3VLAError, match="holds another step"):
        claim(folder, other)
    assert (folder / STEP_FILE).read_text() == written


@pytest.mark.parametrize(
    ("changes", "args", "needles"),
    [
        ({"evaluaton": {}}, [], ["unknown key(s) evaluaton"]),
        ({}, ["--variants", "full,no_such"], ["unknown variant 'no_such'"]),
        ({}, ["--trials-per-task", "0"], ["--trials-per-task", "below"]),
        ({}, ["--variants", "full,pi3x"], ["pi3x", "pi3x_checkpoint"]),
        ({"recipe": "no_such_recipe.json"}, [], ["no_such_recipe.json does not exist", "looked beside the spec"]),
        ({}, ["--tasks", "libero_goal:0"], ["libero_goal:0", "the scripted recorder cannot do it"]),
        ({"evaluation": {"checkpoints": [4]}}, [], ["step 4 is not a checkpoint", "[3, 6]"]),
        ({"evaluation": {"tasks": ["libero_object:0", "libero_object:0"]}}, [], ["evaluation.tasks names a task twice"]),
        ({"data": {"record": {**micro_spec()["data"]["record"], "tasks": ["libero_object:0", "libero_object:0"]}},
          "evaluation": {"tasks": ["libero_object:0"]}}, [], ["data.record.tasks names a task twice"]),
        ({"variants": ["full", "baseline", "full"]}, [], ["a variant is named twice"]),
        ({"seeds": [0, 0]}, [], ["seeds: give distinct seeds"]),
        ({"evaluation": {"camera_shifts": ["none", "small", "none"]}}, [], ["evaluation.camera_shifts: give distinct shifts"]),
        ({"evaluation": {"withhold": ["wrist", "agentview", "wrist"]}}, [], ["evaluation.withhold: give distinct conditions"]),
    ],
    ids=["unknown-key", "unknown-variant", "zero-trials", "pi3x-without-checkpoint", "missing-recipe", "task-not-recordable",
         "not-a-checkpoint", "evaluation-task-twice", "recorded-task-twice", "variant-twice", "seed-twice", "camera-shift-twice",
         "withheld-camera-twice"],
)
def test_bad_input_is_one_error_line_before_anything_runs(tmp_path, libero_loaded, changes, args, needles) -> None:
    spec, out = write_spec(tmp_path / "spec", **changes), tmp_path / "out"
    result = CliRunner().invoke(main, ["run", str(spec), "--out", str(out), *args])
    assert_one_line_error(result.exit_code, result.stderr, *needles)
    assert not out.exists()
