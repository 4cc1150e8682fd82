"""The MoGe-2 teacher (teacher/moge2): parity with the official code on the same weights, the
checkpoint rules, batch invariance, the camera, and the plugin.

The parity test writes our vits-normal network (spread-out random weights, plus a random normal head
and mask token so that the file is complete) in the released layout, loads it through
`MoGe2Teacher.from_checkpoint` and, in one reference subprocess, through upstream's
`MoGeModel.from_pretrained`, whose `infer(fov_x=..., force_projection=True, apply_mask=False,
use_fp16=False, num_tokens=N)` gives the depth and points we compare with.
"""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from support.cli import REPO
from support.teacher_reference import needs_reference, run_reference
from support.threads import torch_threads

from cache_schemas.camera import ray_map
from cache_schemas.errors import TeacherError
from cache_schemas.format import CHANNELS, CONF_LOGIT, LOG_Z, RAY
from teacher.base import BuildTarget, TeacherBatch
from teacher.learned import INVALID_CONF_LOGIT
from teacher.moge2 import PLUGIN, PRESETS, ModelConfigError, MoGe2Config, MoGe2Net, MoGe2Teacher, inspect_checkpoint, save_checkpoint
from teacher.moge2.modules import ConvStack
from teacher.moge2.teacher import IMPLEMENTATION_VERSION
from teacher.weights import CheckpointError, spread_init_

TINY = MoGe2Config.tiny()
PARITY_TOKENS = 64
# (height, width, fx or None: upstream without fov_x, the focal solved too)
PARITY_CASES = ((84, 112, 100.0, "noise"), (112, 84, 60.0, "smooth"), (84, 112, None, "smooth"))


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: on a busy 2-core machine two threads spend far more time waiting on each
    other than computing (measured: 50x slower), and results are bit-identical per thread count."""
    with torch_threads(1):
        yield


def _image(height: int, width: int, kind: str, seed: int) -> np.ndarray:
    """(3, H, W) float32 in [0, 1]: uniform noise, or smooth gradients and stripes."""
    rng = np.random.default_rng(seed)
    if kind == "noise":
        return rng.random((3, height, width), dtype=np.float32)
    yy, xx = np.mgrid[0:height, 0:width] / max(height, width)
    phase = rng.random(3) * 6
    return (0.5 + 0.5 * np.stack([np.sin(7 * xx + phase[0]), np.cos(5 * yy + phase[1]), np.sin(9 * xx * yy + phase[2])])).astype(np.float32)


def _centred_K(fx: float, height: int, width: int) -> np.ndarray:
    return np.array([[fx, 0.0, width / 2], [0.0, fx, height / 2], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def vits_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Our vits-normal network with spread-out random weights, in the released layout, with the
    modules we do not build (normal head, DINOv2 mask token) filled in, so upstream loads it strictly."""
    config = MoGe2Config.preset("vits-normal")
    net = spread_init_(MoGe2Net(config), seed=0)
    normal_config = MoGe2Config.from_model_config({**config.model_config, "points_head": config.model_config["normal_head"]})
    normal = spread_init_(ConvStack(normal_config.points_head), seed=1)  # the normal head's layout
    extra = {f"normal_head.{k}": v for k, v in normal.state_dict().items()}
    extra["encoder.backbone.mask_token"] = 0.5 * torch.randn(1, config.backbone_spec.dim, generator=torch.Generator().manual_seed(2))
    return save_checkpoint(net, tmp_path_factory.mktemp("moge2") / "model.pt", extra)


