"""The results document (docs/results.md) and its figures, from committed records alone:
`g3vla-experiment results experiments/results --out docs/results.md`.

The records folder holds one folder per experiment, named as its spec (`experiments/<name>.json`),
with one `g3vla-eval` output folder per variant and training seed (`<variant>-seed<k>/`:
results.jsonl, run.json, and the training's metrics as training.jsonl; `g3vla-experiment publish`
copies them from an experiment folder, experiment/publish.py), and folders of the scripted policy's episode lines
(`python -m libero_sim.scripted_success`: a results.jsonl whose first line is the request). Every
number comes from the statistics the reports share (evaluation/report.py for rates,
evaluation/compare.py for paired and unpaired differences, evaluation/stats.py underneath), and
every figure from experiment/figures.py, so the document says what the records say; a test
regenerates it and compares."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cache_schemas.errors import G3VLAError
from evaluation import report as eval_report
from evaluation.compare import compare
from evaluation.results import RESULTS, read_trials, withheld
from evaluation.seeds import SEED_FIELD, read_seeds
from evaluation.stats import rate
from evaluation.wall_time import wall_time
from evaluation.withhold import in_order, label
from experiment.figures import ablation_figure, camera_shift_figure, loss_figure, starts_figure
from experiment.index import RUN_LABEL
from experiment.publish import TRAINING
from experiment.report import difference_cell, interval, paired_cell, seeds_cell
from experiment.spec import ExperimentSpec, Variant, load_spec
from experiment.starts import has_starts, starts
from experiment.steps import canonical_json
from experiment.variants import is_baseline, variant_cache

COMMAND = "g3vla-experiment results"


@dataclass(frozen=True)
class RecordedExperiment:
    """An experiment's committed evaluation folders, by variant and training seed."""

    name: str
    spec: ExperimentSpec | None  # None: no spec of that name
    folders: dict[str, dict[int, Path]]  # variant -> seed -> folder; variants in the spec's order, then by name

    def seed_folders(self, variant: str, seeds: list[int]) -> list[Path]:
        return [self.folders[variant][s] for s in seeds]


@dataclass(frozen=True)
class Comparison:
    """Policy a against policy b on the seeds both were evaluated with."""

    a: str
    b: str
    seeds: list[int]
    twins_only: bool
    about: str  # what the comparison is, in words


def write_document(records: Path, out: Path, specs: Path | None = None) -> str:
    """Write `out` and its figures (in the folder named as `out` without its suffix); return the text."""
    records, out = Path(records), Path(out)
    specs = records.parent if specs is None else Path(specs)
    experiments, scripted = read_records(records, specs)
    if not experiments and not scripted:
        raise G3VLAError(f"{records} holds no trial records (<experiment>/<variant>-seed<k>/{RESULTS}) and no scripted episode lines")
    figures = out.with_suffix("")
    figures.mkdir(parents=True, exist_ok=True)
    lines = _preamble(records)
    for experiment in experiments:
        lines += _experiment_section(experiment, figures, out.parent)
    for name, episodes in scripted.items():
        lines += _scripted_section(name, episodes, records)
    text = "\n".join(lines).rstrip("\n") + "\n"
    out.write_text(text)
    return text


def read_records(records: Path, specs: Path) -> tuple[list[RecordedExperiment], dict[str, list[dict[str, Any]]]]:
    """The experiments (those with seed folders) and the scripted episode files, by name."""
    experiments, scripted = [], {}
    for folder in sorted(p for p in records.iterdir() if p.is_dir()):
        if (folder / RESULTS).is_file():
            scripted[folder.name] = _episode_lines(folder / RESULTS)
            continue
        found: dict[str, dict[int, Path]] = {}
        for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
            if (m := RUN_LABEL.match(sub.name)) and (sub / RESULTS).is_file():
                found.setdefault(m["variant"], {})[int(m["seed"])] = sub
        if found:
            spec_file = specs / f"{folder.name}.json"
            spec = load_spec(spec_file) if spec_file.is_file() else None
            order = [v.name for v in spec.variants] if spec else []
            names = [n for n in order if n in found] + sorted(set(found) - set(order))
            experiments.append(RecordedExperiment(folder.name, spec, {n: dict(sorted(found[n].items())) for n in names}))
    return experiments, scripted


