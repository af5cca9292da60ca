"""Shared by the policy, tools and serving tests: a small checkpoint trained to reproduce smooth demonstrations,
its observations, and a live server on a free port.

A random-weight model's output degenerates into repeats, so decoding speed-ups are measured on a model that has
learnt its (smooth, robot-like) training chunks. Training is a plain loop over ``VLAModule.forward_loss`` (no
Trainer: seconds, not minutes), and the checkpoint is written in Lightning's format with the module's own
``on_save_checkpoint`` spec, so ``Policy.from_checkpoint`` reads it exactly as it reads one written by ``fit``.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np
import torch

INSTRUCTION = "put the bowl on the plate"


def smooth_episode(steps: int, seed: int) -> np.ndarray:
    """Sinusoidal deltas per dimension (robot actions are smooth), gripper -1 then +1."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps)[:, None]
    phase, freq = rng.uniform(0, 2 * np.pi, (1, 7)), rng.uniform(0.05, 0.15, (1, 7))
    actions = 0.6 * np.sin(freq * t + phase)
    actions[:, 6] = np.where(np.arange(steps) >= steps // 2, 1.0, -1.0)
    return actions.astype(np.float32)


def write_smooth_data(
    folder: str | Path, episodes: int = 2, steps: int = 12, instruction: str = INSTRUCTION
) -> str:
    """A LIBERO-format HDF5 file of smooth episodes (the conftest writer, random 32 px frames)."""
    from tests.conftest import write_libero_hdf5

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    file = folder / f"KITCHEN_SCENE1_{instruction.replace(' ', '_')}_demo.hdf5"
    write_libero_hdf5(file, [smooth_episode(steps, s) for s in range(episodes)], instruction=instruction)
    return str(folder)


def train_checkpoint(
    folder: str | Path,
    representation: str = "clap",
    steps: int = 60,
    samples: int = 3,
    lr: float = 3e-3,
    image_size: int = 64,
) -> str:
    """Train the tiny backbone on a few chunks of smooth data and write ``model.ckpt``; returns its path (cached)."""
    from backbones import TinyBackbone
    from clap_lightning.data import ActionChunkDataModule, LiberoHdf5Source
    from clap_lightning.module import VLAModule
    from clap_lightning.observation import ImagePreprocessing
    from clap_lightning.representations import ClapRepresentation, Vla0Representation

    folder = Path(folder)
    path = folder / "model.ckpt"
    if path.is_file():
        return str(path)
    data = write_smooth_data(folder / "data")
    rep = ClapRepresentation(max_think_tokens=24) if representation == "clap" else Vla0Representation()
    datamodule = ActionChunkDataModule(
        LiberoHdf5Source([data]),
        image=ImagePreprocessing(image_size=image_size),
        num_workers=0,
        cache_stats=False,
    )
    datamodule.setup("fit")
    torch.manual_seed(0)
    module = VLAModule(TinyBackbone(), rep)
    module.metadata = datamodule.metadata()
    from clap_lightning.data.dataset import ChunkDataset

    # Centre crop, no jitter: the model memorises exactly the inputs a policy will see.
    dataset = ChunkDataset(datamodule.source, [0], rep.horizon, datamodule.image, train=False)
    picks = np.linspace(0, len(dataset) // 2 - 1, samples).round().astype(int)
    batch = module.collator(train=False)([dataset[int(i)] for i in picks])
    optimizer = torch.optim.AdamW(module.parameters(), lr=lr, weight_decay=0.0)
    module.train()
    for _ in range(steps):
        loss, _, _ = module.forward_loss(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    module.eval()
    checkpoint = {"state_dict": module.state_dict()}
    module.on_save_checkpoint(checkpoint)
    folder.mkdir(parents=True, exist_ok=True)
    staging = folder / f".model.ckpt.{os.getpid()}"
    torch.save(checkpoint, staging)
    os.replace(staging, path)
    return str(path)


def stream_observations(data_folder: str | Path, episode: int = 0, steps: range | None = None):
    """Consecutive observations of one demonstration episode (a stream, as a rollout queries them)."""
    from clap_lightning.data import LiberoHdf5Source
    from clap_lightning.observation import Observation

    source = LiberoHdf5Source([str(data_folder)])
    info = source.episodes()[episode]
    steps = steps if steps is not None else range(info.length)
    observations = []
    for step in steps:
        agentview, wrist = source.frames(episode, step)
        observations.append(Observation(agentview, wrist, info.instruction))
    return observations


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serving(app, port: int):
    """A real uvicorn serving ``app`` on 127.0.0.1:``port`` in a daemon thread, until the block ends."""
    import threading
    import time

    import uvicorn

    instance = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=instance.run, daemon=True)
    thread.start()
    deadline = time.time() + 60
    while not instance.started:
        if time.time() > deadline or not thread.is_alive():
            raise RuntimeError("the test server did not start")
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        instance.should_exit = True
        thread.join(timeout=30)
