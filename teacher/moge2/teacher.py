"""The MoGe-2 teacher: stored-convention frames -> MoGe-2's metric geometry, one view at a time.

It computes what upstream's `MoGeModel.infer(image, fov_x=..., force_projection=True,
apply_mask=False, num_tokens=N)` returns (moge/model/v2.py), in float32 on the CPU:

- the network runs at its token grid (the image resized, antialiased, to ~num_tokens patches of
  14 px with the aspect ratio kept) and its maps are resized (bilinear) back to the input's H x W;
- the focal length is the frame's own: fov_x = 2 atan(W / (2 fx)) from K, so only the depth shift
  is solved (per image, over the pixels whose mask is > 0.5, geometry.py);
- the depth map is projected through MoGe's camera (force_projection) and scaled by the metric
  scale head.

Targets, in the cache's channel order: ray_x, ray_y = x / z and y / z of those points, log_z = log
of the (metric) depth, and conf_logit = the mask head's logit before its sigmoid. MoGe-2 has no
confidence output; its mask (valid geometry vs sky / infinitely far) is the closest thing, and the
sigmoid of that logit is what upstream thresholds at 0.5. Pixels whose solved depth is not positive
and finite (upstream masks those too) get log_z 0, the camera ray and INVALID_CONF_LOGIT.

The camera: MoGe's rays assume the principal point at the image centre and square pixels (fy = fx).
Pixel (i, j) is sampled at its centre ((j + 0.5) / W, (i + 0.5) / H) as the camera contract has it,
so with cx = W / 2, cy = H / 2 and fy = fx the ray channels equal cache_schemas.camera.ray_map(K);
a K whose principal point is off-centre (or fy != fx) gets MoGe's centred rays, and a warning.

Each view runs on its own: nothing reduces across the batch, the shift is solved image by image,
and on the CPU the network takes one view per call (see `_run`), so a view's targets do not depend
on the other views of its batch, to the bit.

Precision: on CUDA the encoder runs under bf16 autocast (as pi3x's transformers; upstream's own
default is fp16 autocast of the whole forward); the neck, heads and geometry always run in fp32.
The depth is MoGe-2's metric estimate, per view; info.depth_kind stays the teacher's own depth
(TEACHER_DEPTH), not ground-truth metric depth, so the cross-view agreement check does not apply.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from cache_schemas.format import CHANNELS, CONF_LOGIT

from ..base import TeacherBatch, TeacherInfo, per_view_targets
from ..learned import INVALID_CONF_LOGIT, check_batch_size, compute_dtype, learned_info
from .checkpoint import load_checkpoint
from .config import MoGe2Config, check_num_tokens
from .geometry import depth_to_points, focal_from_fov_x, normalised_intrinsics, recover_focal_shift
from .model import MoGe2Net

log = logging.getLogger(__name__)

# Bump when a change here would change the numbers a cache holds for the same checkpoint.
IMPLEMENTATION_VERSION = "1"
UPSTREAM = "microsoft/MoGe moge/model/v2.py (pip dlr-moge 2.0.0, utils3d 1.3)"
# The Hub model cards of Ruicheng/moge-2-* could not be read here (no network; no copy of the cards
# found), so the weights' licence is not recorded rather than guessed. The code is MIT (DINOv2's
# part Apache-2.0); MoGe-1's card (Ruicheng/moge-vitl) says apache-2.0.
WEIGHTS_LICENCE: str | None = None

# A principal point further than this from the centre (fraction of the image size), or fy / fx
# further than this from 1, is not MoGe's camera; the teacher warns once.
CAMERA_TOLERANCE = 1e-3


def fov_x_degrees(K: np.ndarray, width: int) -> np.ndarray:
    """Horizontal field of view (degrees, float64) of each K (..., 3, 3) for an image `width` wide."""
    fx = np.asarray(K, dtype=np.float64)[..., 0, 0]
    if not (np.isfinite(fx) & (fx > 0)).all():
        raise ValueError(f"K has a focal length fx that is not positive and finite: {fx[~(np.isfinite(fx) & (fx > 0))][:4].tolist()}")
    return np.degrees(2.0 * np.arctan(width / (2.0 * fx)))


class MoGe2Teacher:
    def __init__(
        self,
        net: MoGe2Net,
        *,
        checkpoint_sha256: str | None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | None = None,
        num_tokens: int | None = None,
        batch_size: int = 16,
        repo_id: str | None = None,
    ) -> None:
        """`num_tokens` None: upstream's default, resolution level 9 of the model's num_tokens_range.
        `dtype` is the encoder's autocast dtype (None: bf16 on CUDA, fp32 elsewhere); weights stay
        fp32 and the neck, heads and geometry run in fp32."""
        self.device = torch.device(device)
        self.dtype = compute_dtype(self.device, dtype)
        self.batch_size = check_batch_size(batch_size)
        self.num_tokens = resolve_num_tokens(net.config, num_tokens)
        self.net = net.to(self.device).eval().requires_grad_(False)
        self._warned_camera = False
        self.info = self.describe(net.config, checkpoint_sha256, self.device, self.dtype, num_tokens, repo_id)

    @staticmethod
    def describe(
        config: MoGe2Config,
        checkpoint_sha256: str | None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | None = None,
        num_tokens: int | None = None,
        repo_id: str | None = None,
    ) -> TeacherInfo:
        """The info of a teacher built with these arguments, without building it."""
        config_attrs = {
            "model_config": config.as_dict(),
            "preset": config.preset_name(),
            "num_tokens": resolve_num_tokens(config, num_tokens),
            "fov_x": "from K (fx, W)",
            "force_projection": True,
            "conf_logit": "mask head logit",
        }
        return learned_info(
            "moge2",
            f"g3vla-moge2 {IMPLEMENTATION_VERSION} ({UPSTREAM})",
            checkpoint_sha256,
            config_attrs,
            compute_dtype(device, dtype),
            WEIGHTS_LICENCE,
            repo_id,
        )

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | None = None,
        num_tokens: int | None = None,
        batch_size: int = 16,
        repo_id: str | None = None,
    ) -> MoGe2Teacher:
        """The released weights (model.pt); raises CheckpointError when the file does not fit."""
        net, report = load_checkpoint(path)
        return cls(
            net, checkpoint_sha256=report.sha256, device=device, dtype=dtype, num_tokens=num_tokens, batch_size=batch_size, repo_id=repo_id
        )

    @classmethod
    def random_init(
        cls,
        config: MoGe2Config,
        device: str | torch.device = "cpu",
        seed: int = 0,
        dtype: torch.dtype | None = None,
        num_tokens: int | None = None,
        batch_size: int = 16,
    ) -> MoGe2Teacher:
        """Seeded random weights (teacher.weights.spread_init_), for tests and benchmarks."""
        from teacher.weights import spread_init_

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = MoGe2Net(config)  # built on the CPU so the weights do not depend on the device
        spread_init_(net, seed)
        return cls(net, checkpoint_sha256=None, device=device, dtype=dtype, num_tokens=num_tokens, batch_size=batch_size)

    def predict_raw(self, images: Tensor, K: Tensor | np.ndarray | None = None) -> Tensor:
        """images (B, V, 3, H, W) float in [0, 1], K (B, V, 3, 3) of those images (None: the focal
        is solved too, as upstream without fov_x) -> (B, V, 4, H, W) float32 on the device."""
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"expected images (B, V, 3, H, W), got {tuple(images.shape)}")
        b, v, _, h, w = images.shape
        flat = images.reshape(b * v, 3, h, w).to(self.device, torch.float32)
        fov = None
        if K is not None:
            k = np.asarray(K.detach().cpu().numpy() if isinstance(K, Tensor) else K, dtype=np.float64)
            if k.shape != (b, v, 3, 3):
                raise ValueError(f"expected K (B, V, 3, 3) = {(b, v, 3, 3)}, got {k.shape}")
            self._check_camera(k.reshape(-1, 3, 3), h, w)
            fov = fov_x_degrees(k.reshape(-1, 3, 3), w)
        step = self.batch_size
        parts = [self._run(flat[i : i + step], None if fov is None else fov[i : i + step]) for i in range(0, b * v, step)]
        return torch.cat(parts).reshape(b, v, len(CHANNELS), h, w)

    def _run(self, images: Tensor, fov_x: np.ndarray | None) -> Tensor:
        """(N, 3, H, W) -> (N, 4, H, W). On the CPU one image per forward pass: oneDNN's convolutions
        and small matmuls round differently for different batch sizes, and a view's targets must
        not depend on its batch; the ViT's large matmuls dominate, so this costs little there."""
        if self.device.type != "cpu":
            return self._forward(images, fov_x)
        return torch.cat([self._forward(images[i : i + 1], None if fov_x is None else fov_x[i : i + 1]) for i in range(len(images))])

    def _forward(self, images: Tensor, fov_x: np.ndarray | None) -> Tensor:
        """One forward pass and upstream infer's post-processing: (N, 3, H, W) -> (N, 4, H, W)."""
        n, _, height, width = images.shape
        aspect_ratio = width / height
        with torch.inference_mode():
            raw = self.net(images, self.num_tokens, autocast_dtype=None if self.dtype == torch.float32 else self.dtype)
            points, logit, scale = raw.points.float(), raw.mask_logit.float(), raw.metric_scale.float()
            mask_binary = logit.sigmoid() > 0.5
            if fov_x is None:
                focal, shift = recover_focal_shift(points, mask_binary)
            else:
                focal = focal_from_fov_x(torch.as_tensor(fov_x, device=points.device, dtype=points.dtype), aspect_ratio)
                _, shift = recover_focal_shift(points, mask_binary, focal=focal)
            intrinsics = normalised_intrinsics(focal, aspect_ratio)
            depth = points[..., 2] + shift[:, None, None]
            points = depth_to_points(depth, intrinsics)  # force_projection
            points = points * scale[:, None, None, None]
            depth = depth * scale[:, None, None]

            good = torch.isfinite(depth) & (depth > 0)
            unit = depth_to_points(torch.ones_like(depth), intrinsics)  # the camera ray of every pixel
            rays = torch.where(good[..., None], points[..., :2] / points[..., 2:3], unit[..., :2])
            log_z = torch.where(good, torch.log(torch.where(good, depth, 1.0)), 0.0)
            conf = torch.where(good, logit, INVALID_CONF_LOGIT)
            out = torch.cat([rays.permute(0, 3, 1, 2), log_z[:, None], conf[:, None]], dim=1)
        return out.float()

    def predict(self, batch: TeacherBatch) -> np.ndarray:
        """Every view on its own, many views per forward pass."""
        if batch.rgb.dtype != np.uint8 or batch.rgb.ndim != 5 or batch.rgb.shape[-1] != 3:
            raise ValueError(f"expected (B, V, H, W, 3) uint8 frames, got {batch.rgb.dtype} {batch.rgb.shape}")
        return per_view_targets(batch, self._predict_views)

    def _predict_views(self, batch: TeacherBatch) -> np.ndarray:
        rgb, K = batch.rgb[:, 0], np.asarray(batch.K[:, 0], dtype=np.float64)
        count, height, width, _ = rgb.shape
        out = np.zeros((count, len(CHANNELS), height, width), dtype=np.float32)
        out[:, CONF_LOGIT] = INVALID_CONF_LOGIT
        todo = np.flatnonzero(np.asarray(batch.valid[:, 0], dtype=bool))
        if len(todo):
            self._check_camera(K[todo], height, width)
        for start in range(0, len(todo), self.batch_size):
            rows = todo[start : start + self.batch_size]
            frames = torch.from_numpy(rgb[rows]).to(self.device)  # fancy indexing copies: contiguous
            images = frames.permute(0, 3, 1, 2).float() / 255.0
            out[rows] = self._run(images, fov_x_degrees(K[rows], width)).cpu().numpy()
        return out

    def _check_camera(self, K: np.ndarray, height: int, width: int) -> None:
        if self._warned_camera:
            return
        fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
        off = np.maximum(np.abs(cx / width - 0.5), np.abs(cy / height - 0.5))
        aspect = np.abs(fy / fx - 1.0)
        if (off > CAMERA_TOLERANCE).any() or (aspect > CAMERA_TOLERANCE).any():
            self._warned_camera = True
            log.warning(
                "moge2: K is not MoGe's camera (principal point off-centre by up to %.3g of the image, fy/fx off 1 by up to %.3g); "
                "MoGe's rays assume the centre and square pixels, so the ray channels do not follow K's cx, cy, fy",
                float(off.max()),
                float(aspect.max()),
            )


def resolve_num_tokens(config: MoGe2Config, num_tokens: int | None) -> int:
    return config.default_num_tokens() if num_tokens is None else check_num_tokens(num_tokens)