def _episode_lines(path: Path) -> list[dict[str, Any]]:
    lines = [json.loads(t) for t in path.read_text().splitlines() if t.strip()]
    if not lines or "request" not in lines[0]:
        raise G3VLAError(f"{path}: not scripted episode lines (the first line holds the request) nor inside a <variant>-seed<k> folder")
    return lines


def baselines(spec: ExperimentSpec | None) -> dict[str, str | None]:
    """Each spec variant's baseline: the baseline-like variant trained on the same data (as the plan
    matches them: the same cache kind and the same changes to data.record)."""
    if spec is None:
        return {}
    data = {v.name: _data_of(spec, v) for v in spec.variants}
    base = {data[v.name]: v.name for v in spec.variants if is_baseline(v)}
    return {v.name: base.get(data[v.name]) for v in spec.variants}


def _data_of(spec: ExperimentSpec, variant: Variant) -> tuple[str, str]:
    changes = {k: v for k, v in (variant.record or {}).items() if getattr(spec.data, k, None) != v}
    return variant_cache(variant), canonical_json(changes)


def comparisons(experiment: RecordedExperiment) -> list[Comparison]:
    """Each recorded variant against its recorded baseline, then each variant of the spec's own
    that changes the recording against the variant it is like, on their twin trials."""
    found, spec = experiment.folders, experiment.spec
    out = []
    for name, base in baselines(spec).items():
        if name in found and base in found and base != name:
            about = f"`{name}` against its baseline `{base}`, trained on the same data"
            out.append(Comparison(name, base, _common(found, name, base), False, about))
    for v in spec.variants if spec else ():
        if v.record and v.like in found and v.name in found:
            out.append(
                Comparison(
                    v.like,
                    v.name,
                    _common(found, v.like, v.name),
                    True,
                    f"`{v.like}` against `{v.name}`, its recipe trained on data recorded with {canonical_json(v.record)}, "
                    "over their twin trials only",
                )
            )
    return [c for c in out if c.seeds]


def _common(found: dict[str, dict[int, Path]], a: str, b: str) -> list[int]:
    return sorted(found[a].keys() & found[b].keys())


def _preamble(records: Path) -> list[str]:
    return [
        "# Results",
        "",
        f"Generated by `{COMMAND} {records.as_posix()} --out docs/results.md` from the trial records committed under "
        f"`{records.as_posix()}/`; tests/test_results_document.py regenerates it and compares, so a number here is the records' "
        "number. "
        "Do not edit it by hand.",
        "",
        "A rate is successes / trials with its 95% Wilson interval. A difference A - B carries two 95% intervals: paired, Tango's "
        "score interval over the twin trials (the same training seed, suite, task, init state, trial, camera shift, evaluation seed "
        "and placements), where (k:m of n) counts the n twin pairs of which A alone won k and B alone m; and unpaired, Newcombe's "
        "hybrid score interval over all trials of each side. Every number but those of the withheld-camera tables is over the trials "
        "that withheld nothing.",
        "",
    ]


def _experiment_section(experiment: RecordedExperiment, figures: Path, doc_folder: Path) -> list[str]:
    found = experiment.folders
    records = {name: read_seeds(list(seeds.values())).records for name, seeds in found.items()}
    trials = {name: _seen(rs) for name, rs in records.items()}
    summaries = {name: eval_report.summarize(rs) for name, rs in trials.items()}
    lines = [f"## {experiment.name}", ""]
    lines += _setting(experiment, trials)
    lines += _missing(experiment, records)
    lines += _variant_table(experiment, summaries)
    shifts = eval_report.shift_order(r.get("camera_shift", "none") for rs in trials.values() for r in rs)
    by_shift = {name: {s: eval_report.summarize(rs)["all"] for s, rs in _group(trials[name], "camera_shift").items()} for name in found}
    if len(shifts) > 1:
        lines += _shift_table(shifts, by_shift)
    compared = [(c, _compare(experiment, c)) for c in comparisons(experiment)]
    lines += _figures(experiment, summaries, by_shift, shifts, compared, figures, doc_folder)
    lines += _starts(experiment.name, trials, figures, doc_folder)
    for c, summary in compared:
        lines += _comparison_table(c, summary)
    lines += _withheld_table(experiment)
    lines += _evaluation_time_table(experiment)
    lines += _training_table(experiment, figures, doc_folder)
    return lines


