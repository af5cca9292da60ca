"""``python -m clap_lightning make-tiny-model``: a tiny random checkpoint folder, built offline.

The builder is the command: ``clap_lightning.tiny.make_tiny_model`` (its signature and docstring are the
command's options and ``--help``).
"""

from __future__ import annotations

from clap_lightning.tiny import make_tiny_model

__all__ = ["make_tiny_model"]
