"""What one verification pass costs by the number of tokens it feeds, against ``generate``'s one-token step.

``python benchmarks/bench_pass_cost.py --size 0.8B`` builds the model (random weights: the cost does not depend
on them), prefills a text prompt of ``--context`` tokens, then times passes that feed k tokens over the cache
with transformers' past recording on (what the fast decoder's verification does, so that rejected tokens can be
rolled back), rolling each back so that every pass sees the same cache length; and the one-token step without
recording (what ``generate`` runs); and the same verification passes with the closed head (``policy/decoding.py``: the
final hidden states times ``--closed`` vocabulary rows instead of the LM head over the whole vocabulary, what a
pass that reads no free-text position runs). Best of ``--repeats`` passes each; printed as seconds and as a
ratio to the one-token step. Two rows explain the cost: the closed-head passes without past recording, and one
linear layer (the first MLP projection) at each width alone. The fast decoder's draft length trades exactly this cost against its drafts' acceptance
(``clap_lightning/policy/pass_costs.py``).
"""

from __future__ import annotations

import time


def bench_pass_cost(
    size: str = "0.8B",
    widths: list[int] = [1, 2, 4, 8, 13],  # noqa: B006 - shown by --help; never mutated
    context: int = 400,
    repeats: int = 4,
    threads: int | None = 1,
    device: str = "cpu",
    closed: int = 64,
) -> list[dict]:
    """Time k-token verification passes and the one-token ``generate`` step.

    Args:
        size: ``TinyBackbone`` size (``micro``, ``small``, or a released Qwen3.5 size such as ``0.8B``).
        widths: tokens fed per verification pass.
        context: prompt tokens in the cache before the passes.
        repeats: passes per width (the best is reported).
        threads: torch CPU threads (None leaves torch's default).
        device: where the model runs.
        closed: vocabulary rows of the closed head (the grammar's ids outside free text: 37 for CLAP, 12 for VLA-0).

    Returns:
        One row per measurement: ``kind``, ``width``, ``seconds`` and ``ratio`` to the one-token step.
    """
    import torch

    from backbones import TinyBackbone

    if threads is not None:
        torch.set_num_threads(threads)
    if not widths or min(widths) < 1:
        raise ValueError(f"--widths {widths} must be positive token counts")
    torch.manual_seed(0)
    backbone = TinyBackbone(size=size).to(device).eval()
    model = backbone.model
    vocab = model.config.get_text_config().vocab_size
    prompt = torch.randint(1000, min(vocab, 5000), (1, context), device=device)

    def sync() -> None:
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    head = model.get_output_embeddings()
    closed_rows = head.weight[torch.randperm(head.weight.shape[0], device=device)[:closed]]
    no_positions = torch.empty(0, dtype=torch.long, device=device)

    def verify(feed, cache) -> None:
        """The fast decoder's pass reading only closed-vocabulary positions: no LM head over the vocabulary."""
        out = model(
            input_ids=feed,
            past_key_values=cache,
            use_cache=True,
            logits_to_keep=no_positions,
            output_hidden_states=True,
        )
        torch.nn.functional.linear(out.hidden_states[-1], closed_rows)

    @torch.no_grad()
    def timed(width: int, record: bool, closed_head: bool = False) -> float:
        cache = backbone.decoding_cache()
        model(input_ids=prompt, past_key_values=cache, use_cache=True)
        if record:
            backbone.start_recording(cache, max(widths))
        feed = torch.randint(1000, min(vocab, 5000), (1, width), device=device)
        best = float("inf")
        for _ in range(repeats + 1):  # the first pass warms the allocator
            sync()
            start = time.perf_counter()
            if closed_head:
                verify(feed, cache)
            else:
                model(input_ids=feed, past_key_values=cache, use_cache=True)
            sync()
            best = min(best, time.perf_counter() - start)
            if record:
                backbone.rollback(cache, [width])
            else:  # no recording to roll back: a fresh prefill keeps the cache length
                cache = backbone.decoding_cache()
                model(input_ids=prompt, past_key_values=cache, use_cache=True)
        return best

    step = timed(1, record=False)
    rows = [{"kind": "generate step", "width": 1, "seconds": step, "ratio": 1.0}]
    for kind, record, closed_head in (
        ("verification", True, False),
        ("verification, closed head", True, True),
        ("unrecorded, closed head", False, True),  # what past recording itself costs
    ):
        for width in widths:
            seconds = timed(width, record=record, closed_head=closed_head)
            rows.append({"kind": kind, "width": width, "seconds": seconds, "ratio": seconds / step})
    # The linear layers alone: the decoder's first MLP projection at each fed width (rows), one call each.
    weight = next(m.weight for n, m in model.named_modules() if n.endswith("mlp.up_proj")).detach()
    gemm = {}
    for width in widths:
        x = torch.randn(width, weight.shape[1], device=device, dtype=weight.dtype)
        gemm[width] = min(
            _seconds(lambda x=x: torch.nn.functional.linear(x, weight), sync) for _ in range(repeats + 1)
        )
    for width in widths:
        rows.append({"kind": f"linear {tuple(weight.shape)}", "width": width, "seconds": gemm[width],
                     "ratio": gemm[width] / gemm[widths[0]]})  # fmt: skip
    print(
        f"\none pass over a {context}-token cache, {size} ({sum(p.numel() for p in model.parameters()) / 1e6:.0f} M "
        f"parameters) on {device}, {torch.get_num_threads()} thread(s), best of {repeats}"
    )
    print(f"{'pass':28} {'tokens fed':>10} {'seconds':>9} {'× generate step':>16}")
    for row in rows:
        print(f"{row['kind']:28} {row['width']:>10} {row['seconds']:>9.5f} {row['ratio']:>16.2f}")
    print(f"(the linear rows' ratio is to the same layer at {widths[0]} row(s))")
    return rows


def _seconds(work, sync) -> float:
    sync()
    start = time.perf_counter()
    work()
    sync()
    return time.perf_counter() - start


if __name__ == "__main__":
    from jsonargparse import auto_cli

    auto_cli(bench_pass_cost, as_positional=False)
