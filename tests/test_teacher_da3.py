"""The Depth Anything 3 teacher: parity with the official code on the same weights in the released
layout, the checkpoint's checks, and the teacher's contract (rays, resizing, batch invariance)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file, save_model
from support.teacher_reference import needs_reference, run_reference
from support.threads import torch_threads

from cache_schemas.camera import ray_map
from cache_schemas.errors import TeacherError
from cache_schemas.format import CHANNELS, CONF_LOGIT, LOG_Z
from teacher.base import BuildTarget, TeacherBatch
from teacher.da3 import PLUGIN, CheckpointError, DA3Config, DA3Net, DA3Teacher, inspect_checkpoint, load_checkpoint
from teacher.da3 import backbone as da3_backbone
from teacher.da3 import config as da3_config
from teacher.da3.teacher import network_size
from teacher.learned import INVALID_CONF_LOGIT
from teacher.weights import spread_init_

TINY = DA3Config.tiny()
SIZE = 56  # parity images: a 4 x 4 patch grid, run at this resolution (no resizing)
ALIASES = [f"model.head.scratch.output_conv2_aux.{i}.2.{p}" for i in (1, 2, 3) for p in ("weight", "bias")]


def _save_hub_folder(net: DA3Net, folder: Path, model_name: str) -> Path:
    """What upstream's DepthAnything3.save_pretrained writes: config.json with its init arguments
    and safetensors' save_model of the wrapper that holds the network as `model` (tied tensors
    stored once)."""
    folder.mkdir(parents=True, exist_ok=True)
    wrapper = torch.nn.Module()
    wrapper.model = net
    save_model(wrapper, str(folder / "model.safetensors"))
    (folder / "config.json").write_text(json.dumps({"model_name": model_name}))
    return folder


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Small networks run fastest on one thread, and do not fight the other tests for the cores."""
    with torch_threads(1):
        yield


@pytest.fixture
def tiny_names(monkeypatch: pytest.MonkeyPatch) -> None:
    """Let config.json name the tiny test network, so checkpoint checks run on toy widths."""
    monkeypatch.setitem(da3_config.MODEL_NAMES, "tiny", "da3-tiny")


@pytest.fixture(scope="module")
def tiny_net() -> DA3Net:
    return spread_init_(DA3Net(TINY), 3).eval()


@pytest.fixture
def tiny_folder(tmp_path: Path, tiny_net: DA3Net, tiny_names: None) -> Path:
    return _save_hub_folder(tiny_net, tmp_path / "ckpt", "da3-tiny")


def _state(folder: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(folder / "model.safetensors"))


def _error(folder: Path, preset: str | None = None) -> str:
    with pytest.raises(CheckpointError) as info:
        with torch.device("meta"):
            net = DA3Net(TINY)
        inspect_checkpoint(net, folder, preset)
    message = str(info.value)
    assert "\n" not in message
    return message


# -- parity with the official code ------------------------------------------------------------