REFERENCE_SCRIPT = r"""
import sys
import numpy as np
import torch
import torch.nn.functional as F
from moge.model.v2 import MoGeModel

torch.set_num_threads(1)
checkpoint, inputs, output, num_tokens = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
model = MoGeModel.from_pretrained(checkpoint).eval()
# from_pretrained loads with strict=False; the file must also load strictly (no key left random).
model.load_state_dict(torch.load(checkpoint, map_location="cpu", weights_only=True)["model"], strict=True)
captured = {}
model.mask_head.register_forward_hook(lambda module, args, out: captured.__setitem__("mask", out[-1]))
data = np.load(inputs)
result = {}
for i in range(int(data["count"])):
    image = torch.from_numpy(data[f"image{i}"])
    fov = float(data[f"fov{i}"])
    fov_x = None if np.isnan(fov) else fov
    out = model.infer(image, fov_x=fov_x, force_projection=True, apply_mask=False, use_fp16=False, num_tokens=num_tokens)
    for key in ("depth", "points", "mask", "intrinsics"):
        result[f"{key}{i}"] = out[key].numpy()
    # The mask logit at the image size: the head's output resized as MoGeModel.forward resizes it.
    logit = F.interpolate(captured["mask"], image.shape[-2:], mode="bilinear", align_corners=False, antialias=False)
    result[f"logit{i}"] = logit[0, 0].numpy()
np.savez(output, **result)
"""