def _seen(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in records if not withheld(r)]


def _group(records: list[dict[str, Any]], field: str) -> dict[str, list[dict[str, Any]]]:
    groups: dict[str, list] = {}
    for r in records:
        groups.setdefault(r.get(field, "none"), []).append(r)
    return groups


def _setting(experiment: RecordedExperiment, trials: dict[str, list[dict[str, Any]]]) -> list[str]:
    records = [r for rs in trials.values() for r in rs]
    suites = sorted({r["suite"] for r in records})
    seeds = sorted({r["seed"] for r in records})
    placements = sorted({r.get("placements", "benchmark") for r in records})
    protocol = eval_report.summarize(records)["protocol_step_limits"]
    limits = "the protocol's step limits" if protocol else "step limits overridden (not the protocol's)"
    spec = f"Spec: `experiments/{experiment.name}.json`." if experiment.spec else "No spec of this name is committed."
    recorded = ", ".join(f"`{n}` (seed {_listed(s)})" for n, s in experiment.folders.items())
    return [
        f"{spec} Records: {recorded}. Evaluated on {', '.join(suites)} under openpi's LIBERO protocol with {limits}, "
        f"evaluation seed {_listed(seeds)}, "
        f"placements {', '.join(placements)}.",
        "",
    ]


def _missing(experiment: RecordedExperiment, trials: dict[str, list[dict[str, Any]]]) -> list[str]:
    """What the spec asks for that the records (`trials`, withheld ones included) do not hold."""
    spec, found = experiment.spec, experiment.folders
    if spec is None:
        return []
    notes: list[str] = []
    absent = [v.name for v in spec.variants if v.name not in found]
    if absent:
        notes.append(f"no trial records of {_names(absent)}, so no number here involves them")
    orphans: dict[str, list[str]] = {}
    for name, base in baselines(spec).items():
        if name in found and base is not None and base not in found:
            orphans.setdefault(base, []).append(name)
    notes += [
        f"no difference of {_names(names)} to their baseline `{base}`, whose records are not committed" for base, names in orphans.items()
    ]
    for name, seeds in found.items():
        if missing := [s for s in spec.seeds if s not in seeds]:
            notes.append(f"`{name}` lacks the records of seed(s) {_listed(missing)}")
    asked = spec.evaluation.trials_per_task
    withheld_asked = spec.evaluation.withhold_trials_per_task or asked
    short: dict[tuple[str, int], list[str]] = {}
    for name, records in trials.items():
        groups = _trial_groups(records)
        for under_withholding, want in ((False, asked), (True, withheld_asked)):
            counts = sorted({len(rs) for key, rs in groups.items() if bool(key[-1]) == under_withholding})
            if counts and counts != [want]:
                short.setdefault(("/".join(map(str, counts)) + (" withheld" if under_withholding else ""), want), []).append(name)
    notes += [
        f"{_names(names)} ran {n} trials per task, seed and camera shift, where the spec asks for {want}"
        for (n, want), names in short.items()
    ]
    if spec.evaluation.checkpoints:
        notes.append(f"the evaluations at checkpoints {_listed(spec.evaluation.checkpoints)} are not committed")
    if untrained := [f"`{n}` seed {s}" for n, seeds in found.items() for s, folder in seeds.items() if not (folder / TRAINING).is_file()]:
        notes.append(f"the training records ({TRAINING}: loss curves, step times) of {_listed(untrained)}")
    return ["Not in the records: " + "; ".join(notes) + ".", ""]