REFERENCE_SCRIPT = r"""
import json, sys
import numpy as np, torch
from safetensors.torch import load_model
from depth_anything_3.cfg import create_object, load_config
from depth_anything_3.registry import MODEL_REGISTRY
from depth_anything_3.utils.geometry import affine_inverse

folder, inputs, out = sys.argv[1:4]
wrapper = torch.nn.Module()  # DepthAnything3 holds the net as `model`; the Hub mixin load_model()s it
wrapper.model = create_object(load_config(MODEL_REGISTRY[json.load(open(folder + "/config.json"))["model_name"]]))
load_model(wrapper, folder + "/model.safetensors", strict=True)
net = wrapper.model.eval()
data = np.load(inputs)
mean = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
std = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)

def normalize_extrinsics(ex_t):  # api.py, DepthAnything3._normalize_extrinsics
    ex_t_norm = ex_t @ affine_inverse(ex_t[:, :1])
    dists = affine_inverse(ex_t_norm)[..., :3, 3].norm(dim=-1)
    ex_t_norm[..., :3, 3] = ex_t_norm[..., :3, 3] / torch.clamp(torch.median(dists), min=1e-1)
    return ex_t_norm

result = {}
for case in json.loads(str(data["cases"])):
    x = (torch.from_numpy(data[case + "_images"]) - mean) / std  # InputProcessor's Normalize
    ext = ixt = None
    if case + "_w2c" in data:
        ext = normalize_extrinsics(torch.from_numpy(data[case + "_w2c"]).float())
        ixt = torch.from_numpy(data[case + "_K"]).float()
    with torch.no_grad():
        o = net(x, ext, ixt)
    result[case + "_depth"], result[case + "_depth_conf"] = o.depth.numpy(), o.depth_conf.numpy()
    result[case + "_intrinsics"] = o.intrinsics.numpy()
np.savez(out, **result)
"""


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _cameras(views: int, size: int = SIZE) -> tuple[np.ndarray, np.ndarray]:
    """(1, V, 3, 3) K (a different focal length per view) and (1, V, 4, 4) OpenCV c2w."""
    K = np.zeros((1, views, 3, 3))
    c2w = np.tile(np.eye(4), (1, views, 1, 1))
    for v in range(views):
        K[0, v] = [[0.9 * size + 3 * v, 0, size / 2 + v], [0, 0.8 * size, size / 2 - v], [0, 0, 1]]
        c2w[0, v, :3, :3] = _rot_y(0.3 * v)
        c2w[0, v, :3, 3] = [0.4 * v, 0.1 * v, -0.3 * v]
    return K, c2w


