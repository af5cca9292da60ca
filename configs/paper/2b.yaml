# Size overlay: the paper's recipe (base.yaml) at Qwen3.5-2B.
model:
  backbone:
    init_args:
      size: 2B
