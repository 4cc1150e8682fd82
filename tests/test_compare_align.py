"""`compare` and `align` (teacher vs ground-truth diagnostics) on a ground-truth cache of the
analytic scene and caches derived from it with numpy, plus a random-init pi3x cache."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zarr
from matplotlib.image import imread
from support.builds import build_cache
from support.cli import run_cli

from cache_schemas.camera import ImageTransform
from cache_schemas.checksums import record_checksums
from cache_schemas.errors import CacheError
from cache_schemas.format import ATTRS_KEY, LOCK_FILE, Cache, open_cache
from diagnostics.align import align_cache
from diagnostics.compare import compare_caches, format_comparison

LOG_Z, CONF = 2, 3
FLAT_MAP = (5, 0)  # frame, camera whose teacher depth is made constant: SI error undefined
NO_OVERLAP = (3, 1)  # frame, camera whose teacher view is made invalid: nothing gated in both


@pytest.fixture(scope="module")
def dataset(synthetic_dataset):
    return synthetic_dataset(ImageTransform.ROT180)


@pytest.fixture(scope="module")
def gt_path(dataset, tmp_path_factory) -> Path:
    root, profile = dataset
    out = tmp_path_factory.mktemp("gt") / "cache"
    build_cache(root, out, profile)
    return out


@pytest.fixture(scope="module")
def derive(gt_path, tmp_path_factory) -> Callable[[str, Callable[[Cache], None]], Path]:
    """A copy of the ground-truth cache, edited in place through zarr by `edit`."""

    def make(name: str, edit: Callable[[Cache], None]) -> Path:
        out = tmp_path_factory.mktemp(name) / "cache"
        shutil.copytree(gt_path, out, ignore=shutil.ignore_patterns(LOCK_FILE))
        cache = open_cache(out, mode="r+")
        edit(cache)
        for shard in range(cache.num_shards):  # edits through zarr: record the new chunks' checksums, as a writer does
            record_checksums(cache, shard)
        return out

    return make


def _distort(cache: Cache) -> None:
    """A non-metric, noisy, partly gated teacher whose scale drifts over the frames."""
    targets = cache.array("targets")[:].astype(np.float32)
    rng = np.random.default_rng(0)
    rows = np.arange(cache.num_frames)[:, None, None, None]
    targets[:, :, LOG_Z] = 0.7 * targets[:, :, LOG_Z] + 0.25 + 0.05 * rows + rng.normal(0, 0.02, targets[:, :, LOG_Z].shape)
    targets[:, 0, CONF, :40] = -10.0  # a band the teacher does not trust, where GT is valid
    targets[:, 1, CONF] = 10.0  # the teacher trusts pixels the ground truth gates off
    targets[:, 1, CONF, :, :30] = -2.0  # just above the gate: sigmoid 0.119 > tau 0.1
    targets[:, 1, CONF, :, 30:60] = -2.4  # just below: sigmoid 0.083
    targets[FLAT_MAP[0], FLAT_MAP[1], LOG_Z] = 0.5
    cache.array("targets")[:] = targets.astype(np.float16)
    valid = cache.array("valid")[:]
    valid[NO_OVERLAP] = False
    cache.array("valid")[:] = valid


def _times_3(cache: Cache) -> None:
    targets = cache.array("targets")[:]
    targets[:, :, LOG_Z] = (targets[:, :, LOG_Z].astype(np.float32) + np.log(3.0)).astype(np.float16)
    cache.array("targets")[:] = targets


def _edit_attrs(change: Callable[[dict], None]) -> Callable[[Cache], None]:
    def edit(cache: Cache) -> None:
        attrs = dict(cache.attrs)
        change(attrs)
        cache.group.attrs[ATTRS_KEY] = attrs

    return edit


@pytest.fixture(scope="module")
def distorted(derive) -> Path:
    return derive("distorted", _distort)


@pytest.fixture(scope="module")
def times_3(derive) -> Path:
    return derive("times3", _times_3)


def expected_numbers(teacher: Path, gt: Path, tau: float = 0.1) -> dict[str, np.ndarray]:
    """The definitions of diagnostics/compare.py, on whole arrays read straight through zarr."""

    def load(path: Path) -> tuple[np.ndarray, np.ndarray]:
        group = zarr.open_group(str(path), mode="r")
        t = group["targets"][:].astype(np.float64)
        gate = (1 / (1 + np.exp(-t[:, :, CONF])) > tau) & group["valid"][:][:, :, None, None]
        return t[:, :, LOG_Z], gate

    (tz, tg), (gz, gg) = load(teacher), load(gt)
    joint = tg & gg
    n, v = joint.shape[:2]
    ratio, si = np.full((n, v), np.nan), np.full((n, v), np.nan)
    for i in range(n):
        for c in range(v):
            m = joint[i, c]
            if not m.any():
                continue
            a, b = tz[i, c][m], gz[i, c][m]
            ratio[i, c] = np.log(np.median(np.exp(a))) - np.log(np.median(np.exp(b)))
            mad_a, mad_b = np.median(np.abs(a - np.median(a))), np.median(np.abs(b - np.median(b)))
            if mad_a > 0 and mad_b > 0:
                si[i, c] = np.sqrt(np.mean(((a - np.median(a)) / mad_a - (b - np.median(b)) / mad_b) ** 2))
    with np.errstate(invalid="ignore"):
        score = np.nanmean(np.abs(ratio), axis=1)
    return {"ratio": ratio, "si": si, "score": score, "pass": np.stack([tg.mean((0, 2, 3)), gg.mean((0, 2, 3)), joint.mean((0, 2, 3))])}


def _table(report: dict, key: str) -> np.ndarray:
    """Per-frame values of the report, back in row order, None as NaN."""
    rows = {f["index"]: [np.nan if x is None else x for x in f[key].values()] for f in report["frames"]}
    return np.array([rows[i] for i in sorted(rows)])


def test_compare_equals_an_independent_numpy_computation(distorted, gt_path):
    report = compare_caches(open_cache(distorted), open_cache(gt_path))
    want = expected_numbers(distorted, gt_path)
    np.testing.assert_allclose(_table(report, "log_ratio"), want["ratio"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(_table(report, "si_error"), want["si"], rtol=1e-9, atol=1e-12)
    assert [f["index"] for f in report["frames"]] == list(np.argsort(-want["score"], kind="stable"))
    for c, cam in enumerate(report["cameras"]):
        rates = report["per_camera"][cam]["gate_pass_rate"]
        np.testing.assert_allclose([rates["teacher"], rates["gt"], rates["both"]], want["pass"][:, c], rtol=1e-12)
    # The edge cases are present, so the comparison above covered them.
    assert np.isnan(want["ratio"][NO_OVERLAP]) and np.isnan(want["si"][FLAT_MAP]) and np.isfinite(want["ratio"][FLAT_MAP])
    assert report["per_camera"]["side"]["maps_without_joint_pixels"] == 1


def test_compare_max_frames_samples_evenly(distorted, gt_path):
    report = compare_caches(open_cache(distorted), open_cache(gt_path), max_frames=4)
    assert sorted(f["index"] for f in report["frames"]) == [0, 4, 7, 11]
    assert report["frames_compared"] == 4


def test_compare_writes_report_json_and_png_plots(distorted, gt_path, tmp_path):
    report = compare_caches(open_cache(distorted), open_cache(gt_path), out_dir=tmp_path)
    worst = report["frames"][0]["index"]
    assert report["plot_frame"] == worst
    assert report["plots"] == ["log_ratio_hist.png", f"frame_{worst:06d}.png"]
    assert json.loads((tmp_path / "report.json").read_text()) == report
    for name in report["plots"]:
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        image = imread(tmp_path / name)
        assert image.shape[0] > 200 and image.shape[1] > 400 and image.std() > 0.05  # not blank
    chosen = compare_caches(open_cache(distorted), open_cache(gt_path), frame=2, out_dir=tmp_path / "chosen")
    assert (tmp_path / "chosen" / "frame_000002.png").is_file() and chosen["plot_frame"] == 2
    lines = format_comparison(report).splitlines()
    worst_header = next(i for i, line in enumerate(lines) if line.startswith("worst"))
    assert lines[worst_header + 1].split()[0] == str(worst)
    assert "  1 frames with no pixel gated in both" in lines


def test_depth_times_3_compares_as_log_3_and_aligns_back_to_the_ground_truth(times_3, gt_path, tmp_path):
    gt = open_cache(gt_path)
    report = compare_caches(open_cache(times_3), gt)
    np.testing.assert_allclose(_table(report, "log_ratio"), np.log(3.0), atol=2e-3)
    assert np.nanmax(_table(report, "si_error")) < 0.02
    aligned = open_cache(align_cache(open_cache(times_3), gt, tmp_path / "aligned"))
    got, want = aligned.array("targets")[:], gt.array("targets")[:]
    # float16 spacing is 2^-9 for |log z| in [2, 4): two roundings and the median's own rounding.
    np.testing.assert_allclose(got[:, :, LOG_Z].astype(np.float32), want[:, :, LOG_Z].astype(np.float32), atol=3e-3)
    assert np.abs(got[:, :, LOG_Z].astype(np.float32) - want[:, :, LOG_Z]).mean() < 5e-4
    np.testing.assert_array_equal(got[:, :, [0, 1, 3]], want[:, :, [0, 1, 3]])
    provenance = aligned.attrs["aligned_to"]
    assert provenance["gt"]["path"] == str(gt_path.resolve()) and provenance["method"] == "per-frame-camera median log-ratio"
    assert provenance["no_overlap_shift"] == 0.0
    assert aligned.attrs["teacher"] == gt.attrs["teacher"] and aligned.is_complete()


def test_aligning_a_cache_to_itself_changes_nothing(gt_path, tmp_path):
    gt = open_cache(gt_path)
    aligned = open_cache(align_cache(gt, gt, tmp_path / "self"))
    for name in ("targets", "K", "c2w", "valid", "episode_index", "frame_index", "rgb"):
        assert aligned.array(name)[:].tobytes() == gt.array(name)[:].tobytes(), name
    # The seal key is a hash of what a cache is made from, which for the aligned one includes aligned_to.
    assert {k: v for k, v in aligned.attrs.items() if k not in ("created_at", "aligned_to", "seal_key")} == {
        k: v for k, v in gt.attrs.items() if k not in ("created_at", "seal_key")
    }


def test_align_leaves_maps_without_joint_pixels_unshifted(distorted, gt_path, tmp_path):
    aligned = open_cache(align_cache(open_cache(distorted), open_cache(gt_path), tmp_path / "aligned"))
    frame, cam = NO_OVERLAP
    before = open_cache(distorted).array("targets")[frame, cam]
    assert aligned.array("targets")[frame, cam].tobytes() == before.tobytes()
    report = compare_caches(aligned, open_cache(gt_path))
    assert np.nanmax(np.abs(_table(report, "log_ratio"))) < 2e-3  # every other map now has GT's median depth


def test_align_refuses_an_existing_output(gt_path, tmp_path):
    (tmp_path / "taken").mkdir()
    with pytest.raises(CacheError, match="already exists"):
        align_cache(open_cache(gt_path), open_cache(gt_path), tmp_path / "taken")


def _other_fingerprint(attrs: dict) -> None:
    attrs["dataset"] = {**attrs["dataset"], "fingerprint": "0" * 64}


def _other_cameras(attrs: dict) -> None:
    attrs["cameras"] = ["front", "wrist"]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (_edit_attrs(_other_fingerprint), "different datasets"),
        (_edit_attrs(_other_cameras), "cameras"),
    ],
    ids=["other-dataset", "other-cameras"],
)
def test_mismatched_caches_are_refused(derive, gt_path, tmp_path, edit, message):
    other = open_cache(derive("mismatch", edit))
    gt = open_cache(gt_path)
    for run in (lambda: compare_caches(other, gt), lambda: align_cache(other, gt, tmp_path / "aligned")):
        with pytest.raises(CacheError, match=message) as err:
            run()
        assert "\n" not in str(err.value)
    assert not (tmp_path / "aligned").exists()


def test_an_incomplete_cache_is_refused(derive, gt_path):
    def undo_shard(cache: Cache) -> None:
        cache.array("shard_done")[1] = 0

    partial = open_cache(derive("partial", undo_shard), require_complete=False)
    with pytest.raises(CacheError, match="incomplete"):
        compare_caches(partial, open_cache(gt_path))


@pytest.mark.slow
def test_a_random_init_pi3x_cache_compares_with_finite_numbers(dataset, gt_path, tmp_path):
    root, profile = dataset
    pi3x = tmp_path / "pi3x"
    build_cache(root, pi3x, profile, teacher="pi3x", teacher_options={"random_init": True, "teacher_size": "tiny"})
    report = compare_caches(open_cache(pi3x), open_cache(gt_path), out_dir=tmp_path / "report")
    assert np.isfinite(_table(report, "log_ratio")).all() and np.isfinite(_table(report, "si_error")).all()
    assert report["teacher"]["random_init"] and "RANDOM-INIT" in format_comparison(report)
    assert all((tmp_path / "report" / name).is_file() for name in report["plots"])


def test_compare_and_align_from_the_command_line(times_3, gt_path, tmp_path):
    from click.testing import CliRunner

    from pipeline.cli import main

    runner = CliRunner()
    result = runner.invoke(main, ["compare", str(times_3), str(gt_path), "--out", str(tmp_path / "report"), "--json", "--quiet"])
    assert result.exit_code == 0, result.stderr
    assert (tmp_path / "report" / "report.json").is_file()
    result = runner.invoke(main, ["align", str(times_3), "--to", str(gt_path), "--out", str(tmp_path / "aligned"), "--quiet"])
    assert result.exit_code == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == str(tmp_path / "aligned")
    aligned, gt = open_cache(tmp_path / "aligned"), open_cache(gt_path)
    np.testing.assert_allclose(
        aligned.array("targets")[:, :, 2].astype(np.float32), gt.array("targets")[:, :, 2].astype(np.float32), atol=3e-3
    )
    result = runner.invoke(main, ["align", str(times_3), "--to", str(gt_path), "--out", str(tmp_path / "aligned"), "--quiet"])
    assert result.exit_code == 1 and result.stderr.startswith("error: ")


# ---- several teachers side by side (diagnostics/teacher_table.py) ----


def _scale_per_camera(cache: Cache) -> None:
    """Each view right up to its own scale: camera 0 twice as far, camera 1 exact."""
    targets = cache.array("targets")[:]
    targets[:, 0, LOG_Z] = (targets[:, 0, LOG_Z].astype(np.float32) + np.log(2.0)).astype(np.float16)
    cache.array("targets")[:] = targets


@pytest.fixture(scope="module")
def scaled_per_camera(derive) -> Path:
    return derive("scaled_per_camera", _scale_per_camera)


def test_map_scores_follow_their_definitions():
    from diagnostics.teacher_table import map_scores

    gt = np.log(np.array([1.0, 2.0, 4.0, 8.0]))
    exact_up_to_scale = map_scores(gt + np.log(3.0), gt)
    assert exact_up_to_scale.si_log == pytest.approx(0.0, abs=1e-9)
    assert exact_up_to_scale.abs_rel == pytest.approx(0.0, abs=1e-12) and exact_up_to_scale.delta1 == 1.0
    squared = map_scores(2 * gt, gt)  # d = log z_gt, so the SI log error is its standard deviation
    assert squared.si_log == pytest.approx(np.std(gt))
    # Medians of z and z^2 are 3 and 10, so z' = 0.3 z^2 and |z' - z| / z = |0.3 z - 1|; only z = 4
    # (z' = 4.8) is within a factor 1.25.
    z = np.array([1.0, 2.0, 4.0, 8.0])
    assert squared.abs_rel == pytest.approx(np.mean(np.abs(0.3 * z - 1)))
    assert squared.delta1 == 0.25
    assert map_scores(np.zeros(0), np.zeros(0)) is None


def test_teachers_side_by_side(gt_path, times_3, distorted, scaled_per_camera, tmp_path):
    from diagnostics.teacher_table import compare_teachers, format_teachers

    gt = open_cache(gt_path)
    report = compare_teachers([open_cache(times_3), open_cache(distorted), open_cache(scaled_per_camera)], gt, out_dir=tmp_path)
    exact, noisy, per_camera = report["teachers"]
    for cam in gt.cameras:
        e = exact["per_camera"][cam]
        assert e["si_log"] < 2e-3 and e["abs_rel"] < 2e-3 and e["delta1"] == 1.0  # float16 rounding only
        assert noisy["per_camera"][cam]["si_log"] > 0.05 and noisy["per_camera"][cam]["abs_rel"] > 10 * e["abs_rel"]
        # Right up to scale in each view: per-map scores are perfect...
        assert per_camera["per_camera"][cam]["abs_rel"] < 2e-3
        # ...but one scale per frame puts the views' points apart, and the cross-view check sees it.
        assert e["cross_view_agree"] > 0.6
        assert per_camera["per_camera"][cam]["cross_view_agree"] < 0.1
    passed = expected_numbers(times_3, gt_path)["pass"][0]  # the teacher's own gate, per camera
    assert [exact["per_camera"][cam]["gate_rate"] for cam in gt.cameras] == pytest.approx(passed)
    assert exact["frames_per_s"] > 0  # the ground truth's build was timed; its copies carry the record
    text = format_teachers(report)
    assert all(cam in text for cam in gt.cameras) and "SI log" in text
    assert set(report["files"]) >= {"teachers.json", f"teachers_{gt.cameras[0]}.md"}
    assert all((tmp_path / name).is_file() for name in report["files"])
    png = next(name for name in report["files"] if name.endswith(".png"))
    assert imread(tmp_path / png).shape[1] > imread(tmp_path / png).shape[0]  # GT and 3 teachers side by side


@pytest.mark.slow
def test_compare_with_several_teachers_from_the_command_line(gt_path, times_3, distorted, tmp_path):
    result = run_cli("compare", str(times_3), str(distorted), str(gt_path), "--out", str(tmp_path / "report"), "--json", "--quiet")
    report = json.loads(result.stdout)
    assert result.returncode == 0 and report["detail"] is None and len(report["teachers"]["teachers"]) == 2
    assert (tmp_path / "report" / "teachers.json").is_file()
    lone = run_cli("compare", str(gt_path), "--out", str(tmp_path / "lone"), check=False)
    assert lone.returncode != 0 and lone.stderr.startswith("error: ") and "at least one teacher cache" in lone.stderr
