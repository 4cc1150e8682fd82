"""`--policy pi0` on a reduced-size configuration of LeRobot's own PI0 classes (random weights; the
real one needs a GPU and the released checkpoint): the geometric module sits between the SigLIP
tower and PaliGemma's projector, PI0's flow-matching loss is LeRobot's, stage 1 leaves PI0
bit-identical, and a LeRobot-format checkpoint loads."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file, save_file
from support.trainer import run, tiny_recipe

from trainer.data import CacheTrainingDataset
from trainer.policies import build_policy
from trainer.recipe import recipe_from_dict

REDUCED = {
    "width": 32,
    "depth": 1,
    "mlp_dim": 64,
    "expert_width": 32,
    "expert_mlp_dim": 64,
    "head_dim": 8,
    "vision_width": 32,
    "vision_depth": 1,
    "vision_heads": 2,
    "vision_mlp_dim": 64,
}


def pi0_recipe(**changes) -> dict:
    recipe = tiny_recipe(
        policy="pi0", pi0={"random_init": True, "reduced": REDUCED, "dtype": "float32", "tokenizer_max_length": 16}, **changes
    )
    recipe.pop("small")
    return recipe


@pytest.fixture(scope="module")
def batch(trainer_cache):
    data = CacheTrainingDataset(trainer_cache, chunk_size=4)
    torch.manual_seed(0)
    policy = build_policy(recipe_from_dict(pi0_recipe()), data.spec)
    data.tokenizer = policy.tokenizer
    return data.spec, data.__getitems__([0, 7])


def test_pi0_is_lerobots_model_with_geometry_between_siglip_and_projector(batch):
    from lerobot.policies.pi0.modeling_pi0 import PI0Pytorch
    from transformers.models.siglip.modeling_siglip import SiglipVisionModel

    spec, b = batch
    torch.manual_seed(0)
    policy = build_policy(recipe_from_dict(pi0_recipe()), spec)
    assert type(policy.pi0) is PI0Pytorch
    paligemma = policy.pi0.paligemma_with_expert.paligemma
    assert isinstance(paligemma.model.vision_tower, SiglipVisionModel)
    # Full strength, so the geometry visibly changes the tokens it passes on.
    with torch.no_grad():
        for name, p in policy.geometry.named_parameters():
            if name.endswith("gamma") or "ray_embedding" in name:
                p.normal_(0, 0.5)

    seen = {}
    hooks = [
        paligemma.model.vision_tower.register_forward_hook(lambda m, i, o: seen.__setitem__("siglip", o.last_hidden_state)),
        policy.geometry.register_forward_hook(lambda m, i, o: seen.update(geometry_in=i[0], geometry_out=o)),
        paligemma.model.multi_modal_projector.register_forward_hook(lambda m, i, o: seen.update(projector_in=i[0], projector_out=o)),
        # PI0 runs its prefix through the PaliGemma layers itself; layer 0's input norm sees it first.
        paligemma.model.language_model.layers[0].input_layernorm.register_forward_pre_hook(lambda m, a: seen.setdefault("prefix", a[0])),
    ]
    out = policy(b)
    for h in hooks:
        h.remove()
    v, n = spec.num_views, seen["siglip"].shape[1]
    # All views encoded by SigLIP, fused, then projected; the projected tokens open PI0's prefix.
    assert torch.equal(seen["geometry_in"], seen["siglip"].reshape(2, v, n, -1))
    assert torch.equal(seen["projector_in"], seen["geometry_out"])
    assert not torch.allclose(seen["geometry_out"], seen["geometry_in"])
    prefix_images = seen["prefix"][:, : v * n]
    assert torch.allclose(prefix_images, seen["projector_out"].reshape(2, v * n, -1))
    # PI0's loss per chunk step, with gradients into PI0 and the geometry; the point head predicts per view.
    assert out.action_errors.shape == (2, spec.chunk_size) and torch.isfinite(out.action_errors).all()
    assert out.points.shape == (2, v, 3, 224, 224)
    out.action_errors.mean().backward()
    assert policy.pi0.action_out_proj.weight.grad is not None
    assert policy.geometry.global_block.attn.q.weight.grad.abs().sum() > 0
    assert policy.pi0.paligemma_with_expert.paligemma.model.vision_tower.vision_model.embeddings.patch_embedding.weight.grad is not None


@pytest.mark.slow
def test_pi0_stage_1_leaves_pi0_bit_identical(trainer_cache, tmp_path):
    recipe = pi0_recipe(stage1_steps=2, stage2_steps=1, checkpoint_every=100)
    data = CacheTrainingDataset(trainer_cache, chunk_size=4)
    torch.manual_seed(recipe["seed"])
    start = {k: v.clone() for k, v in build_policy(recipe_from_dict(recipe), data.spec).state_dict().items()}
    result = run(trainer_cache, tmp_path / "run", recipe)
    assert result.finished and all(torch.isfinite(torch.tensor(r["loss"])) for r in result.records)
    after1 = load_file(tmp_path / "run" / "checkpoints" / "step_0000002" / "model.safetensors")
    after2 = load_file(tmp_path / "run" / "checkpoints" / "step_0000003" / "model.safetensors")
    pi0_keys = [k for k in after1 if k.startswith("pi0.")]
    assert pi0_keys and all(torch.equal(after1[k], start[k]) for k in pi0_keys)
    assert any(not torch.equal(after1[k], start[k]) for k in after1 if k.startswith(("geometry.", "point_head.")))
    assert any(not torch.equal(after2[k], after1[k]) for k in pi0_keys)  # stage 2 trains PI0 too


def test_lerobot_format_checkpoint_loads(batch, tmp_path):
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi0.modeling_pi0 import PI0Pytorch
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    from trainer.policies.pi0 import ReducedSize, reduced_size

    spec, _ = batch
    config = PI0Config(chunk_size=4, n_action_steps=4, dtype="float32")
    torch.manual_seed(1)
    with reduced_size(ReducedSize(**REDUCED)):
        source = PI0Pytorch(config)
    # LeRobot's PI0Policy saves its PI0Pytorch under "model.".
    save_file({f"model.{k}": v.clone().contiguous() for k, v in source.state_dict().items()}, str(tmp_path / "model.safetensors"))
    config._save_pretrained(tmp_path)
    words = Tokenizer(models.WordLevel({"[PAD]": 0, "[UNK]": 1, "look": 2, "at": 3, "the": 4, "sphere": 5}, unk_token="[UNK]"))
    words.pre_tokenizer = pre_tokenizers.Whitespace()
    PreTrainedTokenizerFast(tokenizer_object=words, pad_token="[PAD]", unk_token="[UNK]").save_pretrained(tmp_path)

    recipe = pi0_recipe()
    recipe["pi0"] = {**recipe["pi0"], "random_init": False, "pretrained": str(tmp_path)}
    policy = build_policy(recipe_from_dict(recipe), spec)
    loaded = policy.pi0.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in source.state_dict().items())
    tokens, mask = policy.tokenizer(["look at the sphere"])
    assert tokens[0, :4].tolist() == [2, 3, 4, 5] and mask[0, :4].all()
