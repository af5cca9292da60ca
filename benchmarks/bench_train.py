"""Where a training step's time goes on this CPU, and the step's speed options side by side in one run.

The benchmark's recipe (``configs/quickstart.yaml`` + ``configs/examples/learning_benchmark.yaml``: the ``small``
tiny model, CLAP with zero-padded integers, every recorded step, batch 4) on recorded demos (``--data``, recorded
first when absent). Prints:

- the step's parts at ``--batch_size``: forward and backward of the vision tower, the gated-DeltaNet layers, the
  attention layers, the rest of the decoder (MLPs, norms, embeddings), the LM head with its cross-entropy, then the
  optimizer (clipping, AdamW) and the data (collating a batch), in ms per step and share of the step;
- the step's FLOPs (matmuls counted by ``torch.utils.flop_counter``, attention's quadratic terms by formula) against
  this CPU's measured matmul rate (a large square GEMM and the decoder's own shapes): the roofline, the least time
  a step of these FLOPs can take here;
- samples/s of each variant (``--variants``: options a user sets in YAML, ``VARIANTS``), of ``Trainer.fit`` end to
  end (``FITS``: the data loader in the loop) and of each batch size (``--batch_sizes``), before and with the
  recipe's speed options (``options``); the variants take turns step by step, the fits run by run, so that a
  drifting machine slows them alike; ``--compile true`` adds ``torch.compile`` of the decoder's forward (its
  compile time printed apart).

::

    python benchmarks/bench_train.py --data data/simulator_demos --batch_sizes '[4, 8, 16, 32]' --compile true
"""

from __future__ import annotations

import functools
import statistics
import time
from contextlib import contextmanager
from pathlib import Path

RECIPE = ["--config", "configs/quickstart.yaml", "--config", "configs/examples/learning_benchmark.yaml"]
"""The learning benchmark's recipe, as ``bench_learning.py`` and ``bench_layouts.py`` train it."""


def options(
    system_message: bool = False, loss_chunk_size: int | None = None, fused: bool = True
) -> list[str]:
    """Overrides of the recipe's three speed options; the defaults are the recipe's (``learning_benchmark.yaml``):
    no system message (a constant prefix), the loss's logits in one piece (the tiny vocabulary's logits need no
    chunks recomputed in the backward), AdamW's fused kernel."""
    return [
        f"--model.representation.init_args.system_message={str(system_message).lower()}",
        f"--model.loss_chunk_size={'null' if loss_chunk_size is None else loss_chunk_size}",
        f"--model.optimizer.init_args.fused={str(fused).lower()}",
    ]


BEFORE = options(system_message=True, loss_chunk_size=256, fused=False)
"""The recipe before these options (the system message, 256-position loss chunks, AdamW's foreach kernel)."""

EAGER = ["--model.backbone.init_args.attn_implementation=eager"]

FITS: dict[str, list[str]] = {
    "before": BEFORE,
    "the recipe": [],
    "the recipe + one data worker": ["--data.num_workers=1"],
}
"""``Trainer.fit`` runs compared end to end (data loading and collation in the loop)."""

VARIANTS: dict[str, list[str]] = {
    "before": BEFORE,
    "no system message": options(system_message=False, loss_chunk_size=256, fused=False),
    "loss in one piece": options(system_message=True, loss_chunk_size=None, fused=False),
    "fused AdamW": options(system_message=True, loss_chunk_size=256, fused=True),
    "before, eager attention": [*BEFORE, *EAGER],
    "the recipe": [],
    "the recipe, eager attention": EAGER,
}
"""Named variants: LightningCLI overrides on top of ``RECIPE``."""


def build(data: str, batch_size: int, overrides: list[str]):
    """(module, datamodule) of the recipe with ``overrides``, the datamodule set up on ``data``'s demos."""
    from benchmarks.bench_learning import project_cli

    cli = project_cli(
        [
            *RECIPE,
            "--data.source.init_args.root", data,
            "--data.source.init_args.recording.init_states=[0, 1, 2, 3]",
            f"--data.batch_size={batch_size}",
            "--trainer.logger=false",
            "--trainer.callbacks=[]",
            *overrides,
        ],
        run=False,
    )  # fmt: skip
    module, datamodule = cli.model, cli.datamodule
    datamodule.setup("fit")
    module.metadata = datamodule.metadata()
    datamodule.collate_fns = {"train": module.collator(train=True)}
    return module, datamodule


