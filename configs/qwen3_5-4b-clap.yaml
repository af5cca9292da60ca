# Qwen3.5-4B, CLAP (think template + integers): the paper's recipe, configs/paper/base.yaml (what the nine paper
# configs share), then the overlays listed under `config:`, then this file's keys.
#   python -m clap_lightning fit --config configs/qwen3_5-4b-clap.yaml
config: [paper/base.yaml, paper/4b.yaml]
trainer:
  default_root_dir: runs/qwen3_5-4b-clap
