"""Tools above the policy: the latency benchmark, export to a plain HF folder with its model card, the
open-loop chunk error (the policy and its decoding are ``clap_lightning.policy``, below them)."""