class Trainee:
    """One variant's module, optimizer and batches, stepping as ``Trainer.fit`` does (loss, backward, clipping at
    1.0, the optimizer step).

    Args:
        module: a ``VLAModule`` with its metadata.
        batches: collated training batches, taken in turn.
        collate_s: seconds the collation of one batch took.
        compile: ``torch.compile`` the decoder's forward (its backward through AOTAutograd), compiled by a first
            step here (``compile_s``).
    """

    def __init__(self, module, batches: list[dict], collate_s: float = 0.0, compile: bool = False):
        import torch

        self.module, self.batches, self.collate_s = module, batches, collate_s
        self.module.train()
        optimizers = self.module.configure_optimizers()
        self.optimizer = optimizers["optimizer"] if isinstance(optimizers, dict) else optimizers
        self.turn, self.compile_s = 0, 0.0
        if compile:
            model = self.module.backbone.base_model.model
            model.forward = torch.compile(model.forward, dynamic=False)
            start = time.perf_counter()
            self.step()
            self.compile_s = time.perf_counter() - start

    @classmethod
    def of_recipe(cls, data: str, batch_size: int, overrides: list[str], batches: int, compile: bool = False):
        """The recipe with ``overrides`` on ``data``'s demos, its first ``batches`` batches collated."""
        import torch

        torch.manual_seed(0)
        module, datamodule = build(data, batch_size, overrides)
        loader = iter(datamodule.train_dataloader())
        start = time.perf_counter()
        collated = [next(loader) for _ in range(batches)]
        return cls(module, collated, (time.perf_counter() - start) / batches, compile=compile)

    def step(self, parts: dict | None = None) -> float:
        import torch

        batch = self.batches[self.turn % len(self.batches)]
        self.turn += 1
        start = time.perf_counter()
        loss = self.module.forward_loss(batch)[0]
        forward = time.perf_counter()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        backward = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(self.module.parameters(), 1.0)
        self.optimizer.step()
        end = time.perf_counter()
        if parts is not None:
            parts.setdefault("backward_span", []).append((forward, backward))
            for name, seconds in (
                ("forward", forward - start),
                ("backward", backward - forward),
                ("optimizer", end - backward),
            ):
                parts.setdefault(name, []).append(seconds)
        return end - start


def module_groups(module) -> dict[str, list]:
    """The backbone's modules by part: vision tower, DeltaNet and attention layers, the LM head."""
    model = module.backbone.base_model
    layers = model.model.language_model.layers
    return {
        "vision tower": [model.model.visual],
        "gated DeltaNet": [layer.linear_attn for layer in layers if hasattr(layer, "linear_attn")],
        "attention": [layer.self_attn for layer in layers if hasattr(layer, "self_attn")],
        "LM head + cross-entropy": [module.backbone.output_embeddings()],
    }


@functools.cache
def _stamp_function():
    """An identity in the autograd graph whose backward records when the gradient reached it (built once)."""
    import torch

    class Stamp(torch.autograd.Function):
        @staticmethod
        def forward(ctx, x, clock, key):
            ctx.clock, ctx.key = clock, key
            return x.view_as(x)

        @staticmethod
        def backward(ctx, grad):
            ctx.clock.setdefault(ctx.key, []).append(time.perf_counter())
            return grad, None, None

    return Stamp


def _stamp(tensor, clock: dict, key: str):
    return _stamp_function().apply(tensor, clock, key) if tensor.requires_grad else tensor


@contextmanager
def timed_modules(groups: dict[str, list], totals: dict[str, float], clocks: list):
    """Adds each group's forward seconds to ``totals`` (``<group> forward``, from its pre-hook to its hook) and
    appends ``(group, clock)`` to ``clocks``: the times the gradient reached each module's output (``out``) and its
    hidden-state input (``in``), stamped by identities in the autograd graph (the CPU's autograd runs one node at a
    time, in the calling thread)."""
    handles = []
    for name, modules in groups.items():
        for m in modules:
            clock: dict = {}

            def pre(_m, args, kwargs, clock=clock):
                clock["f"] = time.perf_counter()
                if args and hasattr(args[0], "requires_grad"):
                    return (_stamp(args[0], clock, "in"), *args[1:]), kwargs
                if "hidden_states" in kwargs:
                    return args, {
                        **kwargs,
                        "hidden_states": _stamp(kwargs["hidden_states"], clock, "in"),
                    }
                return None

            def post(_m, _args, output, name=name, clock=clock):
                totals[f"{name} forward"] = (
                    totals.get(f"{name} forward", 0.0) + time.perf_counter() - clock["f"]
                )
                if hasattr(output, "requires_grad"):
                    return _stamp(output, clock, "out")
                if isinstance(output, tuple) and output and hasattr(output[0], "requires_grad"):
                    return (_stamp(output[0], clock, "out"), *output[1:])
                if isinstance(output, dict):  # a ModelOutput (the vision tower's): each tensor field
                    for key, value in list(output.items()):
                        if hasattr(value, "requires_grad"):
                            output[key] = _stamp(value, clock, "out")
                    return output
                return None

            handles += [m.register_forward_pre_hook(pre, with_kwargs=True), m.register_forward_hook(post)]
            clocks.append((name, clock))
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()


