# Size overlay: the paper's recipe (base.yaml) at Qwen3.5-4B, with gradient checkpointing (activations recomputed
# in the backward pass, to save memory).
model:
  backbone:
    init_args:
      size: 4B
      gradient_checkpointing: true
