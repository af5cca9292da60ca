"""Robustness probe: does a checkpoint write its training chunks, and does it still when its inputs move a hair?

For every ``stride``-th step of the given LIBERO-format demos the policy decodes its chunk (greedy, constrained)
from the recorded observation, then from copies with one perturbation each; a chunk is *wrong* when its mean
absolute error against the demo's actions exceeds ``tolerance`` (in action units)::

    python benchmarks/bench_robustness.py --checkpoint runs/quickstart/checkpoints/last.ckpt \\
        --files '[data/simulator_demos/libero_spatial]'

Perturbations, side by side in one run: ``pixels`` (±1 level on 2 % of the third-person camera's pixels, what two
renders of one scene can differ by) and ``state`` (each state dimension −1, 0 or +1 bin of the checkpoint's
state statistics, the offset a chunk binned to 1/1000 of the range leaves; only for checkpoints trained with
``data.state``). A policy that memorised its demos writes them all at the clean inputs and loses them under the
state offset; closed loop, that offset appears after the first chunk.
"""

from __future__ import annotations

import numpy as np


def bench_robustness(
    checkpoint: str,
    files: list[str],
    stride: int = 8,
    copies: int = 2,
    tolerance: float = 0.05,
    seed: int = 0,
) -> dict:
    """Decode every ``stride``-th step clean and perturbed; print and return the wrong chunks per input kind.

    Args:
        checkpoint: trained checkpoint.
        files: LIBERO-format HDF5 files or folders (the demos the checkpoint was trained on, or others).
        stride: probe steps 0, stride, 2·stride, … of each demo (8: the steps a chunked policy is queried at).
        copies: perturbed copies per step and perturbation.
        tolerance: mean absolute error (action units) above which a chunk counts as wrong.
        seed: seed of the perturbations.
    """
    from clap_lightning.data import LiberoHdf5Source
    from clap_lightning.data.dataset import chunk_at
    from clap_lightning.observation import Observation
    from clap_lightning.policy import Policy

    policy = Policy.from_checkpoint(checkpoint, device="cpu")
    state_stats = policy.metadata.state_stats
    source = LiberoHdf5Source(files, units=policy.metadata.units)
    source.check()
    rng = np.random.default_rng(seed)
    if state_stats is not None:
        grid = policy.prompts.state_grid  # the prompt's state bins
        bin_width = (np.asarray(grid.stats.max) - np.asarray(grid.stats.min)) / grid.num_bins
    kinds = ["clean", "pixels"] + (["state"] if state_stats is not None else [])
    errors: dict[str, list[float]] = {kind: [] for kind in kinds}
    for episode, info in enumerate(source.episodes()):
        actions = source.actions(episode)
        states = source.states(episode) if state_stats is not None else None
        for step in range(0, len(actions), stride):
            agentview, wrist = source.frames(episode, step)
            state = None if states is None else states[step]
            batch, labels = [Observation(agentview, wrist, info.instruction, state=state)], ["clean"]
            for _ in range(copies):
                noisy = agentview.astype(np.int16)
                mask = rng.random(noisy.shape[:2]) < 0.02
                noisy[mask] += rng.choice(np.array([-1, 1], dtype=np.int16), size=(int(mask.sum()), 1))
                batch.append(
                    Observation(noisy.clip(0, 255).astype(np.uint8), wrist, info.instruction, state=state)
                )
                labels.append("pixels")
                if state is not None:
                    moved = state + rng.choice([-1, 0, 1], size=state.shape) * bin_width
                    batch.append(Observation(agentview, wrist, info.instruction, state=moved))
                    labels.append("state")
            target = chunk_at(actions, step, policy.horizon)
            for label, chunk in zip(labels, policy.act(batch), strict=True):
                errors[label].append(float(np.abs(chunk - target).mean()))
    summary = {}
    for kind in kinds:
        values = np.asarray(errors[kind])
        summary[kind] = {
            "chunks": len(values),
            "wrong": int((values > tolerance).sum()),
            "mean_l1": float(values.mean()),
        }
        print(
            f"{kind:>6}: {summary[kind]['wrong']:3d} of {len(values):3d} chunks wrong "
            f"(mean L1 {summary[kind]['mean_l1']:.4f})",
            flush=True,
        )
    return summary


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(bench_robustness, as_positional=False)
