"""Peak memory and time of one training step: logits at supervised positions only vs full-sequence logits.

Three variants: ``model(**batch, labels=...)`` (full B×T×V logits, the library default), the LM head at the
supervised positions only, and the same in chunks of 256 positions recomputed in the backward pass (the
module's default, ``loss_chunk_size``).

Runs the variants side by side at Qwen3.5's real vocabulary size (248,320 rows in the LM head) and prints the
ratios: on the tiny architecture by default, or at a released size with random weights (``--size 0.8B``, also
``--dtype bfloat16`` and ``--gradient-checkpointing``). Each variant runs in its own process so peak memory is its
own: on CUDA ``torch.cuda.max_memory_allocated`` above the memory held before the step, on Linux CPUs the peak RSS
(VmHWM, reset before the measured steps) above the RSS before them, with glibc's mmap threshold fixed at 128 KiB in
the variant's process (``MALLOC_MMAP_THRESHOLD_``) so that freed tensors leave the RSS: with its default, growing
threshold the gradients of the warm-up step stay resident and later steps reuse them unseen. Tokens/s counts every
token of the batch (image tokens included). MFU and HFU count each part over the rows it sees (``flops.py``: the
decoder per text position, the vision tower per patch, the LM head where logits are computed; HFU adds the forward
that gradient checkpointing recomputes), over ``--peak-tflops`` or the exact device's dense peak; an unknown device
prints no MFU.

    python benchmarks/bench_logits.py [--batch-size 4] [--steps 3] [--vocab-size 248320] [--size 0.8B]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

from benchmarks.flops import peak_tflops


def random_batch(module, batch_size: int, image_size: int = 224, seed: int = 0):
    """A collated training batch of random frames and chunks (one instruction); sets ``module.metadata``."""
    from clap_lightning.actions import ActionStats
    from clap_lightning.data.datamodule import DataMetadata
    from clap_lightning.observation import ImagePreprocessing
    from clap_lightning.template import ActionUnits

    rng = np.random.default_rng(seed)
    module.metadata = DataMetadata(
        ActionStats((-1.0,) * 7, (1.0,) * 7), ActionUnits(), ImagePreprocessing(image_size=image_size)
    )
    prep = module.metadata.image
    samples = []
    for i in range(batch_size):
        frames = rng.integers(0, 255, (1, 128, 128, 3), dtype=np.uint8)
        import torch

        samples.append(
            {
                "image": prep.batch(frames, frames)[0],
                "instruction": "put the black bowl on the plate",
                "actions": torch.from_numpy(rng.uniform(-1, 1, (8, 7)).astype(np.float32)),
                "name": f"bench:{i}",
            }
        )
    return module.collator(train=True)(samples)


def _rss(field: str) -> int:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"/proc/self/status has no {field}")


def run_variant(
    variant: str,
    batch_size: int,
    steps: int,
    vocab_size: int,
    size: str = "micro",
    dtype: str = "float32",
    gradient_checkpointing: bool = False,
) -> dict:
    import torch

    from backbones import TinyBackbone
    from clap_lightning.module import VLAModule
    from clap_lightning.representations import ClapRepresentation
    from clap_lightning.tiny.real_sizes import REAL_SIZES

    torch.manual_seed(0)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    chunk = 256 if variant == "chunked" else None
    backbone = TinyBackbone(
        size=size,
        vocab_size=None if size in REAL_SIZES else vocab_size,
        dtype=dtype,
        gradient_checkpointing=gradient_checkpointing,
    )
    module = VLAModule(backbone, ClapRepresentation(), loss_chunk_size=chunk).to(device)
    batch = {k: v.to(device) for k, v in random_batch(module, batch_size).items()}
    inputs = {
        k: batch[k]
        for k in ("input_ids", "attention_mask", "pixel_values", "image_grid_thw", "mm_token_type_ids")
    }
    optimizer = torch.optim.AdamW(module.parameters(), lr=1e-6)

    def step() -> float:
        if variant in ("supervised", "chunked"):
            loss = module.forward_loss(batch)[0]
        else:
            loss = module.backbone.model(**inputs, labels=batch["labels"]).loss
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return loss.item()

    step()  # warm-up (allocates optimizer state)
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    else:
        base = _rss("VmRSS")
        with open("/proc/self/clear_refs", "w") as handle:  # resets the peak-RSS counter (VmHWM)
            handle.write("5")
    start = time.perf_counter()
    losses = [step() for _ in range(steps)]
    if device == "cuda":
        torch.cuda.synchronize()
        peak = torch.cuda.max_memory_allocated() - base
    else:
        peak = _rss("VmHWM") - base
    seconds = (time.perf_counter() - start) / steps
    tokens = int(batch["attention_mask"].sum())
    supervised = int((batch["labels"] != -100).sum())
    from benchmarks.flops import step_flops

    head_positions = supervised if variant in ("supervised", "chunked") else int(inputs["input_ids"].numel())
    counted = step_flops(module.backbone.model, inputs, head_positions, gradient_checkpointing)
    return {
        **counted,
        "variant": variant,
        "parameters": sum(p.numel() for p in module.parameters()),
        "tokens_per_s": tokens / seconds,
        "seconds": seconds,
        "peak_bytes": peak,
        "loss": losses[-1],
        "tokens": tokens,
        "supervised_tokens": supervised,
        "device": device,
    }


def compare(
    batch_size: int = 4,
    steps: int = 3,
    vocab_size: int = 248320,
    size: str = "micro",
    dtype: str = "float32",
    gradient_checkpointing: bool = False,
    variants: tuple[str, ...] = ("full", "supervised", "chunked"),
    peak: float | None = None,
) -> dict:
    """Run each variant in its own process; return their rows (and MFU where the peak is known)."""
    results = {}
    for variant in variants:
        command = [
            sys.executable, __file__, "--variant", variant, "--batch-size", str(batch_size),
            "--steps", str(steps), "--vocab-size", str(vocab_size), "--size", size, "--dtype", dtype,
        ]  # fmt: skip
        if gradient_checkpointing:
            command.append("--gradient-checkpointing")
        env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": str(128 * 1024)}  # RSS then follows live CPU tensors
        done = subprocess.run(command, capture_output=True, text=True, env=env)
        if done.returncode != 0:
            raise RuntimeError(f"bench_logits variant {variant!r} failed:\n{done.stderr[-3000:]}")
        row = json.loads(done.stdout.strip().splitlines()[-1])
        device_peak = peak if peak is not None else peak_tflops(row.get("device_name", ""), dtype)
        for name, flops in (("mfu", row["model_flops"]), ("hfu", row["hardware_flops"])):
            row[name] = None if device_peak is None else flops / row["seconds"] / (device_peak * 1e12)
        results[variant] = row
    return results


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--vocab-size", type=int, default=248320)
    parser.add_argument("--size", default="micro", help="tiny size, or a released one: 0.8B, 2B, 4B")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    parser.add_argument("--gradient-checkpointing", action="store_true")
    parser.add_argument("--peak-tflops", type=float, default=None, help="device peak for MFU")
    parser.add_argument(
        "--variants", nargs="+", default=["full", "supervised", "chunked"], help="the variants to compare"
    )
    parser.add_argument("--variant", choices=["supervised", "chunked", "full"], help=argparse.SUPPRESS)
    return parser


def main() -> None:
    args = build_parser().parse_args()
    if args.variant:  # child process
        import torch

        torch.set_num_threads(max(1, torch.get_num_threads()))
        row = run_variant(
            args.variant, args.batch_size, args.steps, args.vocab_size, args.size, args.dtype,
            args.gradient_checkpointing,
        )  # fmt: skip
        row["device_name"] = torch.cuda.get_device_name() if row["device"] == "cuda" else "cpu"
        print(json.dumps(row))
        return
    results = compare(
        args.batch_size, args.steps, args.vocab_size, args.size, args.dtype, args.gradient_checkpointing,
        variants=tuple(dict.fromkeys(["full", *args.variants])), peak=args.peak_tflops,
    )  # fmt: skip
    f = results["full"]
    print(
        f"device {f['device_name']}, size {args.size} ({f['parameters'] / 1e6:.1f} M parameters), {args.dtype}, "
        f"vocab {args.vocab_size}, batch {args.batch_size}, {f['tokens']} tokens ({f['supervised_tokens']} "
        f"supervised), gradient checkpointing {'on' if args.gradient_checkpointing else 'off'}, mean of "
        f"{args.steps} steps; {f['text_parameters'] / 1e6:.1f} M decoder weights over {f['text_positions']} "
        f"positions, {f['vision_parameters'] / 1e6:.1f} M vision weights over {f['patches']} patches, "
        f"{f['head_parameters'] / 1e6:.1f} M LM-head weights"
    )
    print(
        f"{'variant':<40}{'step time (s)':>14}{'tokens/s':>10}{'MFU':>7}{'HFU':>7}{'peak memory (MiB)':>20}"
        f"{'loss':>10}"
    )
    names = {
        "full": "model(**batch, labels=...)",
        "supervised": "logits at supervised positions",
        "chunked": "supervised, 256-position chunks",
    }
    for key, name in names.items():
        if key not in results:
            continue
        r = results[key]
        mfu, hfu = ("—" if r[k] is None else f"{r[k]:.1%}" for k in ("mfu", "hfu"))
        print(
            f"{name:<40}{r['seconds']:>14.3f}{r['tokens_per_s']:>10.0f}{mfu:>7}{hfu:>7}"
            f"{r['peak_bytes'] / 2**20:>20.1f}{r['loss']:>10.4f}"
        )
    for key in [k for k in ("supervised", "chunked") if k in results]:
        r = results[key]
        print(
            f"ratio {key} / full: time {r['seconds'] / f['seconds']:.2f}x, "
            f"peak memory {r['peak_bytes'] / max(f['peak_bytes'], 1):.2f}x"
        )


if __name__ == "__main__":
    main()
