# W&B sweep over the Qwen3.5 backbone size with CLAP-masked (random search over the learning rate):
#   wandb sweep configs/sweeps/backbone_size.yaml && wandb agent <entity>/<project>/<sweep id>
# 4B full fine-tunes want FSDP: add "--config configs/strategies/fsdp.yaml" to the command for it.
program: clap_lightning
project: clap_lightning
method: random
# The closed-loop success of the paper config's rollout at the run's end (callbacks.LiberoRolloutCallback);
# val/action_l1, val/loss (the held-out demos) are logged beside it.
metric:
  name: rollout/success
  goal: maximize
run_cap: 12
parameters:
  model.backbone.init_args.size:
    values: [0.8B, 2B, 4B]
  model.optimizer.init_args.lr:
    distribution: log_uniform_values
    min: 1.0e-6
    max: 2.0e-5
command:
  - ${env}
  - python
  - -m
  - clap_lightning
  - fit
  - --config
  - configs/qwen3_5-0.8b-clap-masked.yaml
  - --config
  - configs/loggers/wandb.yaml
  - ${args}
