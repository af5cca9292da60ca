"""``python -m clap_lightning bench``: a checkpoint's decoding latency, each decoding path side by side."""

from __future__ import annotations


def bench(
    checkpoint: str,
    data: str | None = None,
    episode: int = 0,
    queries: int = 10,
    warmup: int = 1,
    batch_size: int = 1,
    max_draft: int = 12,
    device: str | None = None,
    threads: int | None = 1,
    output: str | None = None,
    compile: bool = False,
    stride: int = 1,
    start: int = 0,
) -> dict:
    """Measure decoding latency, forward passes and tokens/s of each decoding path.

    Args:
        checkpoint: a Lightning checkpoint from ``fit`` or a folder from ``export``.
        data: LIBERO-format HDF5 file or folder whose episode supplies the observations; None uses random frames.
        episode: the episode of ``data`` to walk.
        queries: measured queries (the paper: 10).
        warmup: unmeasured queries first (the paper: 1).
        batch_size: observations per query (consecutive frames; streams per row).
        max_draft: the fast decoder's longest draft.
        device: ``cpu``, ``cuda`` ...; None: CUDA when available, else the CPU (as in ``evaluate``).
        threads: torch CPU threads (None leaves torch's default).
        output: also write the results as JSON to this file.
        compile: the fast decoder's verification forwards through ``torch.compile`` (``generate`` stays eager).
            Graphs compile on first use of each chunk width: use enough ``warmup`` queries to meet them all, or
            the compilation lands in measured queries.
        stride: steps between the episode frames of consecutive queries (and of a batch's rows): 1 queries
            every step; the policy's action horizon queries where a policy executing whole chunks is queried.
            Stream drafts come from the previous query, so acceptance depends on it.
        start: the episode step of the first query (the first steps of a LIBERO episode barely move the
            robot: a walk from mid-episode measures a model that must follow the frames).
    """
    import torch

    from clap_lightning.policy import Policy
    from clap_lightning.tools.bench import bench_policy

    if threads is not None:
        torch.set_num_threads(threads)
    policy = Policy.from_checkpoint(
        checkpoint, device=Policy.default_device(device), max_draft=max_draft, compile=compile
    )
    return bench_policy(
        policy,
        data,
        episode,
        queries,
        warmup,
        batch_size,
        output=output,
        label=str(checkpoint),
        stride=stride,
        start=start,
    )
