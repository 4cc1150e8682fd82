"""What a cache holds and how trustworthy it is (`g3vla-cache audit`).

Statistics are computed on at most `max_frames` frames spread evenly over the cache, read one frame
at a time, so auditing a 273k-frame cache takes the same memory as a small one.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cache_schemas.format import Cache
from cache_schemas.gate import gate_mask
from cache_schemas.rows import CacheRows
from diagnostics.consistency import Agreement, cross_view_agreement
from diagnostics.sampling import spread_rows

_PERCENTILES = (1, 5, 50, 95, 99)
_AGREEMENT_FRAMES = 16


def audit_cache(cache: Cache, tau: float | None = None, max_frames: int = 256) -> dict[str, Any]:
    a = cache.attrs
    tau = float(a["gate_tau"] if tau is None else tau)
    done = cache.done_mask()
    rows = _sample_rows(cache, done, max_frames)
    report: dict[str, Any] = {
        "path": str(cache.path),
        "frames": cache.num_frames,
        "episodes": a["dataset"]["num_episodes"],
        "cameras": cache.cameras,
        "teacher": a["teacher"],
        "random_init_teacher": bool(a["teacher"].get("random_init")),
        "dataset": {k: a["dataset"][k] for k in ("repo_id", "root", "fingerprint")},
        "shards_done": int(done.sum()),
        "shards": cache.num_shards,
        "complete": bool(done.all()),
        "tau": tau,
        "frames_sampled": len(rows),
        "per_camera": {},
    }
    if not len(rows):
        return report
    targets = CacheRows(cache.path / "targets")  # checks every chunk it reads (cache_schemas/rows.py)
    K = cache.array("K").oindex[rows]
    c2w = cache.array("c2w").oindex[rows]
    valid = cache.array("valid").oindex[rows]
    log_z = {c: [] for c in cache.cameras}
    passed = np.zeros(len(cache.cameras))
    counted = np.zeros(len(cache.cameras))
    depth_is_metric = a["conventions"]["depth_kind"] == "planar_z_metres"
    pairs = [(i, j) for i in range(len(cache.cameras)) for j in range(len(cache.cameras)) if i != j]
    agreements: dict[tuple[int, int], list[Agreement]] = {p: [] for p in pairs}
    for k, r in enumerate(rows):
        t = targets.read([int(r)])[0].astype(np.float32)  # (V, 4, H, W)
        gate = gate_mask(t[:, 3], tau) & valid[k][:, None, None]
        for v, cam in enumerate(cache.cameras):
            counted[v] += gate[v].size
            passed[v] += gate[v].sum()
            log_z[cam].append(t[v, 2][gate[v]])
        # Cross-view agreement needs metric depth (rule 5); on a subsample, it is the costly part.
        if depth_is_metric and k % max(1, len(rows) // _AGREEMENT_FRAMES) == 0:
            for i, j in pairs:
                agreements[(i, j)].append(cross_view_agreement(t[i], gate[i], c2w[k, i], t[j], gate[j], K[k, j], c2w[k, j]))
    report["cross_view"] = {
        f"{cache.cameras[i]}->{cache.cameras[j]}": {
            "frames": len(found),
            "agree": float(np.mean([x.agree for x in found])),
            "nearer": float(np.mean([x.nearer for x in found])),
            "consistent_frames": float(np.mean([x.consistent for x in found])),
        }
        for (i, j), found in agreements.items()
        if found
    }
    for v, cam in enumerate(cache.cameras):
        z = np.concatenate(log_z[cam]) if log_z[cam] else np.zeros(0)
        centres = c2w[:, v, :3, 3]
        entry = {
            "valid_views": float(valid[:, v].mean()),
            "gate_pass_rate": float(passed[v] / counted[v]),
            "log_z_percentiles": _percentiles(z),
            "K": {
                name: {"min": float(vals.min()), "max": float(vals.max())}
                for name, vals in (("fx", K[:, v, 0, 0]), ("fy", K[:, v, 1, 1]), ("cx", K[:, v, 0, 2]), ("cy", K[:, v, 1, 2]))
            },
            "pose": {
                "centre_min": centres.min(0).round(4).tolist(),
                "centre_max": centres.max(0).round(4).tolist(),
                "det_R": sorted({int(np.sign(d)) for d in np.linalg.det(c2w[:, v, :3, :3])}),
                "handedness": a["conventions"]["cameras"][cam]["handedness"],
            },
        }
        if depth_is_metric:
            entry["depth_m_percentiles"] = _percentiles(np.exp(z))
        report["per_camera"][cam] = entry
    return report


def _sample_rows(cache: Cache, done: np.ndarray, max_frames: int) -> np.ndarray:
    rows = np.concatenate([np.arange(*cache.shard_bounds(s)) for s in np.flatnonzero(done)]) if done.any() else np.zeros(0, int)
    return spread_rows(rows, max_frames)


def _percentiles(x: np.ndarray) -> dict[str, float] | None:
    if x.size == 0:
        return None
    return {f"p{p}": float(v) for p, v in zip(_PERCENTILES, np.percentile(x, _PERCENTILES), strict=True)}


def format_report(report: dict[str, Any]) -> str:
    lines = [
        f"cache      {report['path']}",
        f"frames     {report['frames']} in {report['episodes']} episodes; cameras {', '.join(report['cameras'])}",
        f"teacher    {report['teacher']['name']} v{report['teacher']['version']}"
        + (f" (checkpoint sha256 {report['teacher']['checkpoint_sha256'][:12]})" if report["teacher"].get("checkpoint_sha256") else ""),
        f"complete   {'yes' if report['complete'] else 'NO'} ({report['shards_done']}/{report['shards']} shards done)",
    ]
    if report["random_init_teacher"]:
        lines.append("WARNING    RANDOM-INIT TEACHER: these targets come from random weights, not a trained model; do not train on them")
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
        lines.append(f"  K       fx {k['fx']['min']:.2f}..{k['fx']['max']:.2f}  fy {k['fy']['min']:.2f}..{k['fy']['max']:.2f}  cx {k['cx']['min']:.2f}..{k['cx']['max']:.2f}  cy {k['cy']['min']:.2f}..{k['cy']['max']:.2f}")
        p = e["pose"]
        lines.append(f"  pose    centre {p['centre_min']} .. {p['centre_max']}  det R {p['det_R']}  handedness {p['handedness']:+d}")
    for pair, e in report.get("cross_view", {}).items():
        lines.append(
            f"cross-view {pair}: {100 * e['agree']:.1f}% of points agree within 2%, {100 * e['nearer']:.2f}% in free space; "
            f"{100 * e['consistent_frames']:.0f}% of {e['frames']} frames consistent"
        )
    return "\n".join(lines)
