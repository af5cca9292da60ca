"""Tests of ``bench``: every decoding path measured on the same queries, the fast ones token-identical."""

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from clap_lightning.commands.bench import bench
from clap_lightning.policy import Policy
from clap_lightning.tools.bench import bench_policy

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def checkpoint(clap_checkpoint):
    return clap_checkpoint


def test_bench_runs_every_path_on_the_same_queries(checkpoint, tmp_path):
    out = tmp_path / "bench.json"
    report = bench(checkpoint, queries=2, warmup=0, output=str(out))  # timing is not the subject here
    methods = report["methods"]
    assert list(methods) == [
        "generate+grammar",
        "generate+digits (VLA-0)",
        "fast (cold)",
        "fast (stream)",
        "fast (cold), full head",
    ]
    for name in ("fast (cold)", "fast (stream)", "fast (cold), full head"):
        assert methods[name]["identical_to_grammar_generate"]
        assert methods[name]["forward_passes"] < methods["generate+grammar"]["forward_passes"]
    assert report["baseline"] in ("generate+digits (VLA-0)", "generate+grammar")
    assert methods[report["baseline"]]["latency_ratio"] == 1.0
    assert (
        json.loads(out.read_text())["methods"]["fast (cold)"]["generated_tokens"]
        == (methods["fast (cold)"]["generated_tokens"])
    )


def test_bench_policy_selects_methods_and_matches_lengths(checkpoint):
    policy = Policy.from_checkpoint(checkpoint)
    report = bench_policy(
        policy, queries=1, warmup=0, methods=["generate+digits (VLA-0)"], equal_lengths=True
    )
    methods = report["methods"]
    assert list(methods) == ["generate+grammar", "generate+digits (VLA-0)"]  # the reference always runs
    # a digits-only text writes at least as many tokens as the reference query did
    assert (
        methods["generate+digits (VLA-0)"]["generated_tokens"]
        >= methods["generate+grammar"]["generated_tokens"]
    )
    with pytest.raises(ValueError, match=r"bench methods \['fast'\] are not among"):
        bench_policy(policy, queries=1, warmup=0, methods=["fast"])


def test_bench_gives_a_state_prompted_policy_the_episodes_states(checkpoint):
    """A policy trained with the robot state in its prompt (the quickstart's) is benched on the recorded
    states of the episode (random frames: the middle of the state range)."""
    from clap_lightning.actions import ActionStats
    from clap_lightning.tools.bench import _observations
    from tests.inference_helpers import write_smooth_data

    policy = Policy.from_checkpoint(checkpoint)
    assert all(o.state is None for o in _observations(policy, None, 0, 2))
    policy.metadata = dataclasses.replace(policy.metadata, state_stats=ActionStats((0.0,) * 8, (2.0,) * 8))
    random = _observations(policy, None, 0, 2)
    assert all(list(o.state) == [1.0] * 8 for o in random)
    import h5py
    import numpy as np

    from clap_lightning.data import LiberoHdf5Source

    data = write_smooth_data(checkpoint.rsplit("/", 1)[0] + "/states", episodes=1, steps=5)
    with h5py.File(next(Path(data).glob("*.hdf5")), "a") as handle:
        obs = handle["data/demo_0/obs"]
        obs["ee_states"] = np.arange(30, dtype=np.float32).reshape(5, 6)
        obs["gripper_states"] = np.full((5, 2), 0.04, dtype=np.float32)

    states = LiberoHdf5Source([data]).states(0)
    walked = _observations(policy, data, 0, 7)  # a short episode is walked again from its start
    assert [list(o.state) for o in walked] == [list(states[t % 5]) for t in range(7)]
    # stride 2: the frames a policy executing 2-step chunks is queried at, cycling over the 5 steps
    strided = _observations(policy, data, 0, 4, stride=2)
    assert [list(o.state) for o in strided] == [list(states[t]) for t in (0, 2, 4, 1)]
    # from step 3: the walk starts mid-episode
    started = _observations(policy, data, 0, 3, stride=2, start=3)
    assert [list(o.state) for o in started] == [list(states[t]) for t in (3, 0, 2)]
    with pytest.raises(ValueError, match="bench --stride must be >= 1"):
        bench_policy(policy, data, queries=1, warmup=0, stride=0)
    with pytest.raises(ValueError, match="bench --start 5: episode 0 of .* has 5 steps"):
        _observations(policy, data, 0, 1, start=5)