PARITY_CASES = {"two_views": (2, False), "three_views": (3, False), "three_views_conditioned": (3, True)}


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Our small preset (real size) with spread random weights, saved as a Hub folder and loaded
    back, and the inputs of every parity case."""
    root = tmp_path_factory.mktemp("da3_parity")
    net = spread_init_(DA3Net(DA3Config.small()), 11)
    with torch.no_grad():  # a positive field of view, so that the predicted intrinsics are not all clamped
        net.cam_dec.fc_fov[0].bias.add_(1.0)
    folder = _save_hub_folder(net, root / "DA3-SMALL", "da3-small")
    del net
    rng = np.random.default_rng(0)
    inputs: dict[str, np.ndarray | str] = {"cases": json.dumps(list(PARITY_CASES))}
    cases = {}
    for name, (views, conditioned) in PARITY_CASES.items():
        images = rng.random((1, views, 3, SIZE, SIZE), dtype=np.float32)
        K, c2w = _cameras(views)
        cases[name] = (images, K, c2w, conditioned)
        inputs[name + "_images"] = images
        if conditioned:
            inputs[name + "_K"], inputs[name + "_w2c"] = K, np.linalg.inv(c2w).astype(np.float32)
    np.savez(root / "inputs.npz", **inputs)
    teacher = DA3Teacher.from_checkpoint(folder, resolution=SIZE)
    return {"root": root, "folder": folder, "teacher": teacher, "cases": cases}


@pytest.fixture(scope="module")
def parity(small: dict) -> dict:
    """The official network, built from its registry preset and loaded from the same folder as the
    Hub mixin does, run in float32 on every case (one subprocess for all)."""
    root = small["root"]
    run_reference(REFERENCE_SCRIPT, small["folder"], root / "inputs.npz", root / "official.npz")
    return {**small, "official": dict(np.load(root / "official.npz"))}


@pytest.mark.slow
@needs_reference
@pytest.mark.parametrize("case", list(PARITY_CASES))
def test_matches_the_official_network(parity: dict, case: str, monkeypatch: pytest.MonkeyPatch) -> None:
    teacher: DA3Teacher = parity["teacher"]
    images, K, c2w, conditioned = parity["cases"][case]
    official = parity["official"]
    chosen: list[int] = []
    select = da3_backbone.select_reference_view

    def recorded(tokens: torch.Tensor) -> torch.Tensor:
        ref = select(tokens)
        chosen.extend(ref.tolist())
        return ref

    monkeypatch.setattr(da3_backbone, "select_reference_view", recorded)
    teacher.condition_on_cameras = conditioned
    try:
        out = teacher.predict_raw(torch.from_numpy(images), K=K, c2w=c2w).numpy()[0]
    finally:
        teacher.condition_on_cameras = False
    log_z, conf_logit = out[:, LOG_Z], out[:, CONF_LOGIT]
    depth, conf = official[case + "_depth"][0], official[case + "_depth_conf"][0]
    assert log_z.shape == depth.shape == (images.shape[1], SIZE, SIZE)
    # float32 on both sides, summed in other orders (thread counts): measured about 3e-6; a wiring
    # error is of the order of the maps' spread (> 0.05).
    assert np.abs(log_z - np.log(depth)).max() < 1e-4
    assert np.abs((np.exp(conf_logit) + 1) / conf - 1).max() < 1e-4
    assert np.log(depth).std() > 0.05 and conf_logit.std() > 0.05  # the maps are not flat
    # 3 views reorder around a reference view (here not the first: the reordering is exercised),
    # unless the views' camera tokens are given.
    if conditioned or images.shape[1] < 3:
        assert chosen == []
    else:
        assert len(chosen) == 1 and chosen[0] != 0
    for v in range(images.shape[1]):
        np.testing.assert_array_equal(out[v, :2], ray_map(K[0, v], SIZE, SIZE))


@pytest.mark.slow
@needs_reference
def test_conditioning_changes_the_targets_and_unknown_K_uses_the_predicted_intrinsics(parity: dict) -> None:
    teacher: DA3Teacher = parity["teacher"]
    images, K, c2w, _ = parity["cases"]["three_views_conditioned"]
    official = parity["official"]
    plain = teacher.predict_raw(torch.from_numpy(images), K=K).numpy()[0]
    assert np.abs(plain[:, LOG_Z] - np.log(official["three_views_conditioned_depth"][0])).max() > 1e-2
    # Without K the rays come from the network's own intrinsics (camera decoder): upstream's too.
    images, _, _, _ = parity["cases"]["three_views"]
    unknown = teacher.predict_raw(torch.from_numpy(images)).numpy()[0]
    predicted = official["three_views_intrinsics"][0].astype(np.float64)
    assert 0.5 * SIZE < predicted[0, 0, 0] < 1e4  # a real focal length, not the clamp
    for v in range(3):
        np.testing.assert_allclose(unknown[v, :2], ray_map(predicted[v], SIZE, SIZE), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_describe_checks_and_hashes_a_real_preset_without_loading(small: dict) -> None:
    folder: Path = small["folder"]
    info = PLUGIN.describe({"checkpoint": str(folder), "da3_resolution": SIZE}, BuildTarget())
    assert info == small["teacher"].info
    assert info.licence == "Apache-2.0" and info.config["preset"] == "small" and info.config["model_name"] == "da3-small"
    assert PLUGIN.describe({"checkpoint": str(folder), "da3_preset": "small"}, BuildTarget("cuda")).config["compute_dtype"] == "bfloat16"
    with pytest.raises(CheckpointError, match=r"names 'da3-small' but --da3-preset is 'base'"):
        PLUGIN.describe({"checkpoint": str(folder), "da3_preset": "base"}, BuildTarget())
    with pytest.raises(CheckpointError, match=r"names 'da3-small' but --da3-preset is 'giant'"):
        PLUGIN.build({"checkpoint": str(folder), "da3_preset": "giant"}, BuildTarget())


# -- the presets ------------------------------------------------------------------------------

# Upstream's state dicts of DepthAnything3Net (model.da3, configs/da3-*.yaml; giant without its
# gs_head/gs_adapter), counted with the official code: keys and parameters.
OFFICIAL_COUNTS = {"small": (443, 34_299_463), "base": (443, 135_366_599), "large": (643, 410_941_767), "giant": (911, 1_320_045_639)}
OFFICIAL_SHAPES = {
    "giant": {
        "backbone.pretrained.camera_token": (1, 2, 1536),
        "backbone.pretrained.pos_embed": (1, 1370, 1536),
        "backbone.pretrained.blocks.39.mlp.w12.weight": (8192, 1536),
        "backbone.pretrained.blocks.13.attn.q_norm.weight": (64,),
        "head.norm.weight": (3072,),
        "head.projects.0.weight": (256, 3072, 1, 1),
        "head.scratch.output_conv2.2.weight": (2, 32, 1, 1),
        "cam_enc.pose_branch.fc1.weight": (768, 9),
        "cam_enc.trunk.3.ls2.gamma": (1536,),
        "cam_dec.fc_fov.0.weight": (2, 3072),
    },
    "small": {"backbone.pretrained.blocks.11.mlp.fc1.weight": (1536, 384), "head.resize_layers.0.weight": (48, 48, 4, 4)},
}


@pytest.mark.parametrize("preset", list(OFFICIAL_COUNTS))
def test_presets_have_the_official_names_and_shapes(preset: str) -> None:
    with torch.device("meta"):
        net = DA3Net(DA3Config.from_preset(preset))
    shapes = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    assert (len(shapes), sum(p.numel() for p in net.parameters())) == OFFICIAL_COUNTS[preset]
    for name, shape in OFFICIAL_SHAPES.get(preset, {}).items():
        assert shapes[name] == shape, name
    assert "backbone.pretrained.blocks.3.attn.q_norm.weight" not in shapes  # QK-norm from qknorm_start on
    assert not [k for k in shapes if k.startswith(("gs_head", "gs_adapter"))]
    assert DA3Config.from_preset(preset).licence == ("Apache-2.0" if preset in ("small", "base") else "CC-BY-NC-4.0")


# -- the checkpoint ---------------------------------------------------------------------------


def test_tied_layernorm_is_stored_once_and_loads_tied(tiny_folder: Path, tiny_net: DA3Net, caplog: pytest.LogCaptureFixture) -> None:
    stored = _state(tiny_folder)
    assert "model.head.scratch.output_conv2_aux.0.2.weight" in stored and not set(ALIASES) & set(stored)
    with torch.device("meta"):
        net = DA3Net(TINY)
    with caplog.at_level(logging.INFO, logger="teacher.da3.checkpoint"):
        report = load_checkpoint(net, tiny_folder)
    assert sorted(report.filled_aliases) == sorted(ALIASES) and report.skipped == ()
    aux = net.head.scratch.output_conv2_aux
    assert all(aux[i][2].weight is aux[0][2].weight for i in range(4))
    for name, value in tiny_net.state_dict().items():
        assert torch.equal(net.state_dict()[name], value), name
    assert any("6 tied names filled" in r.getMessage() for r in caplog.records)


def test_loaded_teacher_reproduces_the_saved_network(tiny_folder: Path, tiny_net: DA3Net) -> None:
    teacher = DA3Teacher.from_checkpoint(tiny_folder, resolution=56)
    images = torch.rand(1, 3, 3, 56, 56, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        expected = tiny_net(tiny_net.normalise(images))
    out = teacher.predict_raw(images, K=_cameras(3)[0])
    assert torch.equal(out[:, :, LOG_Z], expected.log_depth) and torch.equal(out[:, :, CONF_LOGIT], expected.conf_logit)
    assert teacher.info.checkpoint_sha256 is not None and not teacher.info.random_init


def test_gs_head_keys_are_skipped_and_anything_else_is_an_error(tiny_folder: Path) -> None:
    state = _state(tiny_folder)
    save_file(
        {**state, "model.gs_head.projects.0.weight": torch.zeros(2, 2), "model.gs_adapter.x": torch.zeros(1)},
        str(tiny_folder / "model.safetensors"),
    )
    with torch.device("meta"):
        report = inspect_checkpoint(DA3Net(TINY), tiny_folder)
    assert sorted(report.skipped) == ["model.gs_adapter.x", "model.gs_head.projects.0.weight"]
    save_file({**state, "model.head.scratch.sky_output_conv2.0.weight": torch.zeros(1)}, str(tiny_folder / "model.safetensors"))
    assert "unexpected key 'model.head.scratch.sky_output_conv2.0.weight'" in _error(tiny_folder)


def test_missing_and_misshaped_keys(tiny_folder: Path) -> None:
    state = _state(tiny_folder)
    save_file({k: v for k, v in state.items() if k != "model.cam_enc.trunk.0.attn.qkv.bias"}, str(tiny_folder / "model.safetensors"))
    assert "missing key 'model.cam_enc.trunk.0.attn.qkv.bias' (shape [96])" in _error(tiny_folder)
    save_file(
        {k: v for k, v in state.items() if k != "model.head.scratch.output_conv2_aux.0.2.weight"}, str(tiny_folder / "model.safetensors")
    )
    assert "missing key 'model.head.scratch.output_conv2_aux.0.2.weight'" in _error(tiny_folder)  # no alias left
    save_file({**state, "model.head.scratch.output_conv2.2.weight": torch.zeros(3, 8, 1, 1)}, str(tiny_folder / "model.safetensors"))
    assert "'model.head.scratch.output_conv2.2.weight' has shape [3, 8, 1, 1], the network expects [2, 8, 1, 1]" in _error(tiny_folder)
    # Without the Hub mixin's `model.` prefix: keys of a bare DepthAnything3Net.
    save_file({k.removeprefix("model."): v for k, v in state.items()}, str(tiny_folder / "model.safetensors"))
    assert "not a Depth Anything 3 checkpoint: no model.backbone.* keys" in _error(tiny_folder)


def test_checkpoints_of_other_teachers_are_refused(tmp_path: Path, tiny_names: None) -> None:
    from teacher.pi3x import Pi3XConfig, Pi3XNet

    pi3x = tmp_path / "pi3x"
    pi3x.mkdir()
    save_file({k: v.contiguous() for k, v in Pi3XNet(Pi3XConfig.tiny()).state_dict().items()}, str(pi3x / "model.safetensors"))
    # pi3X's released file alone (named directly or as its folder): no config.json naming a DA3 model.
    for path in (pi3x / "model.safetensors", pi3x):
        assert "config.json is missing: a Depth Anything 3 checkpoint is a Hub folder" in _error(path)
    (pi3x / "config.json").write_text(json.dumps({"model_name": "da3-tiny"}))
    assert "not a Depth Anything 3 checkpoint: no model.backbone.* keys (its first keys: conf_decoder." in _error(pi3x)
    moge = tmp_path / "moge-2-vitl" / "model.pt"
    moge.parent.mkdir()
    torch.save({"model": {"encoder.weight": torch.zeros(1)}, "model_config": {}}, moge)
    assert "model.pt is not a Depth Anything 3 checkpoint: expected a Hub folder holding config.json and model.safetensors" in _error(moge)


@pytest.mark.parametrize("name", ["da3nested-giant-large", "da3metric-large", "da3mono-large"])
def test_unsupported_models_are_refused_by_name(tiny_folder: Path, name: str) -> None:
    (tiny_folder / "config.json").write_text(json.dumps({"model_name": name}))
    assert f"model {name!r} is not supported; the da3 teacher builds the any-view models da3-small" in _error(tiny_folder)
    with pytest.raises(CheckpointError, match="is not supported"):
        PLUGIN.describe({"checkpoint": str(tiny_folder)}, BuildTarget())


def test_config_json_problems(tiny_folder: Path) -> None:
    assert "names 'da3-tiny' but --da3-preset is 'small'" in _error(tiny_folder, "small")
    (tiny_folder / "config.json").write_text(json.dumps({"model_name": "da3-huge"}))
    assert "unknown model_name 'da3-huge'; expected one of da3-small, da3-base, da3-large, da3-giant" in _error(tiny_folder)
    (tiny_folder / "config.json").write_text(json.dumps({"architectures": ["DepthAnything3"]}))
    assert "names no model_name; not a Depth Anything 3 checkpoint" in _error(tiny_folder)
    (tiny_folder / "config.json").write_text("{not json")
    assert "config.json is not readable JSON" in _error(tiny_folder)
    (tiny_folder / "config.json").unlink()
    assert "config.json is missing" in _error(tiny_folder)
    with pytest.raises(CheckpointError, match="config.json is missing"):
        PLUGIN.describe({"checkpoint": str(tiny_folder)}, BuildTarget())
    with pytest.raises(CheckpointError, match="da3 checkpoint not found"):
        PLUGIN.describe({"checkpoint": str(tiny_folder / "absent")}, BuildTarget())


# -- options ----------------------------------------------------------------------------------


def test_options_are_checked_before_anything_is_built(tiny_folder: Path) -> None:
    for resolution in (500, 0, -14):
        with pytest.raises(TeacherError, match=f"--da3-resolution must be a positive multiple of 14 .* got {resolution}"):
            PLUGIN.describe({"random_init": True, "da3_resolution": resolution}, BuildTarget())
    assert PLUGIN.describe({"random_init": True, "da3_resolution": 2016}, BuildTarget()).config["resolution"] == 2016
    with pytest.raises(TeacherError, match="--da3-resolution must be at most 2016 .* got 2030"):
        PLUGIN.describe({"random_init": True, "da3_resolution": 2030}, BuildTarget())
    with pytest.raises(TeacherError, match="multiple of 14"):
        DA3Teacher.from_checkpoint(tiny_folder, resolution=223)
    with pytest.raises(TeacherError, match="not both"):
        PLUGIN.describe({"random_init": True, "checkpoint": str(tiny_folder)}, BuildTarget())
    with pytest.raises(TeacherError, match="needs --checkpoint"):
        PLUGIN.describe({}, BuildTarget())
    with pytest.raises(TeacherError, match="leave it unset with --teacher-size tiny"):
        PLUGIN.describe({"random_init": True, "teacher_size": "tiny", "da3_preset": "small"}, BuildTarget())
    with pytest.raises(TeacherError, match="--teacher-size applies to --random-init only"):
        PLUGIN.describe({"checkpoint": str(tiny_folder), "teacher_size": "tiny"}, BuildTarget())
    giant = PLUGIN.describe({"random_init": True, "da3_preset": "giant"}, BuildTarget())
    assert giant.config["embed_dim"] == 1536 and giant.random_init and giant.licence is None
    assert PLUGIN.describe({"random_init": True}, BuildTarget()).config["preset"] == "large"


def test_plugin_reuses_the_shared_weight_options() -> None:
    from teacher.weights import CHECKPOINT, RANDOM_INIT, TEACHER_SIZE

    options = {o.name: o for o in PLUGIN.options}
    assert options["checkpoint"] is CHECKPOINT and options["random_init"] is RANDOM_INIT and options["teacher_size"] is TEACHER_SIZE
    assert options["da3_resolution"].kind == "int" and options["da3_resolution"].default == 504
    assert options["da3_preset"].choices == ("small", "base", "large", "giant")
    assert options["da3_condition_on_cameras"].kind == "flag"


# -- the teacher's contract (tiny network) ------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_teacher() -> DA3Teacher:
    return DA3Teacher.random_init(TINY, seed=1, resolution=56)


def _frames(count: int, views: int, size: int = 56, seed: int = 0) -> TeacherBatch:
    rng = np.random.default_rng(seed)
    K = np.concatenate([_cameras(views, size)[0]] * count)
    c2w = np.concatenate([_cameras(views, size)[1]] * count)
    c2w[..., :3, 3] += rng.normal(size=(count, 1, 3))  # each frame somewhere else
    rgb = rng.integers(0, 256, size=(count, views, size, size, 3), dtype=np.uint8)
    return TeacherBatch(rgb=rgb, K=K, depth=None, valid=np.ones((count, views), bool), c2w=c2w)


@pytest.mark.parametrize("conditioned", [False, True])
def test_a_frames_targets_do_not_depend_on_its_batch(tiny_teacher: DA3Teacher, conditioned: bool) -> None:
    frames = _frames(4, 3)
    valid = frames.valid.copy()
    valid[1, 2] = valid[3, 0] = False
    frames = TeacherBatch(frames.rgb, frames.K, None, valid, frames.c2w)
    tiny_teacher.condition_on_cameras = conditioned
    try:
        together = tiny_teacher.predict(frames)
        alone = [tiny_teacher.predict(frames.rows(i, i + 1)) for i in range(4)]
        reversed_ = tiny_teacher.predict(TeacherBatch.concat([frames.rows(i, i + 1) for i in (3, 2, 1, 0)]))
    finally:
        tiny_teacher.condition_on_cameras = False
    for i in range(4):
        assert together[i].tobytes() == alone[i][0].tobytes() == reversed_[3 - i].tobytes()
    assert together.shape == (4, 3, len(CHANNELS), 56, 56) and together.dtype == np.float32
    assert np.abs(together[0, :, LOG_Z] - together[2, :, LOG_Z]).max() > 1e-3  # frames differ


def test_invalid_views_are_left_out_of_the_call_and_gated_off(tiny_teacher: DA3Teacher) -> None:
    frames = _frames(1, 3)
    valid = np.array([[True, False, True]])
    out = tiny_teacher.predict(TeacherBatch(frames.rgb, frames.K, None, valid))[0]
    images = torch.from_numpy(frames.rgb[:, [0, 2]]).permute(0, 1, 4, 2, 3).float() / 255.0
    expected = tiny_teacher.predict_raw(images, K=frames.K[:, [0, 2]]).numpy()[0]
    np.testing.assert_array_equal(out[[0, 2]], expected)
    assert (out[1, CONF_LOGIT] == INVALID_CONF_LOGIT).all()
    three = tiny_teacher.predict(frames)[0]
    assert np.abs(three[0, LOG_Z] - out[0, LOG_Z]).max() > 1e-4  # the views do attend to each other


def test_rays_are_the_frames_known_K(tiny_teacher: DA3Teacher) -> None:
    frames = _frames(2, 3, size=40)
    frames.K[1, 2, 0, 0] = 33.0
    out = tiny_teacher.predict(frames)
    for b in range(2):
        for v in range(3):
            np.testing.assert_array_equal(out[b, v, :2], ray_map(frames.K[b, v], 40, 40))
    assert not np.array_equal(out[1, 2, 0], out[0, 2, 0])


def test_resizing_keeps_pixel_centres_and_scales_K(monkeypatch: pytest.MonkeyPatch) -> None:
    """The network runs at the resolution: the input resized there, K scaled for the camera
    encoder, the outputs resized back to the input's size, every resize pixel-centre aligned
    (a map linear in the continuous pixel coordinate stays linear in the other image's)."""
    teacher = DA3Teacher.random_init(TINY, seed=2, resolution=70, condition_on_cameras=True)
    H, W = 30, 42  # not multiples of 14: runs at 50 x 70 -> 56 x 70
    assert network_size(H, W, 70) == (56, 70)
    seen: dict[str, torch.Tensor] = {}
    normalise, cam_enc, forward = teacher.net.normalise, teacher.net.cam_enc.forward, teacher.net.forward

    def seen_image(x: torch.Tensor) -> torch.Tensor:
        seen["image"] = x.clone()
        return normalise(x)

    def seen_K(w2c: torch.Tensor, K: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        seen["K"] = K.clone()
        return cam_enc(w2c, K, size)

    def linear_log_depth(x, w2c=None, intrinsics=None, predict_intrinsics=False):
        out = forward(x, w2c, intrinsics, predict_intrinsics)
        h, w = x.shape[-2:]
        u = ((torch.arange(w) + 0.5) / w).expand(*x.shape[:2], h, w)  # the continuous column, 0..1
        return type(out)(log_depth=u, conf_logit=out.conf_logit, intrinsics=out.intrinsics)

    monkeypatch.setattr(teacher.net, "normalise", seen_image)
    monkeypatch.setattr(teacher.net.cam_enc, "forward", seen_K)
    monkeypatch.setattr(teacher.net, "forward", linear_log_depth)
    ramp = ((torch.arange(W) + 0.5) / W).float()
    images = ramp.expand(1, 2, 3, H, W).contiguous()
    K, c2w = _cameras(2, 30)
    out = teacher.predict_raw(images, K=K, c2w=c2w)
    assert out.shape == (1, 2, 4, H, W)
    image = seen["image"]
    assert image.shape[-2:] == (56, 70)
    expected_in = (torch.arange(70) + 0.5) / 70
    torch.testing.assert_close(image[0, 0, 20, 5:-5], expected_in[5:-5], atol=1e-5, rtol=0)
    torch.testing.assert_close(seen["K"][0].double(), torch.from_numpy(K[0] * np.array([[70 / W], [56 / H], [1.0]])), atol=1e-5, rtol=0)
    torch.testing.assert_close(out[0, 0, LOG_Z, 10, 3:-3], ((torch.arange(W) + 0.5) / W)[3:-3], atol=1e-5, rtol=0)
    np.testing.assert_array_equal(out[0, 1, :2].numpy(), ray_map(K[0, 1], H, W))


def test_conditioning_needs_poses(tiny_teacher: DA3Teacher) -> None:
    frames = _frames(1, 2)
    teacher = DA3Teacher(tiny_teacher.net, checkpoint_sha256=None, resolution=56, condition_on_cameras=True)
    with pytest.raises(TeacherError, match="needs the frames' camera poses"):
        teacher.predict(TeacherBatch(frames.rgb, frames.K, None, frames.valid))
    with pytest.raises(TeacherError, match="needs each view's K and camera-to-world pose"):
        teacher.predict_raw(torch.rand(1, 2, 3, 56, 56), K=frames.K)
    mirrored = frames.c2w.copy()
    mirrored[0, 1, :, 0] *= -1
    with pytest.raises(TeacherError, match="mirrored"):
        teacher.predict(TeacherBatch(frames.rgb, frames.K, None, frames.valid, mirrored))
    conditioned = teacher.predict(frames)
    assert np.abs(conditioned[0, :, LOG_Z] - tiny_teacher.predict(frames)[0, :, LOG_Z]).max() > 1e-3
    moved = frames.c2w.copy()
    moved[0, 1, :3, 3] *= 2.0  # another baseline: the normalised poses change
    assert np.abs(teacher.predict(TeacherBatch(frames.rgb, frames.K, None, frames.valid, moved)) - conditioned).max() > 1e-4


def test_seeded_init_and_info() -> None:
    a = DA3Teacher.random_init(TINY, seed=5, resolution=56)
    b = DA3Teacher.random_init(TINY, seed=5, resolution=56)
    c = DA3Teacher.random_init(TINY, seed=6, resolution=56)
    images = torch.rand(1, 2, 3, 56, 56, generator=torch.Generator().manual_seed(1))
    K = _cameras(2)[0]
    assert torch.equal(a.predict_raw(images, K=K), b.predict_raw(images, K=K))
    assert not torch.equal(a.predict_raw(images, K=K), c.predict_raw(images, K=K))
    info = a.info
    assert info.name == "da3" and info.random_init and info.checkpoint_sha256 is None and info.licence is None
    assert info.version.startswith("g3vla-da3 1 (") and "depth-anything-3 0.1.1" in info.version
    assert info.config["resolution"] == 56 and info.config["condition_on_cameras"] is False
    assert info.config["compute_dtype"] == "float32" and info.config["preset"] == "tiny"
    assert info.config["out_layers"] == list(TINY.out_layers)
    assert PLUGIN.describe({"random_init": True, "teacher_size": "tiny", "da3_resolution": 56}, BuildTarget()) == a.info


def test_bf16_autocast_runs_the_backbone_in_bf16_and_the_rest_in_fp32() -> None:
    teacher = DA3Teacher.random_init(TINY, seed=0, dtype=torch.bfloat16, resolution=56, condition_on_cameras=True)
    seen: dict[str, torch.dtype] = {}
    for name, module in (
        ("block", teacher.net.backbone.pretrained.blocks[4].attn.qkv),
        ("head", teacher.net.head.scratch.output_conv2),
        ("cam_enc", teacher.net.cam_enc),
    ):
        module.register_forward_hook(lambda _m, _i, out, name=name: seen.__setitem__(name, out.dtype))
    images = torch.rand(1, 2, 3, 56, 56, generator=torch.Generator().manual_seed(2))
    K, c2w = _cameras(2)
    low = teacher.predict_raw(images, K=K, c2w=c2w)
    assert seen == {"block": torch.bfloat16, "head": torch.float32, "cam_enc": torch.float32}
    teacher.dtype = torch.float32
    high = teacher.predict_raw(images, K=K, c2w=c2w)
    assert (low[:, :, LOG_Z] - high[:, :, LOG_Z]).abs().max() < 0.1 * high[:, :, LOG_Z].abs().max()


def test_rejects_bad_images(tiny_teacher: DA3Teacher) -> None:
    with pytest.raises(ValueError, match=r"expected \(B, V, H, W, 3\) uint8"):
        tiny_teacher.predict(TeacherBatch(np.zeros((1, 2, 56, 56, 3), np.float32), np.zeros((1, 2, 3, 3)), None, np.ones((1, 2), bool)))
    with pytest.raises(ValueError, match=r"expected images \(B, V, 3, H, W\)"):
        tiny_teacher.predict_raw(torch.rand(2, 3, 56, 56))