@pytest.fixture(scope="module")
def parity(vits_checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[list[np.ndarray], dict[str, np.ndarray]]:
    """Our targets for PARITY_CASES and upstream's infer outputs, from one reference subprocess."""
    folder = tmp_path_factory.mktemp("moge2_parity")
    images = [_image(h, w, kind, seed=i) for i, (h, w, _, kind) in enumerate(PARITY_CASES)]
    fovs = [np.nan if fx is None else float(np.degrees(2 * np.arctan(w / (2 * fx)))) for h, w, fx, _ in PARITY_CASES]
    arrays = {**{f"image{i}": im for i, im in enumerate(images)}, **{f"fov{i}": f for i, f in enumerate(fovs)}}
    np.savez(folder / "inputs.npz", count=len(images), **arrays)
    run_reference(REFERENCE_SCRIPT, vits_checkpoint, folder / "inputs.npz", folder / "reference.npz", PARITY_TOKENS)
    teacher = MoGe2Teacher.from_checkpoint(vits_checkpoint, num_tokens=PARITY_TOKENS)
    ours = []
    for image, (h, w, fx, _) in zip(images, PARITY_CASES):
        K = None if fx is None else _centred_K(fx, h, w)[None, None]
        ours.append(teacher.predict_raw(torch.from_numpy(image)[None, None], K)[0, 0].numpy())
    return ours, dict(np.load(folder / "reference.npz"))


@pytest.mark.slow
@needs_reference
def test_matches_official_infer(parity: tuple[list[np.ndarray], dict[str, np.ndarray]]) -> None:
    ours, ref = parity
    for i, out in enumerate(ours):
        depth, points, mask, logit = ref[f"depth{i}"], ref[f"points{i}"], ref[f"mask{i}"], ref[f"logit{i}"]
        assert out.shape == (len(CHANNELS), *depth.shape) and out.dtype == np.float32
        # Not vacuous: a varied scene, both mask classes, positive depth everywhere.
        assert depth.min() > 0 and depth.std() > 1e-3 * depth.mean() and 0.05 < mask.mean() < 0.95
        rays = points[..., :2] / points[..., 2:]
        np.testing.assert_allclose(out[RAY].transpose(1, 2, 0), rays, rtol=0, atol=1e-6)
        np.testing.assert_allclose(np.exp(out[LOG_Z].astype(np.float64)), depth, rtol=1e-6, atol=0)
        np.testing.assert_allclose(out[CONF_LOGIT], logit, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(out[CONF_LOGIT] > 0, mask)  # upstream's mask is sigmoid(logit) > 0.5
        if PARITY_CASES[i][2] is not None:
            h, w, fx, _ = PARITY_CASES[i]
            np.testing.assert_allclose(ref[f"intrinsics{i}"][0, 0] * w, fx, rtol=1e-5)  # the focal we gave both sides


@pytest.mark.slow
@needs_reference
def test_focal_from_K_changes_the_rays(parity: tuple[list[np.ndarray], dict[str, np.ndarray]]) -> None:
    """The two landscape views differ in focal (given 100 px vs solved): their rays differ."""
    ours, _ = parity
    assert np.abs(ours[0][RAY] - ours[2][RAY]).max() > 1e-3


@pytest.mark.slow
def test_vits_checkpoint_reports_skipped_modules(vits_checkpoint: Path) -> None:
    report = inspect_checkpoint(vits_checkpoint)
    assert report.config.backbone == "dinov2_vits14" and report.config.has_normal_head
    assert "encoder.backbone.mask_token" in report.skipped
    assert {k.split(".")[0] for k in report.skipped} == {"normal_head", "encoder"}
    assert len([k for k in report.skipped if k.startswith("normal_head.")]) == 38


# ---------------------------------------------------------------------------------------------
# The released layout, and the checkpoint rules, on the tiny configuration.

# Names and shapes in upstream's MoGeModel(**model_config) for configs/train/v2.json (vitl-normal),
# built with the official code (moge/model/v2.py); ours leaves out normal_head.* and mask_token.
OFFICIAL_KEYS = {
    "encoder.backbone.pos_embed": (1, 1370, 1024),
    "encoder.backbone.blocks.23.ls2.gamma": (1024,),
    "encoder.output_projections.3.weight": (1024, 1024, 1, 1),
    "encoder.image_mean": (1, 3, 1, 1),
    "neck.input_blocks.0.weight": (1024, 1026, 1, 1),
    "neck.input_blocks.4.weight": (32, 2, 1, 1),
    "neck.resamplers.0.0.weight": (1024, 256, 2, 2),
    "neck.resamplers.3.1.weight": (32, 64, 3, 3),
    "neck.res_blocks.1.1.layers.5.weight": (256, 256, 3, 3),
    "points_head.res_blocks.3.0.layers.2.weight": (64, 64, 3, 3),
    "points_head.output_blocks.4.weight": (3, 32, 1, 1),
    "mask_head.output_blocks.4.bias": (1,),
    "scale_head.4.weight": (1, 1024),
}
OFFICIAL_BUILT_KEYS = 482  # upstream's 521 less the 38 of normal_head and encoder.backbone.mask_token
OFFICIAL_BUILT_PARAMS = 326_208_197  # upstream's 330,901,544 less those


def test_vitl_normal_layout() -> None:
    with torch.device("meta"):
        net = MoGe2Net(MoGe2Config.preset("vitl-normal"))
    shapes = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    for name, shape in OFFICIAL_KEYS.items():
        assert shapes.get(name) == shape, name
    assert len(shapes) == OFFICIAL_BUILT_KEYS
    assert sum(p.numel() for p in net.parameters()) == OFFICIAL_BUILT_PARAMS
    assert not [k for k in shapes if k.startswith("normal_head") or k.endswith("mask_token")]
    assert MoGe2Config.preset("vitl-normal").default_num_tokens() == 3600  # resolution level 9


@pytest.fixture(scope="module")
def tiny_net() -> MoGe2Net:
    return spread_init_(MoGe2Net(TINY), seed=3)


@pytest.fixture(scope="module")
def tiny_state(tiny_net: MoGe2Net) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in tiny_net.state_dict().items()}


def _save(path: Path, state: dict[str, torch.Tensor], model_config: dict | None = None) -> Path:
    torch.save({"model_config": model_config or TINY.as_dict(), "model": state}, path)
    return path


def test_checkpoint_round_trip(tmp_path: Path, tiny_net: MoGe2Net) -> None:
    path = save_checkpoint(tiny_net, tmp_path / "model.pt", {"encoder.backbone.mask_token": torch.zeros(1, 32)})
    teacher = MoGe2Teacher.from_checkpoint(path)
    image = torch.from_numpy(_image(56, 70, "noise", seed=0))[None, None]
    K = _centred_K(60.0, 56, 70)[None, None]
    reference = MoGe2Teacher(tiny_net, checkpoint_sha256=None)
    assert torch.equal(teacher.predict_raw(image, K), reference.predict_raw(image, K))
    assert teacher.info.checkpoint_sha256 == inspect_checkpoint(path).sha256 and not teacher.info.random_init
    assert inspect_checkpoint(path).skipped == ("encoder.backbone.mask_token",)


MOGE1_CONFIG = {  # moge/model/v1.py's arguments, as Ruicheng/moge-vitl holds them
    "encoder": "dinov2_vitl14",
    "intermediate_layers": 4,
    "dim_proj": 512,
    "dim_upsample": [256, 128, 64],
    "dim_times_res_block_hidden": 2,
    "num_res_blocks": 2,
    "remap_output": "exp",
    "res_block_norm": "layer_norm",
    "num_tokens_range": [1200, 2500],
    "last_res_blocks": 0,
    "last_conv_channels": 32,
    "last_conv_size": 1,
}


def test_moge1_checkpoint_is_refused(tmp_path: Path) -> None:
    state = {"backbone.cls_token": torch.zeros(1, 1, 1024), "head.projects.0.weight": torch.zeros(512, 1024, 1, 1)}
    path = _save(tmp_path / "model.pt", state, MOGE1_CONFIG)
    with pytest.raises(CheckpointError, match=r"MoGe-1 architecture .*needs a MoGe-2 checkpoint"):
        MoGe2Teacher.from_checkpoint(path)


def test_other_teachers_safetensors_is_refused(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    path = tmp_path / "model.safetensors"
    save_file({"encoder.patch_embed.proj.weight": torch.zeros(8, 3, 14, 14)}, str(path))
    with pytest.raises(CheckpointError, match="is a safetensors file .another teacher's checkpoint"):
        inspect_checkpoint(path)


def test_missing_key(tmp_path: Path, tiny_state: dict[str, torch.Tensor]) -> None:
    state = dict(tiny_state)
    del state["mask_head.output_blocks.4.weight"]
    with pytest.raises(CheckpointError, match=r"missing key 'mask_head.output_blocks.4.weight' \(shape \[1, 8, 1, 1\]\)"):
        MoGe2Teacher.from_checkpoint(_save(tmp_path / "model.pt", state))


def test_misshaped_key(tmp_path: Path, tiny_state: dict[str, torch.Tensor]) -> None:
    state = {**tiny_state, "scale_head.0.weight": torch.zeros(16, 31)}
    with pytest.raises(CheckpointError, match=r"'scale_head.0.weight' has shape \[16, 31\], the network expects \[16, 32\]"):
        inspect_checkpoint(_save(tmp_path / "model.pt", state))


def test_unexpected_key_and_normal_head_only_with_its_config(tmp_path: Path, tiny_state: dict[str, torch.Tensor]) -> None:
    # TINY has no normal head, so its keys are not allowed either.
    with pytest.raises(CheckpointError, match="unexpected key 'normal_head.output_blocks.4.weight'"):
        inspect_checkpoint(_save(tmp_path / "a.pt", {**tiny_state, "normal_head.output_blocks.4.weight": torch.zeros(3, 8, 1, 1)}))
    with pytest.raises(CheckpointError, match="unexpected key 'points_head.extra'"):
        inspect_checkpoint(_save(tmp_path / "b.pt", {**tiny_state, "points_head.extra": torch.zeros(1)}))


def test_model_config_that_does_not_fit(tmp_path: Path, tiny_state: dict[str, torch.Tensor]) -> None:
    config = TINY.as_dict()
    config["encoder"]["backbone"] = "dinov2_vitg14"
    with pytest.raises(
        CheckpointError, match=r"a.pt: model_config: encoder.backbone: input should be 'dinov2_vits14', .* \(got \"dinov2_vitg14\"\)$"
    ):
        inspect_checkpoint(_save(tmp_path / "a.pt", tiny_state, config))
    config = TINY.as_dict()
    config["neck"]["dim_in"] = [33, 2, 2, 2, 2]
    with pytest.raises(CheckpointError, match=r"b.pt: model_config: neck.dim_in is \[33, 2, 2, 2, 2\]; expected \[34, 2, 2, 2, 2\]"):
        inspect_checkpoint(_save(tmp_path / "b.pt", tiny_state, config))


def _with(path: tuple[str, ...], value: object) -> dict:
    """TINY's model_config with the field at `path` set to `value`."""
    config = TINY.as_dict()
    *parents, last = path
    part = config
    for key in parents:
        part = part[key]
    part[last] = value
    return config


@pytest.mark.parametrize(
    ("path", "value", "line"),
    [
        (("remap_output",), "log", "model_config: remap_output: input should be 'linear', 'sinh', 'exp' or 'sinh_exp' (got \"log\")"),
        (
            ("neck", "dim_res_blocks"),
            [32, 16.0, 16, 8, 8],
            "model_config: neck.dim_res_blocks[1]: input should be a valid integer (got 16.0)",
        ),
        (
            ("neck", "resamplers"),
            ["bilinear", "pixel_shuffle"],
            "model_config: neck.resamplers[1]: input should be 'conv_transpose', 'bilinear' or 'nearest' (got \"pixel_shuffle\")",
        ),
        (("neck", "dim_in"), [34, 2, 2], "model_config: neck.dim_in is [34, 2, 2]; expected at least 5 entries (or one value for all)"),
        (("encoder", "intermediate_layers"), [1, 0], "model_config: encoder.intermediate_layers is [1, 0], not valid for 2 blocks"),
        (("encoder", "dim_proj"), 512, "model_config: encoder: unknown key 'dim_proj' (known: backbone, intermediate_layers, dim_out)"),
        (
            ("trained_area_range",),
            [1, 2],
            (
                "model_config: unknown key 'trained_area_range' "
                "(known: encoder, neck, points_head, mask_head, normal_head, scale_head, remap_output, num_tokens_range)"
            ),
        ),
        (("mask_head",), None, "model_config: no mask_head; the moge2 teacher needs the points, mask and scale heads"),
        (("scale_head", "dims"), [31, 16, 1], "model_config: scale_head.dims is [31, 16, 1]; expected [32, ..., 1]"),
    ],
)
def test_model_config_errors_are_one_line(path: tuple[str, ...], value: object, line: str) -> None:
    with pytest.raises(ModelConfigError) as caught:
        MoGe2Config.from_model_config(_with(path, value))
    assert str(caught.value) == line


def test_model_config_values_upstream_repeats_per_level() -> None:
    # A scalar stands for every level (v2.json writes the neck's dim_out as null); a longer list's
    # extra entries are unused, as upstream's zip leaves them.
    config = MoGe2Config.from_model_config(_with(("points_head", "num_res_blocks"), 0))
    assert config.points_head.num_res_blocks == (0, 0, 0, 0, 0) and config.neck.dim_out == (None,) * 5
    config = MoGe2Config.from_model_config(_with(("neck", "resamplers"), ["bilinear"] * 6))
    assert config.neck.resamplers == ("bilinear",) * 4


def test_not_a_moge_file(tmp_path: Path, tiny_state: dict[str, torch.Tensor]) -> None:
    torch.save(tiny_state, tmp_path / "bare.pt")
    with pytest.raises(CheckpointError, match="not a MoGe checkpoint: expected a dict with 'model_config' and 'model'"):
        inspect_checkpoint(tmp_path / "bare.pt")
    good = _save(tmp_path / "model.pt", tiny_state).read_bytes()
    (tmp_path / "cut.pt").write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match="not a readable torch checkpoint"):
        inspect_checkpoint(tmp_path / "cut.pt")
    with pytest.raises(CheckpointError, match="moge2 checkpoint not found"):
        inspect_checkpoint(tmp_path / "absent.pt")


class _Pickled:  # not plain data: torch.load(weights_only=True) must refuse to build it
    pass


def test_file_with_code_objects_is_refused(tmp_path: Path, tiny_state: dict[str, torch.Tensor]) -> None:
    torch.save({"model_config": TINY.as_dict(), "model": tiny_state, "extra": _Pickled()}, tmp_path / "model.pt")
    with pytest.raises(CheckpointError, match=r"refused by torch.load\(weights_only=True\)"):
        inspect_checkpoint(tmp_path / "model.pt")


def test_wrong_normalisation(tmp_path: Path, tiny_state: dict[str, torch.Tensor]) -> None:
    state = {**tiny_state, "encoder.image_std": torch.ones(1, 3, 1, 1)}
    with pytest.raises(CheckpointError, match="encoder.image_std is .* expected ImageNet's"):
        inspect_checkpoint(_save(tmp_path / "model.pt", state))


# ---------------------------------------------------------------------------------------------
# The teacher on the tiny configuration.


@pytest.fixture(scope="module")
def tiny_teacher(tiny_net: MoGe2Net) -> MoGe2Teacher:
    return MoGe2Teacher(tiny_net, checkpoint_sha256=None, batch_size=4)


def _frames(count: int, views: int, height: int = 56, width: int = 70, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(count, views, height, width, 3), dtype=np.uint8)
    fx = rng.uniform(40, 120, size=(count, views))
    K = np.zeros((count, views, 3, 3))
    K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = fx, fx, width / 2, height / 2, 1.0
    return rgb, K


def test_targets_do_not_depend_on_the_batch(tiny_teacher: MoGe2Teacher) -> None:
    rgb, K = _frames(2, 3)
    valid = np.ones((2, 3), dtype=bool)
    together = tiny_teacher.predict(TeacherBatch(rgb=rgb, K=K, depth=None, valid=valid))
    assert together.shape == (2, 3, len(CHANNELS), 56, 70) and together.dtype == np.float32 and np.isfinite(together).all()
    for b in range(2):
        for v in range(3):
            one = TeacherBatch(rgb=rgb[b : b + 1, v : v + 1], K=K[b : b + 1, v : v + 1], depth=None, valid=valid[:1, :1])
            alone = tiny_teacher.predict(one)
            np.testing.assert_array_equal(together[b, v], alone[0, 0])
    assert np.abs(together[0, 0] - together[0, 1]).max() > 1e-3  # the views are told apart


def test_invalid_views_are_not_run(tiny_teacher: MoGe2Teacher) -> None:
    rgb, K = _frames(1, 3, seed=1)
    valid = np.array([[True, False, True]])
    out = tiny_teacher.predict(TeacherBatch(rgb=rgb, K=K, depth=None, valid=valid))
    assert (out[0, 1, CONF_LOGIT] == INVALID_CONF_LOGIT).all() and (out[0, 1, :CONF_LOGIT] == 0).all()
    images = torch.from_numpy(rgb[valid]).permute(0, 3, 1, 2).float()[None] / 255.0
    np.testing.assert_array_equal(out[0, valid[0]], tiny_teacher.predict_raw(images, K[valid][None]).numpy()[0])


def test_rays_follow_ray_map_for_a_centred_camera(tiny_teacher: MoGe2Teacher) -> None:
    rgb, K = _frames(1, 2, seed=2)
    out = tiny_teacher.predict(TeacherBatch(rgb=rgb, K=K, depth=None, valid=np.ones((1, 2), dtype=bool)))
    for v in range(2):
        np.testing.assert_allclose(out[0, v, RAY], ray_map(K[0, v], 56, 70), rtol=0, atol=1e-6)


def test_off_centre_camera_gets_centred_rays_and_a_warning(tiny_net: MoGe2Net, caplog: pytest.LogCaptureFixture) -> None:
    teacher = MoGe2Teacher(tiny_net, checkpoint_sha256=None)
    rgb, K = _frames(1, 1, seed=3)
    shifted = K.copy()
    shifted[..., 0, 2] += 5.0
    with caplog.at_level(logging.WARNING, logger="teacher.moge2.teacher"):
        out = teacher.predict(TeacherBatch(rgb=rgb, K=shifted, depth=None, valid=np.ones((1, 1), dtype=bool)))
    assert "principal point off-centre" in caplog.text
    np.testing.assert_allclose(out[0, 0, RAY], ray_map(K[0, 0], 56, 70), rtol=0, atol=1e-6)  # MoGe's centred camera
    assert np.abs(out[0, 0, RAY] - ray_map(shifted[0, 0], 56, 70)).max() > 0.01


def test_random_init_is_seeded() -> None:
    a, b = MoGe2Teacher.random_init(TINY, seed=5), MoGe2Teacher.random_init(TINY, seed=5)
    c = MoGe2Teacher.random_init(TINY, seed=6)
    image = torch.from_numpy(_image(42, 56, "smooth", seed=0))[None, None]
    K = _centred_K(50.0, 42, 56)[None, None]
    assert torch.equal(a.predict_raw(image, K), b.predict_raw(image, K))
    assert not torch.equal(a.predict_raw(image, K)[:, :, LOG_Z], c.predict_raw(image, K)[:, :, LOG_Z])


def test_info() -> None:
    teacher = MoGe2Teacher.random_init(TINY, seed=0, num_tokens=36)
    info = teacher.info
    assert info.name == "moge2" and info.random_init and info.checkpoint_sha256 is None and info.licence is None
    assert f"g3vla-moge2 {IMPLEMENTATION_VERSION} " in info.version and "microsoft/MoGe" in info.version
    assert info.config["model_config"] == TINY.as_dict() and info.config["num_tokens"] == 36
    assert info.config["compute_dtype"] == "float32" and info.config["preset"] == "tiny"
    assert MoGe2Teacher.random_init(TINY, seed=0).info.config["num_tokens"] == 64  # level 9 of [16, 64]


# ---------------------------------------------------------------------------------------------
# The plugin.


def _options(**kw) -> dict:
    return {o.name: kw.get(o.name, o.default) for o in PLUGIN.options}


def test_plugin_describes_what_it_builds(tmp_path: Path, tiny_net: MoGe2Net) -> None:
    path = save_checkpoint(tiny_net, tmp_path / "model.pt")
    options = _options(checkpoint=str(tmp_path), moge2_num_tokens=25)  # a snapshot-like folder holding model.pt
    info = PLUGIN.describe(options, BuildTarget())
    teacher = PLUGIN.build(options, BuildTarget(batch_size=2))
    assert info == teacher.info and info.checkpoint_sha256 == inspect_checkpoint(path).sha256 and teacher.num_tokens == 25
    tiny = _options(random_init=True, teacher_size="tiny")
    assert PLUGIN.describe(tiny, BuildTarget()) == PLUGIN.build(tiny, BuildTarget()).info
    vits = PLUGIN.describe(_options(random_init=True, moge2_preset="vits-normal"), BuildTarget())
    assert vits.config["model_config"] == PRESETS["vits-normal"] and vits.config["num_tokens"] == 3600
    assert vits.config["preset"] == "vits-normal" and info.config["preset"] == "tiny"
    assert PLUGIN.describe(_options(random_init=True), BuildTarget()).config["model_config"]["encoder"]["backbone"] == "dinov2_vitl14"


def test_plugin_refuses_bad_options(tmp_path: Path, tiny_net: MoGe2Net) -> None:
    save_checkpoint(tiny_net, tmp_path / "model.pt")
    with pytest.raises(TeacherError, match="not both"):
        PLUGIN.describe(_options(random_init=True, checkpoint=str(tmp_path)), BuildTarget())
    with pytest.raises(TeacherError, match="needs --checkpoint"):
        PLUGIN.describe(_options(), BuildTarget())
    with pytest.raises(TeacherError, match="--moge2-preset vits-normal does not match the checkpoint"):
        PLUGIN.describe(_options(checkpoint=str(tmp_path), moge2_preset="vits-normal"), BuildTarget())
    with pytest.raises(TeacherError, match="--moge2-num-tokens must be a positive integer"):
        PLUGIN.describe(_options(random_init=True, moge2_num_tokens=0), BuildTarget())
    assert PLUGIN.describe(_options(random_init=True, moge2_num_tokens=57600), BuildTarget()).config["num_tokens"] == 57600
    with pytest.raises(TeacherError, match="--moge2-num-tokens must be at most 57600 .* got 57601"):
        PLUGIN.describe(_options(random_init=True, moge2_num_tokens=57601), BuildTarget())
    with pytest.raises(TeacherError, match="--moge2-num-tokens must be at most 57600"):
        MoGe2Teacher.random_init(TINY, num_tokens=57601)  # the library's own entry checks it too


def test_naming_the_teacher_does_not_import_torch() -> None:
    code = "import sys; from teacher.moge2 import PLUGIN; PLUGIN.options; assert 'torch' not in sys.modules, 'torch imported'"
    env = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_bf16_autocast_runs_the_encoder_in_bf16_and_the_rest_in_fp32(tiny_net: MoGe2Net) -> None:
    """The CUDA default (bf16), exercised on the CPU's autocast."""
    low = MoGe2Teacher(tiny_net, checkpoint_sha256=None, dtype=torch.bfloat16)
    high = MoGe2Teacher(tiny_net, checkpoint_sha256=None)
    assert low.info.config["compute_dtype"] == "bfloat16" and high.info.config["compute_dtype"] == "float32"
    seen: dict[str, torch.dtype] = {}
    net = tiny_net
    modules = {"block": net.encoder.backbone.blocks[0].attn.qkv, "neck": net.neck.res_blocks[1], "mask": net.mask_head.output_blocks[4]}
    hooks = [m.register_forward_hook(lambda _m, _i, out, name=name: seen.__setitem__(name, out.dtype)) for name, m in modules.items()]
    try:
        image = torch.from_numpy(_image(56, 70, "smooth", seed=4))[None, None]
        K = _centred_K(60.0, 56, 70)[None, None]
        a = low.predict_raw(image, K)
    finally:
        for h in hooks:
            h.remove()
    assert seen == {"block": torch.bfloat16, "neck": torch.float32, "mask": torch.float32}
    b = high.predict_raw(image, K)
    assert a.dtype == torch.float32 and torch.isfinite(a).all()
    assert 0 < (a[:, :, LOG_Z] - b[:, :, LOG_Z]).abs().max() < 0.1 * (b[:, :, LOG_Z].max() - b[:, :, LOG_Z].min()) + 0.05


def test_pixels_without_positive_depth_are_gated(tiny_net: MoGe2Net) -> None:
    """A depth that is not positive and finite after the shift (upstream masks it) gets log z 0, the
    camera ray and the invalid logit; the other pixels keep theirs."""
    from teacher.moge2.model import RawMaps

    height, width = 8, 10
    z = torch.linspace(-1.0, 3.0, height * width).reshape(1, height, width)
    z[0, 0, 0] = float("inf")

    class FixedNet:
        def __call__(self, images: torch.Tensor, num_tokens: int, autocast_dtype=None) -> RawMaps:
            points = torch.stack([0.1 * z, -0.2 * z, z], dim=-1)
            logit = torch.full((1, height, width), -5.0)  # mask empty: upstream's shift is 0
            return RawMaps(points=points, mask_logit=logit, metric_scale=torch.tensor([2.0]))

    teacher = MoGe2Teacher(tiny_net, checkpoint_sha256=None)
    teacher.net = FixedNet()
    K = _centred_K(12.0, height, width)
    out = teacher.predict_raw(torch.zeros(1, 1, 3, height, width), K[None, None])[0, 0].numpy()
    bad = ~(np.isfinite(z[0].numpy()) & (z[0].numpy() > 0))
    assert bad.any() and (~bad).any()
    assert (out[CONF_LOGIT][bad] == INVALID_CONF_LOGIT).all() and (out[CONF_LOGIT][~bad] == -5.0).all()
    assert (out[LOG_Z][bad] == 0).all()
    np.testing.assert_allclose(out[LOG_Z][~bad], np.log(2.0 * z[0].numpy()[~bad]), rtol=1e-6)  # metric scale applied
    np.testing.assert_allclose(out[RAY], ray_map(K, height, width), rtol=0, atol=1e-6)  # good or not: the camera ray
