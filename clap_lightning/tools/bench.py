"""The paper's latency protocol (mean over 10 queries after 1 warm-up), on a policy: what ``bench`` runs.

Side by side on the same model and inputs: plain ``model.generate`` with a VLA-0 digits-only logits processor
(what VLA-0 deploys), ``generate`` with the action grammar (constrained greedy, the reference output), and the
fast decoder cold (forced tokens + in-chunk drafts) and streaming (drafts also from the previous query of the
same episode). Queries walk one episode's frames ``stride`` steps apart: 1 is a policy queried every step, the
action horizon (8) is one executing whole chunks, as LIBERO's protocol does.
"""

from __future__ import annotations

import json
import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch


class DigitsOnlyProcessor:
    """VLA-0's inference constraint: only digits, the space and end of turn may be generated."""

    def __init__(self, allowed: list[int]) -> None:
        self.allowed = torch.tensor(sorted(set(allowed)))

    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        masked = torch.full_like(scores, float("-inf"))
        index = self.allowed.to(scores.device)
        masked[:, index] = scores[:, index]
        return masked


DIGITS = "generate+digits (VLA-0)"
REFERENCE = "generate+grammar"
LENGTH_TOLERANCE = 0.05
"""Plain ``generate`` + digits is the ratios' baseline while it writes as many tokens as the reference (within 5 %):
a model trained to write text first (CLAP) may end at once when only digits are allowed."""


def bench_policy(
    policy,
    data: str | None = None,
    episode: int = 0,
    queries: int = 10,
    warmup: int = 1,
    batch_size: int = 1,
    methods: list[str] | None = None,
    equal_lengths: bool = False,
    output: str | None = None,
    label: str = "",
    stride: int = 1,
    start: int = 0,
) -> dict:
    """Measure a policy's decoding paths (on its device, with its decoding options); the ``bench`` command
    (``clap_lightning.commands.bench``) loads a checkpoint and calls this.

    Args:
        policy: the ``Policy`` to measure.
        data, episode, queries, warmup, batch_size, output, stride, start: as in the ``bench`` command.
        methods: the decoding paths to run (names as printed); None runs all. ``generate+grammar`` always
            runs: it is the reference of the identical column.
        equal_lengths: plain ``generate`` writes at least as many tokens per query as the reference did (for
            random weights, whose digits-only text ends anywhere); off, it ends where the model writes its end.
        label: what the report names as the checkpoint.
    """
    device = str(next(policy.backbone.model.parameters()).device)
    count = warmup + queries
    if stride < 1:
        raise ValueError(f"bench --stride must be >= 1, got {stride}")
    if start < 0:
        raise ValueError(f"bench --start must be >= 0, got {start}")
    observations = _observations(policy, data, episode, count * batch_size, stride, start)
    batches = [observations[i * batch_size : (i + 1) * batch_size] for i in range(count)]
    inputs = [policy.prompt_inputs(b) for b in batches]
    model = policy.backbone.model
    paths = _decoding_paths(policy, equal_lengths)
    if methods is not None:
        unknown = sorted(set(methods) - set(paths))
        if unknown:
            raise ValueError(f"bench methods {unknown} are not among {list(paths)}")
        paths = {n: run for n, run in paths.items() if n in methods or n == REFERENCE}
    results, outputs = _take_turns(paths, inputs, warmup, device)
    reference = outputs[REFERENCE]
    baseline = baseline_method(results)
    for name, result in results.items():
        result["identical_to_grammar_generate"] = outputs[name] == reference
        result["latency_ratio"] = result["latency_s"] / results[baseline]["latency_s"]
        result["passes_per_token"] = result["forward_passes"] / max(result["generated_tokens"], 1)
    report = {
        "checkpoint": label,
        "device": str(next(model.parameters()).device),
        "threads": torch.get_num_threads(),
        "queries": queries,
        "warmup": warmup,
        "batch_size": batch_size,
        "stride": stride,
        "start": start,
        "compile": policy.compile,
        "representation": type(policy.representation).__name__,
        "baseline": baseline,
        "methods": results,
        "integer_predictability": integer_predictability(policy, reference),
    }
    _print(report)
    if output:
        Path(output).write_text(json.dumps(report, indent=2))
    return report


