"""Pi3XNet and Pi3XTeacher on the tiny configuration, plus the full key layout on the meta device."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cache_schemas.format import CHANNELS
from teacher.base import TeacherBatch
from teacher.pi3x import Pi3XConfig, Pi3XNet, Pi3XTeacher, local_points
from teacher.pi3x.rope import apply_rope_2d, token_positions

TINY = Pi3XConfig.tiny()


@pytest.fixture(scope="module")
def net() -> Pi3XNet:
    torch.manual_seed(0)
    return Pi3XNet(TINY).eval()


@pytest.mark.parametrize("size", [(224, 224), (112, 168)])
def test_output_shape(net: Pi3XNet, size: tuple[int, int]) -> None:
    with torch.no_grad():
        out = net(torch.rand(2, 3, *size))
    assert out.shape == (2, 4, *size)
    assert out.dtype == torch.float32 and torch.isfinite(out).all()


def test_rejects_size_not_multiple_of_patch(net: Pi3XNet) -> None:
    with pytest.raises(ValueError, match="multiple of the patch size"):
        net(torch.rand(1, 3, 224, 225))


def test_frame_output_independent_of_batch(net: Pi3XNet) -> None:
    torch.manual_seed(1)
    frames = torch.rand(4, 3, 112, 112)
    with torch.no_grad():
        alone = net(frames[2:3])
        together = net(frames)
    torch.testing.assert_close(together[2:3], alone, atol=1e-5, rtol=0)


def test_local_points_against_independent_computation() -> None:
    rng = np.random.default_rng(0)
    raw = rng.normal(size=(2, 4, 5, 6)).astype(np.float32)
    raw[0, 2, 0, 0] = 20.0  # above upstream's clamp of log z at 15
    points = local_points(torch.from_numpy(raw)).numpy()

    expected = np.empty((2, 3, 5, 6), dtype=np.float64)
    for b in range(2):
        for i in range(5):
            for j in range(6):
                x, y, log_z = (float(v) for v in raw[b, :3, i, j])
                z = np.exp(min(log_z, 15.0))
                expected[b, :, i, j] = (x * z, y * z, z)
    np.testing.assert_allclose(points, expected, rtol=1e-5)


def test_rope_scores_depend_only_on_relative_position() -> None:
    torch.manual_seed(2)
    q, k = torch.randn(1, 2, 6, 16), torch.randn(1, 2, 6, 16)
    pos = torch.randint(0, 9, (6, 2))
    shifted = pos + torch.tensor([3, 5])
    scores = apply_rope_2d(q, pos, 100.0) @ apply_rope_2d(k, pos, 100.0).transpose(-1, -2)
    shifted_scores = apply_rope_2d(q, shifted, 100.0) @ apply_rope_2d(k, shifted, 100.0).transpose(-1, -2)
    torch.testing.assert_close(scores, shifted_scores, atol=1e-4, rtol=1e-4)
    # ... which no rotation at all would satisfy too: the scores do depend on the relative positions.
    assert (scores - q @ k.transpose(-1, -2)).abs().max() > 0.1
    moved_k = apply_rope_2d(q, pos, 100.0) @ apply_rope_2d(k, shifted, 100.0).transpose(-1, -2)
    assert (moved_k - scores).abs().max() > 0.1


def test_rope_turns_channel_pairs_by_hand() -> None:
    """D = 8, base 100: the y half turns pairs (0, 2) by y and (1, 3) by y / 10, the x half pairs
    (4, 6) by x and (5, 7) by x / 10 (pairs (i, i + D/4), angle pos * base^(-2i / (D/2)))."""
    eye = torch.eye(8).reshape(1, 1, 8, 8)  # token t is the unit vector on channel t
    y, x = 2.0, 5.0
    out = apply_rope_2d(eye, torch.tensor([[2, 5]] * 8), 100.0)[0, 0]
    expected = torch.zeros(8, 8)
    for first, second, angle in ((0, 2, y), (1, 3, y / 10), (4, 6, x), (5, 7, x / 10)):
        c, s = torch.cos(torch.tensor(angle)), torch.sin(torch.tensor(angle))
        expected[first, first], expected[first, second] = c, s  # e_first -> cos e_first + sin e_second
        expected[second, first], expected[second, second] = -s, c
    torch.testing.assert_close(out, expected, atol=1e-6, rtol=0)


def test_token_positions_layout() -> None:
    pos = token_positions(2, 3, num_special=5, device=torch.device("cpu"))
    assert pos[:5].eq(0).all()
    assert pos[5:].tolist() == [[1, 1], [1, 2], [1, 3], [2, 1], [2, 2], [2, 3]]


# Names and shapes of the released checkpoint, read from the state_dict of upstream's Pi3X
# (yyfz/Pi3 @ 9fa3ddb, pi3/models/pi3x.py) built on the meta device; a renamed module fails here.
OFFICIAL_KEYS = {
    "encoder.patch_embed.proj.weight": (1024, 3, 14, 14),
    "encoder.patch_embed.proj.bias": (1024,),
    "encoder.cls_token": (1, 1, 1024),
    "encoder.pos_embed": (1, 1370, 1024),
    "encoder.register_tokens": (1, 4, 1024),
    "encoder.blocks.0.norm1.weight": (1024,),
    "encoder.blocks.0.attn.qkv.weight": (3072, 1024),
    "encoder.blocks.0.attn.proj.bias": (1024,),
    "encoder.blocks.23.ls1.gamma": (1024,),
    "encoder.blocks.23.mlp.fc1.weight": (4096, 1024),
    "encoder.blocks.23.ls2.gamma": (1024,),
    "encoder.norm.bias": (1024,),
    "register_token": (1, 1, 5, 1024),
    "decoder.0.attn.q_norm.weight": (64,),
    "decoder.0.attn.k_norm.bias": (64,),
    "decoder.0.ls1.gamma": (1024,),
    "decoder.35.mlp.fc2.weight": (1024, 4096),
    "decoder.35.norm2.weight": (1024,),
    "point_decoder.projects.weight": (1024, 2048),
    "point_decoder.blocks.4.attn.qkv.weight": (3072, 1024),
    "point_decoder.linear_out.weight": (1024, 1024),
    "conf_decoder.blocks.0.mlp.fc1.bias": (4096,),
    "point_head.upsample_blocks.0.0.0.weight": (1026, 256, 2, 2),
    "point_head.upsample_blocks.0.0.1.weight": (256, 256, 3, 3),
    "point_head.upsample_blocks.0.1.layers.0.weight": (256,),
    "point_head.upsample_blocks.0.1.layers.2.weight": (512, 256, 3, 3),
    "point_head.upsample_blocks.0.2.layers.3.weight": (512,),
    "point_head.upsample_blocks.0.2.layers.5.weight": (256, 512, 3, 3),
    "point_head.upsample_blocks.2.0.0.weight": (130, 64, 2, 2),
    "point_head.output_block.0.0.weight": (32, 66, 3, 3),
    "point_head.output_block.0.2.weight": (2, 32, 1, 1),
    "point_head.output_block.1.2.weight": (1, 32, 1, 1),
    "conf_head.output_block.0.2.bias": (1,),
}
# Upstream's counts for the built modules: encoder 343, decoder 648, register_token 1,
# point/conf decoder 64 each, point head 68, conf head 64.
OFFICIAL_BUILT_KEY_COUNT = 1252
OFFICIAL_BUILT_PARAMS = 906_623_396


def test_full_config_key_names_and_shapes() -> None:
    with torch.device("meta"):
        full = Pi3XNet(Pi3XConfig.full())
    shapes = {name: tuple(t.shape) for name, t in full.state_dict().items()}
    for name, shape in OFFICIAL_KEYS.items():
        assert shapes.get(name) == shape, name
    assert len(shapes) == OFFICIAL_BUILT_KEY_COUNT
    assert sum(t.numel() for t in full.parameters()) == OFFICIAL_BUILT_PARAMS
    assert "encoder.mask_token" not in shapes  # pi3X deletes it
    assert not [n for n in shapes if n.startswith(("camera_", "metric_", "depth_", "ray_", "pose_"))]


def test_teacher_predict_matches_predict_raw_and_gates_invalid_views() -> None:
    teacher = Pi3XTeacher.random_init(TINY, device="cpu", seed=3, batch_size=2)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, size=(3, 112, 112, 3), dtype=np.uint8)
    valid = np.array([True, False, True])
    # Three frames of one view, and the same three views as one frame of three views.
    out = teacher.predict(TeacherBatch(rgb=rgb[:, None], K=np.tile(np.eye(3), (3, 1, 1, 1)), depth=None, valid=valid[:, None]))[:, 0]
    as_views = teacher.predict(TeacherBatch(rgb=rgb[None], K=np.tile(np.eye(3), (1, 3, 1, 1)), depth=None, valid=valid[None]))[0]
    np.testing.assert_array_equal(out, as_views)

    assert out.shape == (3, len(CHANNELS), 112, 112) and out.dtype == np.float32
    images = torch.from_numpy(rgb[valid]).permute(0, 3, 1, 2).float() / 255.0
    np.testing.assert_allclose(out[valid], teacher.predict_raw(images).numpy(), atol=1e-6)
    gate = 1.0 / (1.0 + np.exp(-out[1, CHANNELS.index("conf_logit")]))
    assert (gate < 0.1).all()


def test_teacher_info_and_seeded_init() -> None:
    a = Pi3XTeacher.random_init(TINY, device="cpu", seed=5)
    b = Pi3XTeacher.random_init(TINY, device="cpu", seed=5)
    assert a.info.name == "pi3x" and a.info.random_init and a.info.checkpoint_sha256 is None
    assert a.info.config["decoder_depth"] == TINY.decoder_depth
    assert a.info.config["head_channels"] == list(TINY.head_channels)
    assert a.info.config["compute_dtype"] == "float32"
    images = torch.rand(1, 3, 112, 112)
    assert torch.equal(a.predict_raw(images), b.predict_raw(images))
    assert not torch.equal(a.predict_raw(images), Pi3XTeacher.random_init(TINY, device="cpu", seed=6).predict_raw(images))


def test_bf16_autocast_runs_transformers_in_bf16_and_heads_in_fp32() -> None:
    teacher = Pi3XTeacher.random_init(TINY, device="cpu", seed=0, dtype=torch.bfloat16)
    seen: dict[str, torch.dtype] = {}

    def record(name: str, module: torch.nn.Module) -> None:
        def hook(_module: torch.nn.Module, _inputs: object, output: torch.Tensor) -> None:
            seen[name] = output.dtype

        module.register_forward_hook(hook)

    record("point_decoder", teacher.net.point_decoder)
    record("point_head", teacher.net.point_head.upsample_blocks[0])
    record("conf_head", teacher.net.conf_head.output_block[0])
    images = torch.rand(1, 3, 112, 112)
    low = teacher.predict_raw(images)
    assert seen == {"point_decoder": torch.bfloat16, "point_head": torch.float32, "conf_head": torch.float32}
    teacher.dtype = torch.float32
    high = teacher.predict_raw(images)
    assert (low - high).abs().max() < 0.1 * high.abs().max()


def test_output_channels_are_the_heads_outputs_in_cache_order(net: Pi3XNet) -> None:
    """ray_x, ray_y = the point head's raw xy, log_z = its raw z, conf_logit = the conf head's logit.
    (The teacher test compares predict with predict_raw, which holds with the channels in any order.)"""
    heads: dict[str, tuple[torch.Tensor, ...]] = {}
    hooks = [
        net.point_head.register_forward_hook(lambda m, i, o: heads.__setitem__("point", o)),
        net.conf_head.register_forward_hook(lambda m, i, o: heads.__setitem__("conf", o)),
    ]
    try:
        with torch.no_grad():
            out = net(torch.rand(2, 3, 112, 112, generator=torch.Generator().manual_seed(4)))
    finally:
        for h in hooks:
            h.remove()
    (xy, log_z), (conf,) = heads["point"], heads["conf"]
    assert CHANNELS == ("ray_x", "ray_y", "log_z", "conf_logit")
    assert xy.shape[1] == 2 and log_z.shape[1] == 1 and conf.shape[1] == 1
    torch.testing.assert_close(out[:, 0:2], xy, rtol=0, atol=0)
    torch.testing.assert_close(out[:, 2:3], log_z, rtol=0, atol=0)
    torch.testing.assert_close(out[:, 3:4], conf, rtol=0, atol=0)
    assert (out[:, 2] - out[:, 3]).abs().max() > 1e-3  # log z and confidence are told apart
