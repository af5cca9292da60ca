"""Tools above the policy: the latency benchmark, export to a plain HF folder with its model card, the
open-loop chunk error (decoding itself is ``clap_lightning.policy.decoding``, below the policy)."""