def test_integer_predictability_counts_exact_draft_hits():
    """Constant actions: every integer after the first step is predicted exactly (49 of the 55 after the
    first); with the previous query's identical chunk as reference, all 55."""
    from types import SimpleNamespace

    from clap_lightning.representations import Vla0Representation
    from clap_lightning.tools.bench import integer_predictability

    chunk = [100, 200, 300, 400, 500, 600, 1000] * 8
    policy = SimpleNamespace(
        representation=Vla0Representation(), ids=None, decode=lambda row: " ".join(map(str, row))
    )
    hits = integer_predictability(policy, [[chunk], [chunk]])
    assert hits["identical_consecutive"] == 1.0  # the same chunk for both queries
    assert hits["cold"] == pytest.approx(49 / 55)
    assert hits["stream"] == pytest.approx(1.0)
    assert hits["cold_per_dim"][1] == pytest.approx(7 / 8) and hits["cold_per_dim"][0] == 1.0
    assert hits["median_step_change_per_dim"] == [0.0] * 7


def test_bench_reports_how_well_the_description_predicts_a_chunks_first_step():
    from backbones import TinyBackbone
    from clap_lightning.actions import ActionStats
    from clap_lightning.observation import ImagePreprocessing
    from clap_lightning.representations import ClapRepresentation
    from clap_lightning.spec import DataMetadata
    from clap_lightning.template import ActionUnits
    from clap_lightning.tools.bench import integer_predictability

    stats = ActionStats((-0.9375,) * 3 + (-0.375,) * 3 + (-1.0,), (0.9375,) * 3 + (0.375,) * 3 + (1.0,))
    metadata = DataMetadata(stats, ActionUnits(), ImagePreprocessing(image_size=64))
    policy = Policy(TinyBackbone(), ClapRepresentation(), metadata)
    # "move forward 4 cm": x 0.1 per step -> bin 553, the unsaid dimensions 500, close -> 1000; the chunk's
    # first step misses x by 3 and pitch by 20 bins
    first = [550, 500, 500, 500, 520, 500, 1000]
    text = "move forward 4 cm, close gripper\n</think>\n\n" + " ".join(map(str, first * 8)) + "<|im_end|>"
    row = policy.backbone.tokenizer.encode(text, add_special_tokens=False)
    hits = integer_predictability(policy, [[row]])
    assert hits["first_step_from_text"] == {"exact": 5 / 7, "median_error": 0.0}
    # the causal-order control writes its description after the integers: nothing predicts their first step
    from clap_lightning.representations import ClapSuffixRepresentation

    suffix = Policy(TinyBackbone(), ClapSuffixRepresentation(), metadata)
    text = " ".join(map(str, first * 8)) + "\nmove forward 4 cm, close gripper<|im_end|>"
    row = suffix.backbone.tokenizer.encode(text, add_special_tokens=False)
    assert integer_predictability(suffix, [[row]])["first_step_from_text"] is None


def test_bench_names_the_strides_target_and_what_decides_it():
    from clap_lightning.tools.bench import target_lines

    def method(latency, passes, tokens=200):
        return {"latency_s": latency, "forward_passes": passes, "generated_tokens": tokens,
                "passes_per_token": passes / tokens}  # fmt: skip

    methods = {
        "generate+grammar": method(2.0, 200),
        "generate+digits (VLA-0)": method(2.0, 200, tokens=205),  # as many tokens, within 5 %
        "fast (cold)": method(1.2, 80),
        "fast (stream)": method(0.4, 25),
    }
    assert target_lines({"stride": 8, "methods": methods}) == [
        "target at stride 8: fast (cold) <= 0.5x of plain generate: 0.60x, not met "
        "(0.40 passes per token, a pass costing 1.50 generate steps)"
    ]
    assert target_lines({"stride": 1, "methods": methods})[0].startswith(
        "target at stride 1: fast (stream) <= 0.25x of plain generate: 0.20x, met"
    )
    # a CLAP model allowed digits only ends at once: the ratio is to constrained generate, and says so
    short = {
        **methods,
        "generate+digits (VLA-0)": method(0.1, 10, tokens=10),
        "generate+grammar": method(4.0, 200),
    }
    lines = target_lines({"stride": 8, "methods": short})
    assert lines[0].startswith("target at stride 8: fast (cold) <= 0.5x of constrained generate: 0.30x, met")
    assert lines[1] == (
        "  (the baseline is constrained generate: plain generate + digits wrote 10 tokens a query, the model's "
        "answer 200)"
    )
    assert target_lines({"stride": 4, "methods": methods}) == []  # no target at that stride
    # a stream ratio met by a model that wrote one chunk for most frames says so
    blind = {"stride": 1, "methods": methods, "integer_predictability": {"identical_consecutive": 0.8}}
    assert (
        len(target_lines(blind)) == 2
        and "80% of consecutive queries wrote the identical chunk" in (target_lines(blind)[1])
    )
    tracking = {"stride": 1, "methods": methods, "integer_predictability": {"identical_consecutive": 0.1}}
    assert len(target_lines(tracking)) == 1
