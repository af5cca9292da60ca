# The quickstart's recipe with the VLA-0 representation (the 56 integers only, no think span): the same demos,
# backbone, optimizer and schedule, in its own run folder. Layered on the quickstart:
#   python -m clap_lightning fit --config configs/quickstart.yaml --config configs/examples/quickstart_vla0.yaml
# Its checkpoint is what `bench` measures VLA-0's fast decoding on (docs/performance.md).
model:
  representation:
    class_path: clap_lightning.representations.Vla0Representation
    init_args:
      system_message: false
trainer:
  default_root_dir: runs/quickstart_vla0
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        dirpath: runs/quickstart_vla0/checkpoints
        filename: "{epoch}-{step}"
        every_n_epochs: 60
        save_last: true
        save_top_k: -1
    - class_path: callbacks.LiberoRolloutCallback
      init_args:
        selection:
          suites: [libero_spatial, libero_spatial_swap]
          task_ids: [0]
          episodes_per_task: 3
        every_n_epochs: 60
        num_workers: 0
        protocol:
          camera_size: 128
          hard_reset: false
