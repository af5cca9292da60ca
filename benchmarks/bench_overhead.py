"""Lightning's step overhead: ``Trainer.fit`` against a bare PyTorch loop on the same batches and module.

Both run ``VLAModule``'s own loss, AdamW from its ``configure_optimizers`` and gradient clipping at 1.0 over the
same pre-collated batches (the data path is measured by ``bench_data.py``); Lightning also logs (TensorBoard,
every 10 steps) as a training run does. The runs alternate (bare, Lightning, bare, Lightning, ...) so a busy
machine slows both alike; the steps after the warm-up are timed. Prints seconds per step and the ratio against
the target of 1.05::

    python benchmarks/bench_overhead.py [--size small] [--steps 30] [--repeats 2]
"""

from __future__ import annotations

import tempfile
import time

TARGET = 1.05
"""Lightning's step time over the bare loop's, at most."""


def bench_overhead(
    size: str = "small", steps: int = 30, warmup: int = 5, repeats: int = 2, batch_size: int = 4
) -> dict:
    """Time ``steps`` training steps each way, ``repeats`` times alternately; print and return the ratio.

    Args:
        size: tiny model size (``micro``, ``small``) or a released one on a GPU.
        steps: timed steps per run (after ``warmup``).
        warmup: untimed steps first (allocation, the optimizer state).
        repeats: runs of each kind, alternating.
        batch_size: samples per step (the quickstart's 4).
    """
    import lightning as L
    import torch

    from backbones import TinyBackbone
    from benchmarks.bench_logits import random_batch
    from clap_lightning.module import VLAModule
    from clap_lightning.representations import ClapRepresentation

    torch.set_num_threads(1)

    def module() -> VLAModule:
        torch.manual_seed(0)
        return VLAModule(TinyBackbone(size=size), ClapRepresentation())

    # different random frames and chunks for every step; the metadata random_batch sets is the same each time
    template = module()
    data = [random_batch(template, batch_size, image_size=128, seed=i) for i in range(warmup + steps)]
    metadata = template.metadata
    del template

    def bare() -> float:
        m = module()
        m.metadata = metadata
        m.train()
        optimizer = m.configure_optimizers()
        start = 0.0
        for i, batch in enumerate(data):
            if i == warmup:
                start = time.perf_counter()
            loss = m.forward_loss(batch)[0]
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(m.parameters(), 1.0)
            optimizer.step()
        return (time.perf_counter() - start) / steps

    class Clock(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            if batch_idx == warmup:
                self.start = time.perf_counter()

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            self.end = time.perf_counter()

    def lightning() -> float:
        m, clock = module(), Clock()
        m.metadata = metadata
        with tempfile.TemporaryDirectory() as root:
            trainer = L.Trainer(
                accelerator="cpu", devices=1, max_steps=len(data), gradient_clip_val=1.0, log_every_n_steps=10,
                enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                num_sanity_val_steps=0, limit_val_batches=0, callbacks=[clock], default_root_dir=root,
            )  # fmt: skip
            loader = torch.utils.data.DataLoader(data, batch_size=None, shuffle=False)
            trainer.fit(m, train_dataloaders=loader)
        return (clock.end - clock.start) / steps

    times = {"bare PyTorch loop": [], "Lightning Trainer.fit": []}
    for _ in range(repeats):
        times["bare PyTorch loop"].append(bare())
        times["Lightning Trainer.fit"].append(lightning())
    means = {k: sum(v) / len(v) for k, v in times.items()}
    ratio = means["Lightning Trainer.fit"] / means["bare PyTorch loop"]
    print(
        f"training step, tiny {size}, batch {batch_size}, {steps} steps after {warmup} warm-up, {repeats} runs each:"
    )
    for name, mean in means.items():
        runs = ", ".join(f"{t:.3f}" for t in times[name])
        print(f"  {name:24s} {mean:.3f} s per step (runs: {runs})")
    verdict = "met" if ratio <= TARGET else "not met"
    print(f"  Lightning / bare: {ratio:.3f}x (target <= {TARGET}: {verdict})")
    return {"seconds": means, "ratio": ratio}


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(bench_overhead, as_positional=False)
