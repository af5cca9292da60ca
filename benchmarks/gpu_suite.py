"""One command for the measurements at the sizes users train: Qwen3.5 0.8B and 2B with random weights.

The models are the released configs built offline (``TinyBackbone(size="0.8B")``): speed and memory do not
depend on the weights' values. Draft acceptance does (a random model writes what no trained one would), so the
fast decoder's ratios here bound what a trained checkpoint gets; ``bench`` on a trained checkpoint measures that.

    python benchmarks/gpu_suite.py                      # one GPU, bf16 (sized for ≈ 8 minutes on one H100)
    python benchmarks/gpu_suite.py --cpu true           # the CPU subset: 0.8B, fp32, eager, batch 1, no simulator

Sections, each row side by side in this one run:

- ``decode``: latency per query of plain ``generate`` (VLA-0's digits-only processor), ``generate`` with the
  action grammar (the reference tokens) and the fast decoder (cold and with stream drafts), CLAP, batch 1 and 8,
  with ``torch.compile`` off and on; forward passes, and whether the tokens are identical to the reference.
- ``train``: a training step (chunked cross-entropy, the module's default) with gradient checkpointing off and
  on: tokens/s, MFU and HFU (``flops.py``: each part over the rows it sees, over the exact device's dense peak;
  none on an unknown device) and peak memory; plus
  ``model(**batch, labels=...)`` for the memory ratio. Each in its own process (``bench_logits.py``).
- ``evaluate``: LIBERO episodes per minute through ``evaluate`` with 1 and N simulator workers, the policy's
  queries batched across workers (skipped when the simulator is not installed, and in ``--cpu``).

Prints one table and writes every row as JSON (``--output``).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path


def gpu_suite(
    cpu: bool = False,
    sizes: list[str] | None = None,
    batch_sizes: list[int] | None = None,
    compile: list[bool] | None = None,
    queries: int | None = None,
    train_batch: int | None = None,
    train_steps: int | None = None,
    eval_workers: int = 4,
    eval_episodes: int = 8,
    eval_max_steps: int = 64,
    sections: list[str] = ["decode", "train", "evaluate"],  # noqa: B006 - shown by --help; never mutated
    output: str = "runs/gpu_suite.json",
) -> list[dict]:
    """Run the decode, train and evaluate sections; print one table; write the rows as JSON.

    Args:
        cpu: the CPU subset (0.8B, float32, eager, batch 1, no evaluate section); otherwise CUDA and bfloat16.
        sizes: model sizes (default ``0.8B`` and ``2B``; ``--cpu``: ``0.8B``). A tiny size (``micro``) runs the
            whole suite in seconds, to check it.
        batch_sizes: decode batch sizes (default 1 and 8; ``--cpu``: 1).
        compile: decode with ``torch.compile`` off / on (default both; ``--cpu``: off).
        queries: measured decode queries per configuration, after one warm-up (two with compile); default 2
            (``--cpu``: 1).
        train_batch: samples per training step; default 4 (``--cpu``: 1).
        train_steps: measured training steps, after one warm-up; default 3 (``--cpu``: 1).
        eval_workers: simulator workers of the second evaluate row (the first has 1).
        eval_episodes: evaluate episodes per row (libero_spatial task 0).
        eval_max_steps: the episodes' step limit (a random policy runs every episode to it).
        sections: the sections to run (``decode``, ``train``, ``evaluate``; the CPU subset has no evaluate).
        output: JSON file of the rows.

    Returns:
        The rows of the table.
    """
    import torch

    if not cpu and not torch.cuda.is_available():
        raise SystemExit("gpu_suite: no CUDA device; run with --cpu true for the CPU subset")
    unknown = sorted(set(sections) - {"decode", "train", "evaluate"})
    if unknown:
        raise ValueError(f"--sections {unknown}: unknown; choose among decode, train, evaluate")
    sizes = sizes or (["0.8B"] if cpu else ["0.8B", "2B"])
    batch_sizes = batch_sizes or ([1] if cpu else [1, 8])
    compile = compile if compile is not None else ([False] if cpu else [False, True])
    queries = queries or (1 if cpu else 2)
    train_batch, train_steps = train_batch or (1 if cpu else 4), train_steps or (1 if cpu else 3)
    device, dtype = ("cpu", "float32") if cpu else ("cuda", "bfloat16")
    name = "cpu" if cpu else torch.cuda.get_device_name()
    print(f"gpu_suite on {name}: sizes {sizes}, {dtype}", flush=True)
    rows: list[dict] = []
    started = time.perf_counter()
    for size in sizes:
        if "decode" in sections:
            rows += _decode(size, device, dtype, batch_sizes, compile, queries)
            _flush(rows, output)
        if "train" in sections:
            rows += _train(size, dtype, train_batch, train_steps)
            _flush(rows, output)
    if not cpu and "evaluate" in sections:
        rows += _evaluate(sizes[0], device, dtype, eval_workers, eval_episodes, eval_max_steps)
        _flush(rows, output)
    _print(rows, name, time.perf_counter() - started)
    return rows


def _policy(size: str, device: str, dtype: str, compile: bool):
    from backbones import TinyBackbone
    from clap_lightning.actions import ActionStats
    from clap_lightning.observation import ImagePreprocessing
    from clap_lightning.policy import Policy
    from clap_lightning.representations import ClapRepresentation
    from clap_lightning.spec import DataMetadata
    from clap_lightning.template import ActionUnits

    metadata = DataMetadata(ActionStats((-1.0,) * 7, (1.0,) * 7), ActionUnits(), ImagePreprocessing())
    backbone = TinyBackbone(size=size, dtype=dtype).to(device).eval()
    return Policy(backbone, ClapRepresentation(), metadata, compile=compile)


def _decode(size, device, dtype, batch_sizes, compiles, queries) -> list[dict]:
    from clap_lightning.tools.bench import bench_policy

    rows, policy = [], None
    for compiled in compiles:
        if policy is None:
            policy = _policy(size, device, dtype, compiled)
        policy.compile = compiled
        # compiled: only the fast decoder is compiled (generate stays eager); the grammar reference still runs
        methods = ["fast (cold)", "fast (stream)"] if compiled else None
        for batch in batch_sizes:
            print(f"[decode] {size} batch {batch} compile {compiled}", flush=True)
            report = bench_policy(
                policy, queries=queries, warmup=2 if compiled else 1, batch_size=batch, methods=methods, equal_lengths=True,
                label=f"random {size}",
            )  # fmt: skip
            for method, r in report["methods"].items():
                rows.append(
                    {
                        "section": "decode", "size": size, "setting": f"batch {batch}, compile {compiled}",
                        "method": method, "seconds": r["latency_s"], "forward_passes": r["forward_passes"],
                        "tokens_per_s": r["tokens_per_s"], "peak_mib": r["peak_memory_mb"],
                        "identical": r["identical_to_grammar_generate"],
                        "ratio": r["latency_ratio"] if not compiled else None,
                    }
                )  # fmt: skip
    del policy
    _free()
    return rows


def _train(size, dtype, batch, steps) -> list[dict]:
    from benchmarks.bench_logits import compare

    rows = []
    settings = [(False, ("full", "chunked")), (True, ("chunked",))]
    for checkpointing, variants in settings:
        print(f"[train] {size} gradient checkpointing {checkpointing}", flush=True)
        results = compare(
            batch, steps, size=size, dtype=dtype, gradient_checkpointing=checkpointing, variants=variants
        )
        full = results.get("full")
        for variant, r in results.items():
            rows.append(
                {
                    "section": "train", "size": size, "method": "model(**batch, labels)" if variant == "full"
                    else "chunked CE", "setting": f"batch {batch}, checkpointing {checkpointing}",
                    "seconds": r["seconds"], "tokens_per_s": r["tokens_per_s"], "mfu": r["mfu"], "hfu": r["hfu"],
                    "peak_mib": r["peak_bytes"] / 2**20,
                    "ratio": None if full is None or variant == "full" else r["peak_bytes"] / max(full["peak_bytes"], 1),
                }
            )  # fmt: skip
    return rows


def _evaluate(size, device, dtype, workers, episodes, max_steps) -> list[dict]:
    try:
        import libero.libero  # noqa: F401
    except ImportError:
        print("[evaluate] skipped: the simulator is not installed (pip install '.[sim]')", flush=True)
        return []
    from clap_lightning.commands.evaluate import evaluate
    from clap_lightning.sim.protocol import EpisodeSelection, RolloutProtocol

    policy = _policy(size, device, dtype, False)
    rows = []
    for n in (1, workers):
        print(f"[evaluate] {size} {n} worker(s)", flush=True)
        with tempfile.TemporaryDirectory() as folder:
            start = time.perf_counter()
            results = evaluate(
                output=str(Path(folder) / "eval.json"),
                selection=EpisodeSelection(["libero_spatial"], [0], episodes_per_task=episodes),
                num_workers=n, protocol=RolloutProtocol(max_steps=max_steps),
                progress=False, policy_factory=lambda: policy,
            )  # fmt: skip
            seconds = time.perf_counter() - start
        steps = sum(e["steps"] for e in results["episodes"])
        rows.append(
            {
                "section": "evaluate", "size": size, "method": f"{n} worker(s)",
                "setting": f"{episodes} episodes × {max_steps} steps", "seconds": seconds,
                "episodes_per_min": 60 * len(results["episodes"]) / seconds, "env_steps_per_s": steps / seconds,
            }
        )  # fmt: skip
    rows[-1]["ratio"] = rows[0]["seconds"] / rows[-1]["seconds"]
    return rows


def _free() -> None:
    import gc

    import torch

    gc.collect()
    if torch.cuda.is_available():
        torch.cuda.empty_cache()


def _flush(rows: list[dict], output: str) -> None:
    """Rows so far go to the JSON file after every section: a run cut short keeps what it measured."""
    path = Path(output)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows, indent=2))


def _print(rows: list[dict], device: str, seconds: float) -> None:
    def cell(value, spec):
        return "—" if value is None else format(value, spec)

    print(f"\ngpu_suite on {device}, {seconds / 60:.1f} min")
    print(
        f"{'section':9} {'size':5} {'setting':28} {'method':26} {'seconds':>8} {'passes':>7} {'tok/s':>8} "
        f"{'MFU':>6} {'HFU':>6} {'peak MiB':>9} {'ident.':>6} {'ratio':>6}"
    )
    for r in rows:
        extra = r.get("episodes_per_min")
        rate = r.get("tokens_per_s") if extra is None else extra
        print(
            f"{r['section']:9} {r['size']:5} {r['setting']:28} {r['method']:26} {cell(r['seconds'], '8.3f')} "
            f"{cell(r.get('forward_passes'), '7.1f')} {cell(rate, '8.1f')} {cell(r.get('mfu'), '6.1%')} {cell(r.get('hfu'), '6.1%')} "
            f"{cell(r.get('peak_mib'), '9.0f')} {str(r.get('identical', '—')):>6} {cell(r.get('ratio'), '6.2f')}"
        )
    print("(evaluate rows: the tok/s column is episodes per minute; ratio: decode latency / plain generate, "
          "train peak memory / full logits, evaluate 1-worker time / N-worker time)")  # fmt: skip


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(gpu_suite, as_positional=False)
