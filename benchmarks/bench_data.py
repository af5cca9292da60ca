"""The training data path on one core: samples per second from LIBERO HDF5 frames to a collated batch.

Stages, timed in one process with one torch thread (what each DataLoader worker does): reading a step's two
camera frames from the file (gzip chunks), the image preprocessing of training (random crop, colour jitter,
tiling), with each image backend side by side (``kornia``, the default, and ``torch``), and the collation of a
batch (the representation's text, tokenization, the image processor's patches). Prints samples/s of each stage
and of the whole path, against the target of 200 samples/s per core::

    python benchmarks/bench_data.py --files '[data/simulator_demos]' [--samples 256] [--batch_size 4]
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
    backends: list[str] = ["kornia", "torch"],  # noqa: B006
) -> dict:
    """Time each stage of the data path over ``samples`` training samples; print and return samples/s.

    Args:
        files: LIBERO-format HDF5 files or folders (e.g. the quickstart's recorded demos).
        samples: samples timed (consecutive steps, cycling over the episodes).
        batch_size: samples per collated batch.
        image_size: the preprocessing's output side (the quickstart's 128).
        state: put the robot state in the prompt (the quickstart's setting).
        backends: the image preprocessing backends to time (``ImagePreprocessing.backend``).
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

    datamodule = ActionChunkDataModule(
        source, horizon=8, image=image, num_workers=0, state=state, cache_stats=False
    )
    datamodule.setup("fit")
    module.metadata = datamodule.metadata()
    collate = module.collator(train=True)
    picks = [int(i) for i in np.linspace(0, len(dataset) - 1, samples).round()]

    start = time.perf_counter()
    frames = [source.frames(*dataset.index[i]) for i in picks]
    read_s = time.perf_counter() - start
    rates = {"read frames": samples / read_s}
    items = None
    item_s = {}
    for backend in backends:
        prep = preprocessing(backend)
        start = time.perf_counter()
        for a, w in frames:
            prep(a, w, train=True)
        rates[f"preprocess (crop, jitter), {backend}"] = samples / (time.perf_counter() - start)
        dataset.image = prep
        items = [dataset[i] for i in picks[:8]]  # warm-up
        start = time.perf_counter()
        items = [dataset[i] for i in picks]
        item_s[backend] = time.perf_counter() - start
        rates[f"dataset item (read + preprocess), {backend}"] = samples / item_s[backend]
    start = time.perf_counter()
    for b in range(0, len(items), batch_size):
        collate(items[b : b + batch_size])
    collate_s = time.perf_counter() - start
    rates[f"collate (batches of {batch_size})"] = samples / collate_s
    for backend in backends:
        rates[f"whole path (item + collate), {backend}"] = samples / (item_s[backend] + collate_s)
    print(f"data path on one core, {samples} samples of {image_size} px frames ({files}):")
    for name, rate in rates.items():
        print(f"  {name:36s} {rate:8.1f} samples/s")
    for backend in backends:
        whole = rates[f"whole path (item + collate), {backend}"]
        verdict = "met" if whole >= TARGET else "not met"
        print(f"  target {TARGET:.0f} samples/s per core, {backend}: {whole / TARGET:.2f}x of it ({verdict})")
    return rates


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(bench_data, as_positional=False)