def _decoding_paths(policy, equal_lengths: bool) -> dict[str, Callable]:
    """The decoding paths by name, each ``(inputs, previous rows, query index) -> (rows, forward passes)``;
    the reference (``generate+grammar``) first, since plain ``generate`` with ``equal_lengths`` reads its
    lengths. Plain ``generate`` reports its longest row's length as its passes (one per token)."""
    from transformers import LogitsProcessorList

    from clap_lightning.policy.decoding import greedy_generate

    ids = policy.ids
    digits = DigitsOnlyProcessor([*ids.digits, ids.space, ids.eos])
    reference_lengths: list[int] = []  # per query, from generate+grammar (which runs first)

    def plain_generate(x, processor, query):
        model_inputs = _to_device(policy, x)
        output = greedy_generate(
            policy.backbone,
            model_inputs,
            LogitsProcessorList([processor]),
            policy.max_new_tokens,
            ids.eos,
            policy.pad_id,
            # random weights end a digits-only text anywhere: write as many tokens as the reference did
            min_new_tokens=reference_lengths[query] if equal_lengths else None,
        )
        rows = [policy._trim(r) for r in output[:, x["input_ids"].shape[1] :].tolist()]
        return rows, max(len(r) for r in rows)

    def grammar_generate(x, previous, query):
        rows = policy.generate_tokens(x, fast=False)
        reference_lengths.append(max(len(r) for r in rows))
        return rows, policy.last_stats.forward_passes

    def fast(x, previous, stream, closed_head=True):
        kept, policy.closed_head = policy.closed_head, closed_head and policy.closed_head
        try:
            rows = policy.generate_tokens(x, references=previous if stream else None, fast=True)
        finally:
            policy.closed_head = kept
        return rows, policy.last_stats.forward_passes

    return {
        REFERENCE: grammar_generate,
        DIGITS: lambda x, prev, query: plain_generate(x, digits, query),
        "fast (cold)": lambda x, prev, query: fast(x, prev, False),
        "fast (stream)": lambda x, prev, query: fast(x, prev, True),
        # the LM head over the whole vocabulary in every pass: what the closed head saves, side by side
        "fast (cold), full head": lambda x, prev, query: fast(x, prev, False, closed_head=False),
    }


def _take_turns(
    paths: dict[str, Callable], inputs: list[dict], warmup: int, device: str
) -> tuple[dict[str, dict], dict[str, list]]:
    """Run every path on every query, the paths taking turns query by query, so that a machine that speeds up
    or slows down (other processes, clocks) shifts every path alike and the ratios stay side by side.

    Returns per path its means over the queries after ``warmup`` (latency, tokens, passes, tokens per second)
    and its peak memory, and per path its rows of each of those queries."""
    previous = {name: None for name in paths}
    latencies = {name: [] for name in paths}
    passes = {name: [] for name in paths}
    tokens = {name: [] for name in paths}
    outputs = {name: [] for name in paths}
    peaks = dict.fromkeys(paths, 0.0)
    for i, x in enumerate(inputs):
        for name, run in paths.items():
            _reset_peak(device)
            _sync(device)
            start = time.perf_counter()
            rows, forward_passes = run(x, previous[name], i)
            _sync(device)
            elapsed = time.perf_counter() - start
            previous[name] = rows
            peaks[name] = max(peaks[name], _peak_mb(device))
            if i >= warmup:
                latencies[name].append(elapsed)
                passes[name].append(forward_passes)
                tokens[name].append(sum(len(r) for r in rows))
                outputs[name].append(rows)
    results = {
        name: {
            "latency_s": sum(latencies[name]) / len(latencies[name]),
            "generated_tokens": sum(tokens[name]) / len(tokens[name]),
            "forward_passes": sum(passes[name]) / len(passes[name]),
            "tokens_per_s": sum(tokens[name]) / sum(latencies[name]),
            "peak_memory_mb": peaks[name],
        }
        for name in paths
    }
    return results, outputs


def baseline_method(results: dict) -> str:
    """The method the latency ratios divide by: plain ``generate`` + digits (what VLA-0 deploys) where it wrote
    as many tokens as constrained ``generate``, else constrained ``generate`` itself (the same tokens as the fast
    decoder: plain ``generate`` with the grammar's logits processor)."""
    digits, reference = results.get(DIGITS), results[REFERENCE]
    if digits is not None and abs(digits["generated_tokens"] - reference["generated_tokens"]) <= (
        LENGTH_TOLERANCE * reference["generated_tokens"]
    ):
        return DIGITS
    return REFERENCE


