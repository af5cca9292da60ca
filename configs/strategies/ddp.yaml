# Data-parallel training (the paper: 8 GPUs x batch 16 = 128 per step), added as a second config:
#   python -m clap_lightning fit --config configs/qwen3_5-0.8b-clap.yaml --config configs/strategies/ddp.yaml
# data.batch_size stays per GPU. The training sampler shards by rank itself (resumable), so every rank
# sees a disjoint slice of the same seeded order. Multi-node: set num_nodes and launch one process per
# node with torchrun or SLURM (README, "Run on many GPUs").
trainer:
  accelerator: gpu
  devices: 8
  num_nodes: 1
  strategy:
    class_path: lightning.pytorch.strategies.DDPStrategy
    init_args:
      # Every trainable weight gets a gradient each step (LoRA / freeze_vision weights are not trainable).
      find_unused_parameters: false
      gradient_as_bucket_view: true
