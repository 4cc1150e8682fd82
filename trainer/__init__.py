"""G3VLA trainer: geometric module, point head, gated distillation, two-stage curriculum.

Reads a teacher cache (through `cache_schemas`) joined with the LeRobot dataset it was built from,
and trains a policy (`small`, or LeRobot's PI0) under lambda_act L_act + lambda_distill L_distill
(docs/design.md, "Trainer"). One concept per module:

    rope.py            2D rotary position helpers
    layers.py          attention, MLP, LayerScale and the pre-norm transformer block
    prope.py           projective positional encoding (PRoPE) for cross-view attention
    ray_embedding.py   intrinsic-conditioned ray map -> patch-token embedding
    fusion.py          the geometric module: ray embedding, frame attention, cross-view PRoPE attention
    point_head.py      the training-only dense point head
    losses.py          gated distillation loss (paper eqs 5-6) and the flow-matching action loss
    video_frames.py    frames decoded from the LeRobot videos, converted as the pipeline does
    data.py            the training dataset (cache rows + LeRobot state, action chunk, task) and loader
    text.py            task-text tokenizers
    policies/          `small` and `pi0` behind one interface
    recipe.py          recipes (hyperparameters as data files in recipes/)
    curriculum.py      stages and which parameters train in each
    schedule.py        warmup + cosine learning rate
    checkpoint.py      safetensors checkpoints with optimizer and schedule state
    metrics.py         metrics.jsonl and loss.png
    train.py           the training loop
    cli.py             `g3vla-train`
"""