def _names(names: list[str]) -> str:
    return ", ".join(f"`{n}`" for n in names)


def _trial_groups(records: list[dict[str, Any]]) -> dict[tuple, list[dict[str, Any]]]:
    groups: dict[tuple, list] = {}
    for r in records:
        key = (r[SEED_FIELD], r["suite"], r["task_id"], r.get("camera_shift", "none"), tuple(r.get("withhold", ())))
        groups.setdefault(key, []).append(r)
    return groups


def _listed(values) -> str:
    return ", ".join(map(str, values))


def _rate(r: dict[str, Any] | None) -> str:
    return "-" if r is None else f"{r['successes']}/{r['trials']} ({r['rate']:.1%}) {interval(r['ci95'])}"


def _variant_table(experiment: RecordedExperiment, summaries: dict[str, dict[str, Any]]) -> list[str]:
    tasks = sorted({(t["suite"], t["task_id"]): t["task"] for s in summaries.values() for t in s["tasks"]}.items())
    head = ["variant", "seeds", "success [95% Wilson]", "over seeds (mean ± sd)", *(f"{s} task {t} ({task})" for (s, t), task in tasks)]
    lines = ["Success per variant, pooled over seeds and camera shifts:", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, summary in summaries.items():
        by_task = {(t["suite"], t["task_id"]): t for t in summary["tasks"]}
        spread = summary["seeds"]["spread"] if summary["seeds"] else {"seeds": 0}
        cells = [
            f"`{name}`",
            ", ".join(map(str, experiment.folders[name])),
            _rate(summary["all"]),
            seeds_cell(spread),
            *(_rate(by_task.get(t)) for t, _ in tasks),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


def _shift_table(shifts: list[str], by_shift: dict[str, dict[str, dict[str, Any]]]) -> list[str]:
    lines = [
        "Success per camera shift at evaluation, pooled over seeds and tasks:",
        "",
        "| variant | " + " | ".join(shifts) + " |",
        "|---|" + "---|" * len(shifts),
    ]
    for name, rows in by_shift.items():
        lines.append(f"| `{name}` | " + " | ".join(_rate(rows.get(s)) for s in shifts) + " |")
    return [*lines, ""]


def _compare(experiment: RecordedExperiment, c: Comparison) -> dict[str, Any]:
    """evaluation.compare over the trials that withheld nothing, folder s of a against folder s of b."""
    return compare(
        experiment.seed_folders(c.a, c.seeds), experiment.seed_folders(c.b, c.seeds), twins_only=c.twins_only, withheld_a=(), withheld_b=()
    )


def _comparison_table(c: Comparison, summary: dict[str, Any]) -> list[str]:
    lines = [
        f"### `{c.a}` against `{c.b}`",
        "",
        f"{c.about}; training seed(s) {_listed(c.seeds)}.",
        "",
        f"| | `{c.a}` | `{c.b}` | paired (k:m of n) | unpaired |",
        "|---|---|---|---|---|",
    ]
    seeds = summary["seeds"]["rows"] if summary["seeds"] else []
    sections = [("camera shift", summary["camera_shifts"]), ("", summary["tasks"]), ("", seeds), ("", [summary["all"]])]
    for prefix, rows in sections:
        for r in rows:
            name = f"{prefix} {r['name']}" if prefix else r["name"]
            lines.append(f"| {name} | {_rate(r['a'])} | {_rate(r['b'])} | {paired_cell(r['paired'])} | {difference_cell(r['unpaired'])} |")
    unmatched = summary["all"]["unmatched"]
    if any(unmatched):
        lines += [
            "",
            f"{unmatched[0]} trial(s) of `{c.a}` and {unmatched[1]} of `{c.b}` have no twin; they count only in the unpaired interval.",
        ]
    return [*lines, ""]


def _withheld_table(experiment: RecordedExperiment) -> list[str]:
    """Each withholding against the same policies on the same trials seen whole (paired)."""
    rows = []
    for name, seeds in experiment.folders.items():
        folders = list(seeds.values())
        conditions = [w for w in in_order(withheld(r) for r in read_seeds(folders).records) if w]
        for w in conditions:
            summary = compare(folders, folders, withheld_a=w, withheld_b=())
            rows.append(f"| `{name}` | {label(w)} | {_rate(summary['all']['a'])} | {paired_cell(summary['all']['paired'])} |")
    if not rows:
        return []
    return [
        "Success with cameras withheld (sent as a mid-grey image with the true K and pose), against the same policies on the same "
        "trials with nothing withheld:",
        "",
        "| variant | withheld | success [95% Wilson] | - nothing withheld, paired (k:m of n) |",
        "|---|---|---|---|",
        *rows,
        "",
    ]


def _evaluation_time_table(experiment: RecordedExperiment) -> list[str]:
    """Per evaluation: its trials, the clock time they ran, and where the trials' time went."""
    rows = []
    for name, seeds in experiment.folders.items():
        for seed, folder in seeds.items():
            t = wall_time(read_trials(folder).records)
            if t is None:
                continue
            shares = t["shares"]
            rows.append(
                f"| `{name}` | {seed} | {t['trials']} | {t['running_s'] / 60:.1f} min | {t['trial_s'] / t['trials']:.1f} s "
                f"| {_number(t['overlap'])} | {_share(shares, 'env_step')} | {_share(shares, 'request')} | {_share(shares, 'reset')} |"
            )
    if not rows:
        return []
    return [
        "Evaluation time, from the trial records (running: the clock time at least one trial ran, so a pause before a resumption "
        "is left out; busy clients: trial seconds per running second; the shares are of the trials' own seconds, on the machine "
        "that ran them, beside whatever else ran there):",
        "",
        "| variant | seed | trials | running | per trial (mean) | busy clients | simulator steps | policy requests | resets |",
        "|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
    ]


def _number(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def _share(shares: dict[str, float], part: str) -> str:
    return f"{shares[part]:.0%}" if part in shares else "-"


def _training_table(experiment: RecordedExperiment, figures: Path, doc_folder: Path) -> list[str]:
    """Per training run with its records: steps, step time, the final action loss; and the loss curves."""
    from trainer.metrics import read_metrics, run_summary

    runs = {
        name: {s: read_metrics(f / TRAINING) for s, f in seeds.items() if (f / TRAINING).is_file()}
        for name, seeds in experiment.folders.items()
    }
    rows = [(name, seed, run_summary(records)) for name, by_seed in runs.items() for seed, records in by_seed.items() if records]
    if not rows:
        return []
    lines = [
        "Training, from each run's logged steps (the step time is the median over the logged steps, on the machine that trained "
        "it, beside whatever else ran there; steps x median leaves out start-up, checkpoints and pauses):",
        "",
        "| variant | seed | steps | step time (median) | steps x median | action loss, mean over the last 10% of steps |",
        "|---|---|---|---|---|---|",
    ]
    for name, seed, r in rows:
        median = "-" if r["median_step_s"] is None else f"{r['median_step_s']:.3f} s"
        total = "-" if r["steps_times_median_s"] is None else f"{r['steps_times_median_s'] / 60:.1f} min"
        lines.append(f"| `{name}` | {seed} | {r['steps']} | {median} | {total} | {r['final_action_loss']:.4f} |")
    path = loss_figure(experiment.name, {n: list(by_seed.values()) for n, by_seed in runs.items()}, figures / f"{experiment.name}_loss.png")
    return [*lines, "", f"![{experiment.name}: training action loss]({path.relative_to(doc_folder).as_posix()})", ""]


def _figures(
    experiment: RecordedExperiment,
    summaries: dict[str, dict[str, Any]],
    by_shift: dict[str, dict[str, dict[str, Any]]],
    shifts: list[str],
    compared: list[tuple[Comparison, dict[str, Any]]],
    figures: Path,
    doc_folder: Path,
) -> list[str]:
    """The success bars and, at several camera shifts, success and the difference to the baseline against shift."""
    against = {c.a: s for c, s in compared if not c.twins_only}
    base = {c.a: c.b for c, _ in compared if not c.twins_only}
    variants = [
        {
            "name": name,
            "pooled": s["all"],
            "per_seed": s["seeds"]["per_seed"] if s["seeds"] else [s["all"]],
            "by_shift": by_shift[name],
            "baseline": base.get(name),
            "vs_baseline_by_shift": {r["name"]: r["unpaired"] for r in against[name]["camera_shifts"]} if name in against else {},
            "vs_baseline_paired_by_shift": {r["name"]: r["paired"] for r in against[name]["camera_shifts"]} if name in against else {},
        }
        for name, s in summaries.items()
    ]
    named = list(base.values())
    summary = {
        "experiment": experiment.name,
        "variants": variants,
        "camera_shifts": shifts,
        "baseline": "baseline" if "baseline" in named else (named[0] if named else None),
    }
    drawn = [("success per variant", ablation_figure(summary, figures / f"{experiment.name}_success.png"))]
    if (shift := camera_shift_figure(summary, figures / f"{experiment.name}_camera_shift.png")) is not None:
        drawn.append(("success against camera shift", shift))
    return [line for title, path in drawn for line in (f"![{experiment.name}: {title}]({path.relative_to(doc_folder).as_posix()})", "")]


def _starts(name: str, trials: dict[str, list[dict[str, Any]]], figures: Path, doc_folder: Path) -> list[str]:
    """Where the picked object started in the trials seen whole, by outcome, when the records say."""
    if not all(has_starts(rs) for rs in trials.values()):
        return []
    panels = {
        variant: {f"{suite} task {task_id}": points for (suite, task_id), points in starts(rs).items()} for variant, rs in trials.items()
    }
    path = starts_figure(name, panels, figures / f"{name}_starts.png")
    return [
        "Where the picked object started in each placement seen whole (the evaluation seed fixes trial k's placement, so a "
        "task's panels show the same points), green where every trial from it succeeded (one per training seed and camera "
        "shift), orange where some did, a grey cross where none did; the other objects, the basket among them, moved too:",
        "",
        f"![{name}: where the picked object started]({path.relative_to(doc_folder).as_posix()})",
        "",
    ]


def _scripted_section(name: str, lines: list[dict[str, Any]], records: Path) -> list[str]:
    from libero_sim.scripted_success import rates

    request = lines[0]["request"]
    placements = request["placements"]
    per_task = rates(lines[1:])
    wins, n = sum(w for w, _ in per_task.values()), sum(k for _, k in per_task.values())
    out = [
        f"## {name}",
        "",
        "The scripted pick-and-place policy (the recorder's), at the first attempt of each episode, "
        f"from `{records.as_posix()}/{name}/{RESULTS}` (`python -m libero_sim.scripted_success`): "
        f"{request['episodes_per_task']} episodes per task at recording seed {request['seed']}, "
        f"at most {request['max_steps']} steps, placements `{placements['name']}`{_rings(placements.get('bands'))}.",
        "",
        "| task | successes [95% Wilson] |",
        "|---|---|",
    ]
    out += [f"| {task} | {_rate(rate(w, k))} |" for task, (w, k) in per_task.items()]
    return [*out, f"| all | {_rate(rate(wins, n))} |", ""]


def _rings(bands: dict[str, Any] | None) -> str:
    """Placement rings in words: the default's, then each group of objects with the same ring."""
    if not bands:
        return ""

    def ring(b: dict[str, float]) -> str:
        return f"[{b['min_m']}, {b['max_m']}] m from the region's centre, yaw up to {b['yaw_deg']} degrees"

    groups: dict[str, list[str]] = {}
    for obj, b in bands.get("objects", {}).items():
        groups.setdefault(ring(b), []).append(obj)
    return f" (every object {ring(bands['default'])}" + "".join(f"; {', '.join(objs)}: {r}" for r, objs in groups.items()) + ")"
