"""The training data path on one core: samples per second from LIBERO HDF5 frames to a collated batch.

Stages, timed in one process with one torch thread (what each DataLoader worker does): reading a step's two
camera frames from the file (gzip chunks), the image preprocessing of training (random crop, colour jitter,
tiling), with each image backend side by side (``torch``, the default, and ``kornia``, that of checkpoints
trained before it), and the collation of a batch (the representation's text, tokenization, the image patches),
through transformers' processor and through the fast Qwen-VL inputs side by side (``qwen_vl_inputs``). Prints samples/s of each stage
and of the whole path, against the target of 200 samples/s per core::

    python benchmarks/bench_data.py --files '[data/simulator_demos]' [--samples 256] [--batch_size 4] [--repeats 3]
"""

from __future__ import annotations

import time

TARGET = 200.0
"""Samples per second per core the data path should reach (4 dataloader workers then feed ≈ 800/s)."""


def bench_data(
    files: list[str] = ["data/simulator_demos"],  # noqa: B006 - shown by --help; never mutated
    samples: int = 256,
    batch_size: int = 4,
    image_size: int = 128,
    state: bool = True,
    backends: list[str] = ["torch", "kornia"],  # noqa: B006
    repeats: int = 3,
) -> dict:
    """Time each stage of the data path over ``samples`` training samples; print and return samples/s.

    Args:
        files: LIBERO-format HDF5 files or folders (e.g. the quickstart's recorded demos).
        samples: samples timed (consecutive steps, cycling over the episodes).
        batch_size: samples per collated batch.
        image_size: the preprocessing's output side (the quickstart's 128).
        state: put the robot state in the prompt (the quickstart's setting).
        backends: the image preprocessing backends to time (``ImagePreprocessing.backend``).
        repeats: runs of each stage; the fastest is reported.
    """
    import numpy as np
    import torch

    from backbones import TinyBackbone
    from clap_lightning.data import LiberoHdf5Source
    from clap_lightning.data.dataset import ChunkDataset
    from clap_lightning.module import VLAModule
    from clap_lightning.observation import ImagePreprocessing
    from clap_lightning.representations import ClapRepresentation

    torch.set_num_threads(1)
    source = LiberoHdf5Source(list(files))
    episodes = list(range(len(source.episodes())))

    def preprocessing(backend: str) -> ImagePreprocessing:
        return ImagePreprocessing(
            image_size=image_size,
            crop_scale=0.875,
            brightness=0.2,
            contrast=0.2,
            saturation=0.2,
            backend=backend,
        )

    image = preprocessing(backends[0])
    dataset = ChunkDataset(source, episodes, 8, image, train=True, state=state)
    module = VLAModule(TinyBackbone(size="small"), ClapRepresentation())
    from clap_lightning.data.datamodule import ActionChunkDataModule

    datamodule = ActionChunkDataModule(source, image=image, num_workers=0, state=state, cache_stats=False)
    datamodule.setup("fit")
    module.metadata = datamodule.metadata()
    collate = module.collator(train=True)
    picks = [int(i) for i in np.linspace(0, len(dataset) - 1, samples).round()]

    def best(work) -> float:
        """Seconds of ``work()``, the fastest of ``repeats`` runs (a shared machine only ever slows a run down)."""
        times = []
        for _ in range(repeats):
            begin = time.perf_counter()
            work()
            times.append(time.perf_counter() - begin)
        return min(times)

    frames = [source.frames(*dataset.index[i]) for i in picks]
    rates = {"read frames": samples / best(lambda: [source.frames(*dataset.index[i]) for i in picks])}
    for backend in backends:
        prep = preprocessing(backend)
        seconds = best(lambda prep=prep: [prep(a, w, train=True) for a, w in frames])
        rates[f"preprocess (crop, jitter), {backend}"] = samples / seconds
        dataset.image = prep
        rates[f"dataset item (read + preprocess), {backend}"] = samples / best(
            lambda: [dataset[i] for i in picks]
        )
    items = [dataset[i] for i in picks]
    batches = [items[b : b + batch_size] for b in range(0, len(items), batch_size)]
    processor_only = module.collator(train=True)
    processor_only.prompts._fast = None  # transformers' processor for every batch
    collate(batches[0])  # the first batch of a size is checked against the processor
    for name, collator in (("processor", processor_only), ("fast Qwen-VL inputs", collate)):
        seconds = best(lambda collator=collator: [collator(batch) for batch in batches])
        rates[f"collate, {name} (batches of {batch_size})"] = samples / seconds
    assert collate.prompts._fast is not None and collate.prompts._fast.enabled, (
        "the fast inputs were turned off"
    )
    spans = [picks[b : b + batch_size] for b in range(0, len(picks), batch_size)]
    for backend in backends:  # what a DataLoader worker does: items, then their batch
        dataset.image = preprocessing(backend)
        seconds = best(lambda: [collate([dataset[i] for i in span]) for span in spans])
        rates[f"whole path (item + collate), {backend}"] = samples / seconds
    print(f"data path on one core, {samples} samples of {image_size} px frames ({files}):")
    for name, rate in rates.items():
        print(f"  {name:46s} {rate:8.1f} samples/s")
    for backend in backends:
        whole = rates[f"whole path (item + collate), {backend}"]
        verdict = "met" if whole >= TARGET else "not met"
        print(f"  target {TARGET:.0f} samples/s per core, {backend}: {whole / TARGET:.2f}x of it ({verdict})")
    return rates


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(bench_data, as_positional=False)
