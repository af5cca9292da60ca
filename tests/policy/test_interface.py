"""The chunk-policy interface: ``act`` is all a policy writes, the rollout calls ``act_with_details``, and a policy
that does not implement the interface is refused before any episode runs."""

import numpy as np
import pytest

from clap_lightning.policy.interface import ChunkPolicy, check_chunk_policy
from clap_lightning.sim.protocol import RolloutProtocol
from clap_lightning.sim.rollout import act_on_batch, run_episode
from tests.sim.fake_env import FakeChunkPolicy, FakeLiberoEnv


def test_the_default_details_are_the_chunks_and_no_text_whatever_the_streams():
    policy = FakeChunkPolicy(horizon=3)
    env = FakeLiberoEnv("libero_spatial", 0)
    observations = [env.to_observation(env.reset(0))] * 2
    chunks, parsed, texts = policy.act_with_details(observations, streams=["a", "b"])
    assert chunks.shape == (2, 3, 7) and parsed is None and texts is None
    chunks, notes = act_on_batch(policy, observations, [0, 1])
    assert chunks.shape == (2, 3, 7)
    assert [set(note) for note in notes] == [{"latency_s", "batch_size"}] * 2  # no text, no status


def test_a_policy_that_only_looks_like_one_is_refused_naming_what_to_implement():
    class DuckTyped:
        horizon = 8

        def act(self, observations):
            return np.zeros((len(observations), self.horizon, 7))

    with pytest.raises(TypeError, match="run_episode: DuckTyped is not a .*ChunkPolicy; subclass it"):
        run_episode(FakeLiberoEnv("libero_spatial", 0), 0, RolloutProtocol(), policy=DuckTyped())
    assert check_chunk_policy(FakeChunkPolicy(), "here").horizon == 8
    with pytest.raises(TypeError, match="Can't instantiate abstract class"):
        ChunkPolicy()
