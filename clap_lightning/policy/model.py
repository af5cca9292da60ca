"""The Policy: observations in, (horizon, 7) action chunks out, through the training code's own pieces."""

from __future__ import annotations

import time
from collections.abc import Hashable, Sequence
from pathlib import Path

import numpy as np
import torch
from transformers import LogitsProcessorList

from backbones.base import Backbone
from clap_lightning.collate import PromptBuilder, pad_rows
from clap_lightning.observation import Observation
from clap_lightning.policy.decoding import GREEDY, ConstrainedDecoder, DecodeStats, greedy_generate
from clap_lightning.policy.interface import ChunkPolicy
from clap_lightning.representations.base import ParsedChunk, Representation, TokenIds
from clap_lightning.representations.grammar import ActionGrammar, bind_segments
from clap_lightning.spec import DataMetadata, PolicySpec, read_checkpoint, read_export_config


class Policy(ChunkPolicy):
    """A trained VLA policy (a ``policy.interface.ChunkPolicy`` that writes text and drafts from its streams).

    Decoding is constrained greedy (``ActionGrammar``). With ``fast_decoding`` (the default) it runs through
    ``clap_lightning.policy.decoding.ConstrainedDecoder``: the same tokens as ``generate`` with the grammar
    as logits processor, in fewer forward passes (grammar-forced tokens are not decoded one by one; drafts are
    verified several tokens per pass). The previous query's output of each observation stream is the best draft
    (actions are smooth); a single observation is stream 0, a batch names its streams with ``streams=``.

    Args:
        backbone: the VLM (weights already trained).
        representation: how the model writes actions.
        metadata: action statistics, units, image preprocessing and camera size from the training data.
        fast_decoding: draft-and-verify decoding (token-identical to ``generate``); False calls ``generate``.
        max_draft: draft tokens verified per row and forward pass (fast decoding).
        stream_drafts: use each stream's previous output as a draft (fast decoding).
        compile: run fast decoding's verification forwards through ``torch.compile`` (compiled once per model, on
            first use; token-identical; see ``clap_lightning.policy.decoding``). Ignored by ``generate``.
        cost_aware_drafts: feed only the part of each draft that pays for itself, judged from this model's
            measured pass costs and draft acceptance (``clap_lightning.policy.pass_costs``); False feeds whole drafts.
        closed_head: in passes that read only grammar-closed positions, compute the logits of the grammar's closed
            ids only (37 for CLAP, 12 for VLA-0) instead of the whole vocabulary's (``clap_lightning.policy.decoding``);
            False keeps the full head.
    """

    def __init__(
        self,
        backbone: Backbone,
        representation: Representation,
        metadata: DataMetadata,
        fast_decoding: bool = True,
        max_draft: int = 12,
        stream_drafts: bool = True,
        compile: bool = False,
        cost_aware_drafts: bool = True,
        closed_head: bool = True,
    ) -> None:
        self.backbone, self.representation, self.metadata = backbone, representation, metadata
        self.closed_head = closed_head
        self.fast_decoding, self.max_draft, self.stream_drafts = fast_decoding, max_draft, stream_drafts
        self.compile, self.cost_aware_drafts = compile, cost_aware_drafts
        self.last_stats = None  # DecodeStats of the latest generate_chunks call
        self._previous: dict[Hashable, list[int]] = {}
        self._last_tokens: list[list[int]] = []
        self.discretizer = representation.action_format.discretizer(metadata.stats)
        self.prompts = PromptBuilder(
            backbone.processor, representation, metadata.state_stats, metadata.state_bins
        )
        tokenizer = backbone.tokenizer
        self.ids = TokenIds.from_tokenizer(tokenizer, backbone.end_of_turn_token)
        self._segments = bind_segments(
            representation.generation_segments(metadata.stats, metadata.units), tokenizer, self.ids
        )
        self.pad_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else self.ids.eos

    def spec(self) -> PolicySpec:
        """What this policy is, minus its weights (what checkpoints and exports store)."""
        return PolicySpec.of(self.backbone, self.representation, self.metadata)

    @property
    def horizon(self) -> int:
        """Steps of each chunk (its representation's action format's)."""
        return self.representation.action_format.horizon

    @staticmethod
    def default_device(device: str | None, local_rank: int = 0) -> str:
        """The commands' one meaning of ``--device``: the device named, or with None this process's CUDA device
        when there is one, else the CPU."""
        if device is not None:
            return device
        import torch

        return f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"

    @classmethod
    def from_checkpoint(cls, path: str, device: str | None = None, **options) -> Policy:
        """Load from a Lightning checkpoint written by ``fit`` (the backbone is rebuilt from its spec), or from a
        folder written by ``export`` (see ``from_pretrained``). ``options`` are the constructor's decoding options."""
        if Path(path).is_dir():
            return cls.from_pretrained(path, device=device, **options)
        spec, state = read_checkpoint(path)
        backbone = spec.build_backbone()
        representation = spec.build_representation()
        missing, unexpected = backbone.load_state_dict(state, strict=False)
        missing = [k for k in missing if "rotary" not in k and "inv_freq" not in k]
        if missing or unexpected:
            raise ValueError(
                f"{path}: checkpoint weights do not fit the backbone (missing {missing[:5]}, unexpected {unexpected[:5]})"
            )
        policy = cls(backbone, representation, spec.metadata, **options)
        backbone.eval()
        if device is not None:
            backbone.to(device)
        return policy

    @classmethod
    def from_pretrained(cls, folder: str, device: str | None = None, **options) -> Policy:
        """Load a folder written by ``python -m clap_lightning export`` (a plain HF model + ``action_config.json``)."""
        from backbones.hf import HFBackbone

        spec, config = read_export_config(folder)
        representation = spec.build_representation()
        backbone = HFBackbone(str(folder), dtype=config.get("dtype", "float32"))
        policy = cls(backbone, representation, spec.metadata, **options)
        backbone.eval()
        if device is not None:
            backbone.to(device)
        return policy

    def reset(self, stream: Hashable | None = None) -> None:
        """Forget the previous outputs used as drafts (of one stream, or all): call at an episode start."""
        if stream is None:
            self._previous.clear()
        else:
            self._previous.pop(stream, None)

    # -- acting --------------------------------------------------------------------------------------
    def act(
        self, observations: Observation | Sequence[Observation], streams: Sequence[Hashable] | None = None
    ) -> np.ndarray:
        """Action chunks in the environment's units: (horizon, D) for one observation, (B, horizon, D) for many.

        ``streams`` names the observation stream (e.g. the env) of each row, so that fast decoding drafts from
        that stream's previous output (None entries: no stream); one observation is stream 0.
        """
        single = isinstance(observations, Observation)
        chunks, _, _ = self.act_with_details(
            [observations] if single else list(observations), streams=streams
        )
        return chunks[0] if single else chunks

    def act_with_details(
        self, observations: Sequence[Observation], streams: Sequence[Hashable] | None = None
    ) -> tuple[np.ndarray, list[ParsedChunk], list[str]]:
        """Chunks, parse reports and the generated texts for a batch of observations."""
        if not observations:
            return np.zeros((0, self.horizon, self.metadata.stats.dim), np.float32), [], []
        inputs = self.prompt_inputs(observations)
        if streams is None and len(observations) == 1:
            streams = [0]
        if streams is not None and len(streams) != len(observations):
            raise ValueError(f"streams: {len(streams)} names for {len(observations)} observations")
        references = None
        if streams is not None and self.stream_drafts:
            references = [self._previous.get(s) if s is not None else None for s in streams]
        chunks, parsed, texts = self.generate_chunks(inputs, references=references)
        if streams is not None:
            self._previous.update(
                (s, t) for s, t in zip(streams, self._last_tokens, strict=False) if s is not None
            )
        return chunks, parsed, texts

    def prompt_inputs(self, observations: Sequence[Observation]) -> dict[str, torch.Tensor]:
        """Left-padded model inputs for observations: the training preprocessing and chat template. Observations
        whose frames differ in size (clients of one server batch) are preprocessed per size, each row alike."""
        shapes = [(np.shape(o.agentview), np.shape(o.wrist)) for o in observations]
        images: list = [None] * len(observations)
        for shape in dict.fromkeys(shapes):
            rows = [i for i, s in enumerate(shapes) if s == shape]
            agent = np.stack([np.asarray(observations[i].agentview) for i in rows])
            wrist = np.stack([np.asarray(observations[i].wrist) for i in rows])
            for i, image in zip(rows, self.metadata.image.batch(agent, wrist, train=False), strict=True):
                images[i] = image
        rows, vision = self.prompts.encode(
            images, [o.instruction for o in observations], [o.state for o in observations]
        )
        inputs = pad_rows(rows, {"input_ids": self.pad_id}, left=True)
        return {**inputs, **vision}

    @torch.no_grad()
    def generate_chunks(
        self, inputs: dict[str, torch.Tensor], references: list[list[int] | None] | None = None
    ) -> tuple[np.ndarray, list[ParsedChunk], list[str]]:
        """Constrained greedy generation from prompt inputs (left-padded), parsed and de-normalized.

        ``references``: per row, the ids generated for the previous observation of its stream (drafts only; the
        output does not depend on them).
        """
        generated = self.generate_tokens(inputs, references)
        texts = [self.decode(tokens) for tokens in generated]
        parsed = [self.representation.parse(text) for text in texts]
        chunks = np.stack([self.discretizer.decode(p.bins) for p in parsed])
        return chunks, parsed, texts

    @torch.no_grad()
    def generate_tokens(
        self,
        inputs: dict[str, torch.Tensor],
        references: list[list[int] | None] | None = None,
        fast: bool | None = None,
    ) -> list[list[int]]:
        """Generated ids per row (end of turn included): the decoding step alone, either path."""
        model = self.backbone.model
        parameter = next(model.parameters())
        inputs = {k: v.to(parameter.device) for k, v in inputs.items()}
        if "pixel_values" in inputs:
            inputs["pixel_values"] = inputs["pixel_values"].to(parameter.dtype)
        fast = self.fast_decoding if fast is None else fast
        if fast:
            decoder = ConstrainedDecoder(
                self.backbone,
                self.grammar(),
                self.ids.eos,
                self.pad_id,
                self.max_new_tokens,
                max_draft=self.max_draft,
                compile=self.compile,
                cost_aware=self.cost_aware_drafts,
                closed_head=self.closed_head,
            )
            generated = decoder.decode(inputs, references)
            self.last_stats = decoder.stats
        else:
            start = time.perf_counter()
            output = greedy_generate(
                self.backbone,
                inputs,
                LogitsProcessorList([self.grammar()]),
                self.max_new_tokens,
                self.ids.eos,
                self.pad_id,
            )
            generated = [self._trim(row) for row in output[:, inputs["input_ids"].shape[1] :].tolist()]
            count = sum(len(row) for row in generated)
            # generate runs one forward pass per generated token of its longest row
            passes = max((len(row) for row in generated), default=0)
            self.last_stats = DecodeStats(
                forward_passes=passes, generated_tokens=count, seconds=time.perf_counter() - start
            )
        self._last_tokens = generated
        return generated

    def _trim(self, tokens: list[int]) -> list[int]:
        """A generate row cut after its end of turn (finished rows are padded)."""
        return tokens[: tokens.index(self.ids.eos) + 1] if self.ids.eos in tokens else tokens

    def grammar(self) -> ActionGrammar:
        """A fresh grammar of the representation's segments (one per decoding call: it holds row state)."""
        return ActionGrammar(self._segments, self.ids)

    @property
    def max_new_tokens(self) -> int:
        return ActionGrammar(self._segments, self.ids).max_tokens()

    def decoding(self) -> dict:
        """How this policy decodes (``decoding.GREEDY``, the path and its token cap): what the model card and the
        server's ``/info`` state."""
        path = "fast (draft and verify, token-identical to generate)" if self.fast_decoding else "generate"
        return {**GREEDY, "path": path, "max_new_tokens": self.max_new_tokens}

    def decode(self, tokens: list[int]) -> str:
        """Generated ids → text, stopping at end of turn and dropping padding."""
        if self.ids.eos in tokens:
            tokens = tokens[: tokens.index(self.ids.eos)]
        tokens = [t for t in tokens if t != self.pad_id]
        return self.backbone.tokenizer.decode(tokens, skip_special_tokens=False)