def breakdown(trainee: Trainee, steps: int) -> dict[str, float]:
    """Milliseconds per step of each part: module hooks in some steps, the step's phases from plain steps."""
    totals: dict[str, float] = {}
    clocks: list = []
    hooked: dict[str, list] = {}
    with timed_modules(module_groups(trainee.module), totals, clocks):
        for _ in range(steps):
            trainee.step(hooked)
    backward_ms: dict[str, float] = {}
    for name, clock in clocks:
        ins, outs = clock.get("in", []), clock.get("out", [])
        if name == "vision tower":  # first in the graph: its backward ends with the step's
            ends = [end for _, end in hooked["backward_span"]]
            firsts = {min(e for e in ends if e >= o): o for o in sorted(outs, reverse=True)}
            spans = [end - first for end, first in firsts.items()]  # from its first output's gradient
        elif name.startswith("LM head"):  # the loss's backward starts the step's; the head's chunks run first
            spans = [max(i for i in ins if s <= i <= e) - s for s, e in hooked["backward_span"]]
        else:
            spans = [i - o for o, i in zip(outs, ins, strict=True)]
        backward_ms[name] = backward_ms.get(name, 0.0) + 1000 * sum(spans) / steps
    # forward_loss minus the backbone's forward: the LM head and its cross-entropy (the head's hooks would also
    # count its recomputation inside the backward)
    hidden: list[float] = []
    backbone = trainee.module.backbone
    original = backbone.hidden_states

    def clocked(**inputs):
        start = time.perf_counter()
        out = original(**inputs)
        hidden.append(time.perf_counter() - start)
        return out

    backbone.hidden_states = clocked
    plain: dict[str, list] = {}
    try:
        for _ in range(steps):
            trainee.step(plain)
    finally:
        del backbone.hidden_states
    forward = 1000 * statistics.mean(plain["forward"])
    backward = 1000 * statistics.mean(plain["backward"])
    hooked_forward = 1000 * statistics.mean(hooked["forward"])
    hooked_backward = 1000 * statistics.mean(hooked["backward"])
    groups = ("vision tower", "gated DeltaNet", "attention")
    # the hooks' own cost is spread over the parts in proportion: they are scaled to the plain phases
    parts = {
        f"{g} forward": 1000 * totals.get(f"{g} forward", 0.0) / steps * forward / hooked_forward
        for g in groups
    }
    parts["LM head + cross-entropy forward"] = forward - 1000 * statistics.mean(hidden)
    parts["rest of the decoder forward"] = forward - sum(parts.values())
    back = {
        f"{g} backward": backward_ms.get(g, 0.0) * backward / hooked_backward
        for g in (*groups, "LM head + cross-entropy")
    }
    back["rest of the decoder backward"] = backward - sum(back.values())
    parts.update(back)
    parts["optimizer (clipping, AdamW)"] = 1000 * statistics.mean(plain["optimizer"])
    parts["data (collating a batch)"] = 1000 * trainee.collate_s
    return parts


def attention_flops(module, batch: dict) -> float:
    """Forward + backward FLOPs of the full-attention layers' quadratic terms (QKᵀ and AV; the backward twice the
    forward; causal, so half of the square), which ``FlopCounterMode`` does not count for the CPU kernel."""
    text = module.backbone.base_model.config.text_config
    layers = sum(t == "full_attention" for t in text.layer_types)
    width = text.num_attention_heads * text.head_dim
    rows, length = batch["input_ids"].shape
    forward = 2 * 2 * rows * length * length * width / 2 * layers
    return 3 * forward


def step_flops(trainee: Trainee) -> float:
    """FLOPs of one training step (forward and backward), matmuls counted, attention's quadratic terms added."""
    from torch.utils.flop_counter import FlopCounterMode

    batch = trainee.batches[0]
    with FlopCounterMode(display=False) as counter:
        loss = trainee.module.forward_loss(batch)[0]
        loss.backward()
    trainee.optimizer.zero_grad(set_to_none=True)
    return counter.get_total_flops() + attention_flops(trainee.module, batch)