def integer_predictability(policy, queries: list[list[list[int]]]) -> dict | None:
    """How many of the reference's integers the integer drafter predicts exactly, cold (from the chunk's
    integers before it) and with the same row's previous query as its reference. A draft stops at its first
    wrong digit, so this rate, set by how smoothly the model's chunks change from step to step, is what decides
    the fast decoder's passes per token on this model and data.

    ``queries`` are the reference rows of each query (token ids). None when there are no queries.
    """
    import numpy as np

    from clap_lightning.representations.drafts import IntegerDrafter

    representation = policy.representation
    # parse always gives (horizon, action_dim) bins: short outputs are padded, long ones truncated
    chunks = [
        [representation.parse(policy.decode(row)).bins.reshape(-1).tolist() for row in rows]
        for rows in queries
    ]
    if not any(chunks):
        return None
    dim = representation.action_dim
    drafter = IntegerDrafter(policy.ids, representation.num_integers, dim, representation.num_bins)
    cold, stream, per_dim = [], [], [[] for _ in range(dim)]
    for q, rows in enumerate(chunks):
        for r, values in enumerate(rows):
            reference = chunks[q - 1][r] if q > 0 else None
            for k in range(1, len(values)):
                guess = drafter.predict(values[:k], None, 1)
                hit = bool(guess) and int(round(guess[0])) == values[k]
                cold.append(hit)
                per_dim[k % dim].append(hit)
                if reference is not None:
                    guess = drafter.predict(values[:k], reference, 1)
                    stream.append(bool(guess) and int(round(guess[0])) == values[k])
    steps = np.asarray([values for rows in chunks for values in rows], dtype=float).reshape(
        -1, representation.horizon, dim
    )
    return {
        "cold": float(np.mean(cold)),
        "stream": float(np.mean(stream)) if stream else None,
        "cold_per_dim": [float(np.mean(h)) if h else None for h in per_dim],
        "median_step_change_per_dim": np.median(np.abs(np.diff(steps, axis=1)), axis=(0, 1)).tolist(),
        "first_step_from_text": _first_step_from_text(policy, queries, chunks, dim),
        # a model that writes the same chunk for different frames makes stream drafts right for no merit
        "identical_consecutive": _identical_consecutive(chunks),
    }


def _identical_consecutive(chunks: list[list[list[int]]]) -> float | None:
    """The fraction of consecutive queries (per row) whose chunks are identical, None for a single query."""
    pairs = [chunks[q][r] == chunks[q - 1][r] for q in range(1, len(chunks)) for r in range(len(chunks[q]))]
    return sum(pairs) / len(pairs) if pairs else None


def _first_step_from_text(policy, queries, chunks, dim: int) -> dict | None:
    """How well the text before the integers (CLAP's description: each dimension's mean over the chunk)
    predicts the chunk's first step, the drafter's only basis there on a cold query: exact hits and the median
    error in bins. None where the representation's text states nothing (VLA-0) or the policy has no grammar."""
    import itertools

    import numpy as np

    from clap_lightning.representations.segments import Integers

    grammar = getattr(policy, "grammar", None)
    if grammar is None:
        return None
    grammar = grammar()
    errors = []
    for rows, values_rows in zip(queries, chunks, strict=True):
        for row, values in zip(rows, values_rows, strict=True):
            states = grammar.walk(row)
            # the text before the integers (a description after them, the causal-order control's, drafts nothing)
            before = itertools.takewhile(
                lambda pair: not isinstance(pair[0], Integers), zip(grammar.segments, states, strict=True)
            )
            implied = next((v for s, st in before if (v := s.implied(st))), None)
            if implied is None:
                continue
            errors += [abs(round(v) - values[j]) for j, v in enumerate(implied[:dim]) if v is not None]
    if not errors:
        return None
    return {"exact": float(np.mean([e == 0 for e in errors])), "median_error": float(np.median(errors))}


def _observations(policy, data: str | None, episode: int, count: int, stride: int = 1, start: int = 0):
    """The queries' observations: an episode's frames ``stride`` steps apart from step ``start`` (and robot
    states, for a policy whose prompt carries them), or random frames (and mid-range states)."""
    import numpy as np

    from clap_lightning.observation import Observation

    stats = policy.metadata.state_stats
    if data is None:
        rng = np.random.default_rng(0)
        frame = lambda: rng.integers(0, 255, (128, 128, 3), dtype=np.uint8)  # noqa: E731
        state = None if stats is None else (np.asarray(stats.min) + np.asarray(stats.max)) / 2
        return [Observation(frame(), frame(), "pick up the black bowl", state) for _ in range(count)]
    from clap_lightning.data import LiberoHdf5Source

    source = LiberoHdf5Source([data])
    episodes = source.episodes()
    if not 0 <= episode < len(episodes):
        raise ValueError(f"bench --episode {episode}: {data} has {len(episodes)} episodes")
    info = episodes[episode]
    states = None if stats is None else source.states(episode)
    # Walk the episode's frames; a short episode is walked again from its start.
    if start >= info.length:
        raise ValueError(f"bench --start {start}: episode {episode} of {data} has {info.length} steps")
    steps = [(start + i * stride) % info.length for i in range(count)]
    return [
        Observation(*source.frames(episode, t), info.instruction, None if states is None else states[t])
        for t in steps
    ]


