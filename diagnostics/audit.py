"""What a cache holds and how trustworthy it is (`g3vla-cache audit`).

Statistics are computed on at most `max_frames` frames spread evenly over the cache, read one frame
at a time, so auditing a 273k-frame cache takes the same memory as a small one. The report says
which arrays it read (of those frames) and which it did not: "complete" means every shard is
marked done, not that every byte is sound, which is `g3vla-cache verify`'s to say.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from cache_schemas.format import CONF_LOGIT, LOG_Z, Cache
from cache_schemas.gate import gate_mask
from cache_schemas.licences import is_non_commercial
from cache_schemas.rows import CacheRows
from diagnostics.consistency import Agreement, cross_view_agreement
from diagnostics.sampling import spread_rows

_PERCENTILES = (1, 5, 50, 95, 99)
READ = ("targets", "K", "c2w", "valid")  # what the statistics read, of the sampled frames only
_AGREEMENT_FRAMES = 16


def audit_cache(cache: Cache, tau: float | None = None, max_frames: int = 256) -> dict[str, Any]:
    """The report: what the cache says of itself, then statistics of sampled frames per camera and,
    for metric depth, the cross-view agreement of camera pairs."""
    tau = float(cache.attrs["gate_tau"] if tau is None else tau)
    done = cache.done_mask()
    rows = _sample_rows(cache, done, max_frames)
    report = _summary(cache, done, tau, len(rows))
    if not len(rows):
        return report
    stats = _frame_statistics(cache, rows, tau)
    report["cross_view"] = {
        f"{cache.cameras[i]}->{cache.cameras[j]}": {
            "frames": len(found),
            "agree": float(np.mean([x.agree for x in found])),
            "nearer": float(np.mean([x.nearer for x in found])),
            "consistent_frames": float(np.mean([x.consistent for x in found])),
        }
        for (i, j), found in stats.agreements.items()
        if found
    }
    report["per_camera"] = {cam: _camera_entry(cache, stats, v) for v, cam in enumerate(cache.cameras)}
    return report


def _summary(cache: Cache, done: np.ndarray, tau: float, sampled: int) -> dict[str, Any]:
    a = cache.attrs
    return {
        "path": str(cache.path),
        "frames": cache.num_frames,
        "episodes": a["dataset"]["num_episodes"],
        "cameras": cache.cameras,
        "teacher": a["teacher"],
        "random_init_teacher": bool(a["teacher"].get("random_init")),
        "non_commercial_teacher": is_non_commercial(a["teacher"].get("licence")),
        "dataset": {k: a["dataset"][k] for k in ("repo_id", "root", "fingerprint")},
        "profile": _provenance(a["dataset"]["profile"]),
        "shards_done": int(done.sum()),
        "shards": cache.num_shards,
        "complete": bool(done.all()),  # every shard marked done; its bytes are verify's to check
        "arrays_read": ["shard_done", *(READ if sampled else ())],
        "arrays_not_read": sorted(set(cache.group.array_keys()) - {"shard_done", *(READ if sampled else ())}),
        "tau": tau,
        "frames_sampled": sampled,
        "per_camera": {},
    }


@dataclass
class _Statistics:
    """What the sampled frames give: per camera gated log z and gate counts, the calibration of
    the sampled rows, and per camera pair the cross-view agreements."""

    K: np.ndarray
    c2w: np.ndarray
    valid: np.ndarray
    log_z: list[list[np.ndarray]]
    passed: np.ndarray
    counted: np.ndarray
    agreements: dict[tuple[int, int], list[Agreement]]


def _frame_statistics(cache: Cache, rows: np.ndarray, tau: float) -> _Statistics:
    v = len(cache.cameras)
    pairs = [(i, j) for i in range(v) for j in range(v) if i != j]
    stats = _Statistics(
        K=cache.array("K").oindex[rows],
        c2w=cache.array("c2w").oindex[rows],
        valid=cache.array("valid").oindex[rows],
        log_z=[[] for _ in range(v)],
        passed=np.zeros(v),
        counted=np.zeros(v),
        agreements={p: [] for p in pairs},
    )
    targets = CacheRows(cache.path / "targets")  # checks every chunk it reads (cache_schemas/rows.py)
    for k, r in enumerate(rows):
        t = targets.read([int(r)])[0].astype(np.float32)  # (V, 4, H, W)
        gate = gate_mask(t[:, CONF_LOGIT], tau) & stats.valid[k][:, None, None]
        for c in range(v):
            stats.counted[c] += gate[c].size
            stats.passed[c] += gate[c].sum()
            stats.log_z[c].append(t[c, LOG_Z][gate[c]])
        # Cross-view agreement needs metric depth (rule 5); on a subsample, it is the costly part.
        if cache.depth_is_metric and k % max(1, len(rows) // _AGREEMENT_FRAMES) == 0:
            for i, j in pairs:
                stats.agreements[(i, j)].append(
                    cross_view_agreement(t[i], gate[i], stats.c2w[k, i], t[j], gate[j], stats.K[k, j], stats.c2w[k, j])
                )
    return stats


def _camera_entry(cache: Cache, stats: _Statistics, v: int) -> dict[str, Any]:
    z = np.concatenate(stats.log_z[v]) if stats.log_z[v] else np.zeros(0)
    K, c2w = stats.K[:, v], stats.c2w[:, v]
    centres = c2w[:, :3, 3]
    entry = {
        "valid_views": float(stats.valid[:, v].mean()),
        "gate_pass_rate": float(stats.passed[v] / stats.counted[v]),
        "log_z_percentiles": _percentiles(z),
        "K": {
            name: {"min": float(vals.min()), "max": float(vals.max())}
            for name, vals in (("fx", K[:, 0, 0]), ("fy", K[:, 1, 1]), ("cx", K[:, 0, 2]), ("cy", K[:, 1, 2]))
        },
        "pose": {
            "centre_min": centres.min(0).round(4).tolist(),
            "centre_max": centres.max(0).round(4).tolist(),
            "det_R": sorted({int(np.sign(d)) for d in np.linalg.det(c2w[:, :3, :3])}),
            "handedness": cache.attrs["conventions"]["cameras"][cache.cameras[v]]["handedness"],
        },
    }
    if cache.depth_is_metric:
        entry["depth_m_percentiles"] = _percentiles(np.exp(z))
    return entry


def _provenance(profile: dict[str, Any]) -> dict[str, Any]:
    """Where the calibration came from: the profile (name, version, file hash) and, per camera, its
    source and calibration table (name, hash)."""
    cameras = {}
    for cam in profile["cameras"]:
        detail = cam.get("per_task") or cam.get("hand_eye") or {}
        entry = {"calibration": cam["calibration"], "table": detail.get("table"), "table_sha256": detail.get("table_sha256")}
        if cam.get("hand_eye"):
            he = cam["hand_eye"]
            entry["state"] = f"{he['state_key']} position {he['position']} axis-angle {he['axis_angle']}"
        cameras[cam["name"]] = entry
    return {k: profile.get(k) for k in ("name", "version", "origin", "sha256")} | {"cameras": cameras}


def _sample_rows(cache: Cache, done: np.ndarray, max_frames: int) -> np.ndarray:
    rows = np.concatenate([np.arange(*cache.shard_bounds(s)) for s in np.flatnonzero(done)]) if done.any() else np.zeros(0, int)
    return spread_rows(rows, max_frames)


def _percentiles(x: np.ndarray) -> dict[str, float] | None:
    if x.size == 0:
        return None
    return {f"p{p}": float(v) for p, v in zip(_PERCENTILES, np.percentile(x, _PERCENTILES), strict=True)}


def _format_profile(p: dict[str, Any]) -> str:
    version = f" v{p['version']}" if p.get("version") is not None else ""
    digest = f", sha256 {p['sha256'][:12]}" if p.get("sha256") else ""
    return f"profile    {p['name']}{version} ({p.get('origin') or 'origin not recorded'}{digest})"


def format_report(report: dict[str, Any]) -> str:
    lines = [
        f"cache      {report['path']}",
        f"frames     {report['frames']} in {report['episodes']} episodes; cameras {', '.join(report['cameras'])}",
        f"teacher    {report['teacher']['name']} v{report['teacher']['version']}"
        + (f" (checkpoint sha256 {report['teacher']['checkpoint_sha256'][:12]})" if report["teacher"].get("checkpoint_sha256") else ""),
        f"complete   {'yes' if report['complete'] else 'NO'} ({report['shards_done']}/{report['shards']} shards marked done)",
        f"read       {', '.join(report['arrays_read'])} (of the sampled frames); not read: {', '.join(report['arrays_not_read'])} "
        f"(g3vla-cache verify reads every byte)",
        _format_profile(report["profile"]),
    ]
    for cam, e in report["profile"]["cameras"].items():
        lines.append(
            f"  [{cam}] calibration {e['calibration']}"
            + (f" from table {e['table']} (sha256 {e['table_sha256'][:12]})" if e.get("table") else "")
            + (f"; {e['state']}" if e.get("state") else "")
        )
    if report["random_init_teacher"]:
        lines.append("WARNING    RANDOM-INIT TEACHER: these targets come from random weights, not a trained model; do not train on them")
    if report["non_commercial_teacher"]:
        lines.append(
            f"WARNING    NON-COMMERCIAL WEIGHTS: the teacher's weights are {report['teacher']['licence']}"
            f"{' (' + report['teacher']['repo_id'] + ')' if report['teacher'].get('repo_id') else ''}; "
            "a policy trained on these targets may not be usable commercially"
        )
    lines.append(f"sampled    {report['frames_sampled']} frames; gate tau = {report['tau']}")
    for cam, e in report["per_camera"].items():
        lz = e["log_z_percentiles"]
        lines.append(f"[{cam}] gate pass {100 * e['gate_pass_rate']:.1f}%  valid views {100 * e['valid_views']:.0f}%")
        if lz:
            lines.append(f"  log z   p1 {lz['p1']:.3f}  p50 {lz['p50']:.3f}  p99 {lz['p99']:.3f}")
        if e.get("depth_m_percentiles"):
            d = e["depth_m_percentiles"]
            lines.append(f"  depth m p1 {d['p1']:.3f}  p50 {d['p50']:.3f}  p99 {d['p99']:.3f}")
        k = e["K"]
        lines.append(
            f"  K       fx {k['fx']['min']:.2f}..{k['fx']['max']:.2f}  fy {k['fy']['min']:.2f}..{k['fy']['max']:.2f}  "
            f"cx {k['cx']['min']:.2f}..{k['cx']['max']:.2f}  cy {k['cy']['min']:.2f}..{k['cy']['max']:.2f}"
        )
        p = e["pose"]
        lines.append(f"  pose    centre {p['centre_min']} .. {p['centre_max']}  det R {p['det_R']}  handedness {p['handedness']:+d}")
    for pair, e in report.get("cross_view", {}).items():
        lines.append(
            f"cross-view {pair}: {100 * e['agree']:.1f}% of points agree within 2%, {100 * e['nearer']:.2f}% in free space; "
            f"{100 * e['consistent_frames']:.0f}% of {e['frames']} frames consistent"
        )
    return "\n".join(lines)