def matmul_rate(shapes: list[tuple[int, int, int]], repeats: int = 20) -> float:
    """GFLOP/s of float32 matmuls of ``shapes`` ((m, k, n) each), best of ``repeats``."""
    import torch

    flops, best = 0.0, 0.0
    for m, k, n in shapes:
        a, b = torch.randn(m, k), torch.randn(k, n)
        for _ in range(3):
            a @ b
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            a @ b
            times.append(time.perf_counter() - start)
        flops += 2 * m * k * n
        best += min(times)
    return flops / best / 1e9


def race(trainees: dict[str, Trainee], steps: int, warmup: int = 2) -> dict[str, float]:
    """Median seconds per step of each trainee, taking turns step by step."""
    for trainee in trainees.values():
        for _ in range(warmup):
            trainee.step()
    times: dict[str, list[float]] = {name: [] for name in trainees}
    for _ in range(steps):
        for name, trainee in trainees.items():
            times[name].append(trainee.step())
    return {name: statistics.median(t) for name, t in times.items()}


def fit_rate(data: str, overrides: list[str], steps: int, warmup: int = 3) -> float:
    """Samples/s of ``Trainer.fit`` on the recipe with ``overrides`` (the data loader, collation and logging
    included; checkpointing off), timed from the first step after ``warmup`` to the last."""
    import lightning as L

    from benchmarks.bench_learning import project_cli

    class Clock(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            if trainer.global_step == warmup:
                self.start = time.perf_counter()

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            self.end, self.rows = time.perf_counter(), batch["input_ids"].shape[0]

    cli = project_cli(
        [
            *RECIPE,
            "--data.source.init_args.root", data,
            "--data.source.init_args.recording.init_states=[0, 1, 2, 3]",
            "--trainer.logger=false",
            "--trainer.callbacks=[]",
            "--trainer.enable_checkpointing=false",
            "--trainer.enable_progress_bar=false",
            "--trainer.enable_model_summary=false",
            f"--trainer.max_steps={warmup + steps}",
            *overrides,
        ],
        run=False,
    )  # fmt: skip
    clock = Clock()
    cli.trainer.callbacks.append(clock)
    cli.trainer.fit(cli.model, datamodule=cli.datamodule)
    return steps * clock.rows / (clock.end - clock.start)


def bench_train(
    data: str = "data/simulator_demos",
    batch_size: int = 4,
    batch_sizes: list[int] = [4, 8, 16, 32],  # noqa: B006 (jsonargparse reads the default)
    variants: list[str] | None = None,
    steps: int = 8,
    threads: int | None = None,
    compile: bool = False,
    fit_steps: int = 20,
    fit_repeats: int = 2,
    output: str | None = None,
) -> dict:
    """Print the step's parts before and after the recipe's speed options, its roofline, and samples/s of each
    variant, of ``Trainer.fit`` end to end and of each batch size.

    Args:
        data: root of the recorded demos (the quickstart's: libero_spatial task 0, init states 0-3; recorded when
            absent).
        batch_size: the recipe's batch (the breakdown's, the variants' and the fits').
        batch_sizes: batch sizes timed before and with the recipe's options (empty: none).
        variants: names in ``VARIANTS`` (None: all; empty: none).
        steps: timed steps per variant (after 2 warm-up steps each) and hooked steps of the breakdown.
        threads: torch threads (None: torch's default, one per core).
        compile: also time ``torch.compile`` of the decoder's forward (its backward through AOTAutograd).
        fit_steps: timed steps of each ``Trainer.fit`` run in ``FITS`` (0: none).
        fit_repeats: runs of each, in turn.
        output: a JSON file for the results.
    """
    import torch

    if threads is not None:
        torch.set_num_threads(threads)
    names = list(VARIANTS) if variants is None else variants
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise ValueError(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    results: dict = {"threads": torch.get_num_threads(), "batch_size": batch_size}

    pair = {
        "before": Trainee.of_recipe(data, batch_size, BEFORE, batches=steps),
        "the recipe": Trainee.of_recipe(data, batch_size, [], batches=steps),
    }
    parts = {name: breakdown(trainee, steps) for name, trainee in pair.items()}
    totals = {name: sum(v for k, v in p.items() if not k.startswith("data")) for name, p in parts.items()}
    print(f"\na step at batch {batch_size}, {torch.get_num_threads()} threads, ms (data apart: its own line)")
    print(f"  {'':34s} {'before':>16s} {'the recipe':>16s}")
    for key in parts["before"]:
        cells = [
            f"{parts[n][key]:7.1f}"
            + (f" {100 * parts[n][key] / totals[n]:5.1f} %" if not key.startswith("data") else " " * 8)
            for n in pair
        ]
        print(f"  {key:34s} {cells[0]:>16s} {cells[1]:>16s}")
    print(f"  {'the step':34s} {totals['before']:7.1f} {'':7s} {totals['the recipe']:7.1f}")
    results["breakdown_ms"] = parts

    square = matmul_rate([(1024, 1024, 1024)])
    results["roofline"] = {"matmul_gflops_square": square}
    print(f"\nroofline: this CPU's float32 matmul {square:.1f} GFLOP/s (1024³)")
    for name, trainee in pair.items():
        flops = step_flops(trainee)
        batch = trainee.batches[0]
        rows = int(batch["input_ids"].numel())
        hidden = trainee.module.backbone.base_model.config.text_config.hidden_size
        own = matmul_rate([(rows, hidden, 2 * hidden), (rows, 2 * hidden, hidden), (rows, hidden, hidden)])
        achieved = flops / 1e9 / (totals[name] / 1000)
        print(
            f"  {name}: {flops / 1e9:.2f} GFLOP a step over {rows} token positions; at the decoder's shapes "
            f"({rows}×{hidden}×{2 * hidden}) {own:.1f} GFLOP/s; least time a step can take {1000 * flops / 1e9 / max(square, own):.0f} ms, "
            f"measured {totals[name]:.0f} ms ({achieved:.1f} GFLOP/s, {100 * achieved / max(square, own):.0f} % of the rate)"
        )
        results["roofline"][name] = {
            "step_gflop": flops / 1e9,
            "positions": rows,
            "matmul_gflops_decoder_shapes": own,
            "achieved_gflops": achieved,
        }
    del pair

    trainees = {name: Trainee.of_recipe(data, batch_size, VARIANTS[name], batches=steps) for name in names}
    if compile:
        name = "the recipe, torch.compile (decoder)"
        trainees[name] = Trainee.of_recipe(data, batch_size, [], batches=1, compile=True)
        print(
            f"\n{name}: its first step (compiling one shape) {trainees[name].compile_s:.0f} s; one batch repeated"
        )
    if trainees:
        seconds = race(trainees, steps)
        base = seconds[next(iter(seconds))]
        print(
            f"\nvariants at batch {batch_size}, {steps} steps each, taking turns (ratio: samples/s over the first):"
        )
        for name, sec in seconds.items():
            print(f"  {name:40s} {sec:.3f} s/step {batch_size / sec:6.1f} samples/s {base / sec:5.2f}x")
        results["variants"] = {
            n: {"s_per_step": sec, "samples_per_s": batch_size / sec} for n, sec in seconds.items()
        }
        del trainees

    if fit_steps:
        runs: dict[str, list[float]] = {name: [] for name in FITS}
        for _ in range(fit_repeats):
            for name, overrides in FITS.items():
                runs[name].append(fit_rate(data, [f"--data.batch_size={batch_size}", *overrides], fit_steps))
        base = statistics.median(runs[next(iter(FITS))])
        print(
            f"\nTrainer.fit at batch {batch_size}, {fit_steps} steps after 3, {fit_repeats} runs each in turn:"
        )
        for name, rates in runs.items():
            rate = statistics.median(rates)
            listed = ", ".join(f"{r:.1f}" for r in rates)
            print(f"  {name:40s} {rate:6.1f} samples/s {rate / base:5.2f}x  (runs: {listed})")
        results["fit_samples_per_s"] = runs

    if batch_sizes:
        sized = {}
        for size in batch_sizes:
            sized[f"before, batch {size}"] = Trainee.of_recipe(data, size, BEFORE, batches=2)
            sized[f"the recipe, batch {size}"] = Trainee.of_recipe(data, size, [], batches=2)
        seconds = race(sized, max(2, steps // 2), warmup=1)
        reference = seconds[f"before, batch {batch_sizes[0]}"] / batch_sizes[0]
        print(
            f"\nbatch sizes, {max(2, steps // 2)} steps each, taking turns (ratio: samples/s over before at batch "
            f"{batch_sizes[0]}):"
        )
        for name, sec in seconds.items():
            size = int(name.rsplit(" ", 1)[1])
            print(f"  {name:40s} {sec:.3f} s/step {size / sec:6.1f} samples/s {reference * size / sec:5.2f}x")
        results["batch_sizes"] = {n: {"s_per_step": sec} for n, sec in seconds.items()}
    return _write(results, output)


def _write(results: dict, output: str | None) -> dict:
    if output:
        import json

        Path(output).write_text(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(bench_train, as_positional=False)
