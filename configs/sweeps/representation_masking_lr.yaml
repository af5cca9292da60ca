# W&B sweep over representation, masking strength and learning rate (0.8B backbone):
#   wandb sweep configs/sweeps/representation_masking_lr.yaml   # prints the sweep id
#   wandb agent <entity>/<project>/<sweep id>                   # on each GPU machine
# The agent renders ${args} as --key=value, i.e. ordinary LightningCLI overrides.
program: clap_lightning
project: clap_lightning
method: grid
# The closed-loop success of the paper config's rollout at the run's end (callbacks.LiberoRolloutCallback);
# val/action_l1, val/loss (the held-out demos) are logged beside it.
metric:
  name: rollout/success
  goal: maximize
parameters:
  model.representation:
    values:
      - clap_lightning.representations.ClapRepresentation
      - clap_lightning.representations.Vla0Representation
  model.representation.init_args.mask_p_max:
    values: [0.0, 0.2, 0.4]
  model.optimizer.init_args.lr:
    values: [2.0e-6, 5.0e-6, 1.0e-5]
command:
  - ${env}
  - python
  - -m
  - clap_lightning
  - fit
  - --config
  - configs/qwen3_5-0.8b-clap.yaml
  - --config
  - configs/loggers/wandb.yaml
  - ${args}