def _to_device(policy, inputs: dict) -> dict:
    parameter = next(policy.backbone.model.parameters())
    out = {k: v.to(parameter.device) for k, v in inputs.items()}
    if "pixel_values" in out:
        out["pixel_values"] = out["pixel_values"].to(parameter.dtype)
    return out


def _sync(device: str | None) -> None:
    if device and device.startswith("cuda"):
        torch.cuda.synchronize()


def _reset_peak(device: str | None) -> None:
    if device and device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()


def _peak_mb(device: str | None) -> float:
    if device and device.startswith("cuda"):
        return torch.cuda.max_memory_allocated() / 2**20
    # CPU: the process's peak resident set so far (monotone over the methods; KiB on Linux).
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _print(report: dict) -> None:
    out = sys.stdout
    out.write(
        f"bench: {report['representation']} on {report['device']} ({report['threads']} threads), "
        f"batch {report['batch_size']}, mean over {report['queries']} queries after {report['warmup']} warm-up\n"
    )
    out.write(f"ratio: latency over {report['baseline']}'s\n")
    header = f"{'method':26s} {'latency s':>10s} {'ratio':>6s} {'tokens':>7s} {'passes':>7s} {'pass/tok':>8s} {'tok/s':>7s} {'peak MB':>8s} identical"
    out.write(header + "\n")
    for name, r in report["methods"].items():
        out.write(
            f"{name:26s} {r['latency_s']:10.3f} {r['latency_ratio']:6.2f} {r['generated_tokens']:7.1f} "
            f"{r['forward_passes']:7.1f} {r['passes_per_token']:8.2f} {r['tokens_per_s']:7.1f} {r['peak_memory_mb']:8.0f} "
            f"{r['identical_to_grammar_generate']}\n"
        )
    hits = report.get("integer_predictability")
    if hits:
        stream = "n/a" if hits["stream"] is None else f"{hits['stream']:.0%}"
        dims = " ".join(f"{h:.0%}" if h is not None else "-" for h in hits["cold_per_dim"])
        changes = " ".join(f"{c:g}" for c in hits["median_step_change_per_dim"])
        out.write(
            f"integers the drafter predicts exactly: cold {hits['cold']:.0%}, "
            f"with the previous query {stream}; cold per dimension {dims}; median change per step (bins) {changes}\n"
        )
        same = hits.get("identical_consecutive")
        if same is not None:
            out.write(f"consecutive queries that wrote the identical chunk: {same:.0%}\n")
        text = hits.get("first_step_from_text")
        if text:
            out.write(
                f"a chunk's first step from the description before it: {text['exact']:.0%} of its integers "
                f"exactly, median error {text['median_error']:g} bins\n"
            )
    for line in target_lines(report):
        out.write(line + "\n")


TARGETS = {8: ("fast (cold)", 0.5), 1: ("fast (stream)", 0.25)}
"""The fast decoder's latency targets against the baseline (``baseline_method``) by query stride: every 8 steps (a
chunk executed whole) the cold path at most 0.5×; every step (temporal ensembling) the stream path at most 0.25×."""


def target_lines(report: dict) -> list[str]:
    """The target of this stride, met or not, with what decides it (passes per token, the drafter's hits)."""
    target = TARGETS.get(report["stride"])
    if target is None or target[0] not in report["methods"]:
        return []
    method, limit = target
    methods = report["methods"]
    r = methods[method]
    name = report.get("baseline") or baseline_method(methods)
    base = methods[name]
    ratio = r["latency_s"] / base["latency_s"]
    pass_cost = (r["latency_s"] / max(r["forward_passes"], 1)) / (
        base["latency_s"] / max(base["forward_passes"], 1)
    )
    verdict = "met" if ratio <= limit else "not met"
    of = "plain generate" if name == DIGITS else "constrained generate"
    lines = [
        f"target at stride {report['stride']}: {method} <= {limit}x of {of}: {ratio:.2f}x, {verdict} "
        f"({r['passes_per_token']:.2f} passes per token, a pass costing {pass_cost:.2f} generate steps)"
    ]
    if name != DIGITS and DIGITS in methods:
        lines.append(
            f"  (the baseline is constrained generate: plain generate + digits wrote "
            f"{methods[DIGITS]['generated_tokens']:.0f} tokens a query, the model's answer "
            f"{methods[REFERENCE]['generated_tokens']:.0f})"
        )
    same = (report.get("integer_predictability") or {}).get("identical_consecutive")
    if method == "fast (stream)" and same is not None and same > 0.5:
        lines.append(
            f"  but {same:.0%} of consecutive queries wrote the identical chunk: the previous query drafts a model "
            "that does not follow the frames; a walk from mid-episode (--start) measures one that must"
        )
    return lines
