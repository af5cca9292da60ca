# Qwen3.5-0.8B, VLA-0 (bare integers): the paper's recipe, configs/paper/base.yaml (what the nine paper configs
# share), then the overlays listed under `config:`, then this file's keys.
#   python -m clap_lightning fit --config configs/qwen3_5-0.8b-vla0.yaml
config: [paper/base.yaml, paper/vla0.yaml]
trainer:
  default_root_dir: runs/qwen3_5-0.8b-vla0
