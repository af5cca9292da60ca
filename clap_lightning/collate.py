"""Batches for the VLM: chat-template prompts with the image, the representation's completion, labels."""

from __future__ import annotations

import warnings

import numpy as np
import torch

from backbones.base import vision_input_names
from clap_lightning.actions import ActionStats, Discretizer
from clap_lightning.qwen_vl_inputs import QwenVLInputs
from clap_lightning.representations.base import IGNORE_INDEX, Representation, TokenIds
from clap_lightning.template import ActionUnits


class PromptBuilder:
    """Renders and tokenizes prompts (system + image + instruction + generation prompt) for a backbone.

    Args:
        processor: the backbone's HF processor (tokenizer + image processor + chat template).
        representation: the output representation (system prompt, thinking on/off).
        state_stats: with them the user turn also carries the robot state, binned like the actions:
            ``<instruction>\nState: 8 integers`` (``data.state: true``); None: instruction only.
        state_bins: bins of each state dimension (``data.state_bins``); None: the representation's ``num_bins``.
    """

    def __init__(
        self,
        processor,
        representation: Representation,
        state_stats: ActionStats | None = None,
        state_bins: int | None = None,
    ) -> None:
        self.processor, self.representation = processor, representation
        bins = representation.num_bins if state_bins is None else state_bins
        self.state_grid = None if state_stats is None else Discretizer(state_stats, bins)
        self._frame = self._template_frame()
        self._fast = QwenVLInputs(processor) if QwenVLInputs.supports(processor) else None
        if representation.enable_thinking and not self.prompt_text("x").endswith("<think>\n"):
            raise ValueError(
                f"{type(representation).__name__} writes a <think> span, but this backbone's chat template does not "
                "open one with enable_thinking=True (Qwen3.5's does); use Vla0Representation with this backbone"
            )

    def prompt_text(self, instruction: str) -> str:
        """The chat template rendered around the user turn's text."""
        if self._frame is not None and instruction == instruction.strip():
            head, tail = self._frame
            return head + instruction + tail
        return self._render(instruction)

    def _render(self, instruction: str) -> str:
        return self.processor.apply_chat_template(
            self.representation.messages(instruction),
            add_generation_prompt=True,
            enable_thinking=self.representation.enable_thinking,
            tokenize=False,
        )

    def _template_frame(self) -> tuple[str, str] | None:
        """The rendered template's text before and after the user turn, when the template copies a text without
        outer whitespace verbatim (checked on probes like the prompts it will see; texts with outer whitespace,
        which templates may trim, are always rendered); None renders every prompt (a template that escapes or
        rewrites its content). Rendering runs Jinja per prompt; the frame is a concatenation."""
        sentinel = "\x00user\x00"
        rendered = self._render(sentinel)
        if rendered.count(sentinel) != 1:
            return None
        head, tail = rendered.split(sentinel)
        probes = (
            "put the bowl on the plate",
            "pick up the bowl\nState: 0 1000 512 7 99 3 250 500",
            "a\n\nb",
        )
        if any(self._render(p) != head + p + tail for p in probes):
            return None
        return head, tail

    def user_text(self, instruction: str, state: np.ndarray | None = None, where: str = "observation") -> str:
        """The user turn's text: the instruction, then the robot state when the prompt carries one."""
        if self.state_grid is None:
            return instruction
        if state is None:
            raise ValueError(
                f"{where}: this policy was trained with the robot state in its prompt (data.state: true) but "
                f"the observation has no state; give {self.state_grid.stats.dim} numbers (LIBERO: eef position, "
                "eef axis-angle, gripper finger positions)"
            )
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        if len(state) != self.state_grid.stats.dim:
            raise ValueError(
                f"{where}: state has {len(state)} numbers, the policy was trained on {self.state_grid.stats.dim}"
            )
        bins = self.state_grid.encode(state, where=f"{where} state", clip=True)
        return f"{instruction}\nState: {' '.join(str(int(b)) for b in bins)}"

    def encode(
        self,
        images: list[torch.Tensor],
        instructions: list[str],
        states: list[np.ndarray | None] | None = None,
    ) -> tuple[list[dict], dict]:
        """Per-row unpadded token fields, and the per-image tensors (pixel values, grid sizes)."""
        states = states if states is not None else [None] * len(instructions)
        users = [
            self.user_text(i, s, where=f"observation {r}")
            for r, (i, s) in enumerate(zip(instructions, states, strict=True))
        ]
        # the processor's outputs computed directly (Qwen-VL frames at size): checked against it on first use
        frame = self._frame if all(u == u.strip() for u in users) else None
        fast = self._fast.encode(images, frame, users) if self._fast is not None else None
        if fast is not None:
            key = (tuple(images[0].shape), frame)
            if self._fast.checked(key):
                return fast["rows"], fast["vision"]
        rows, vision = self._processor_encode(images, users)
        if fast is not None and self._fast.check(key, fast, rows, vision):
            return fast["rows"], fast["vision"]
        return rows, vision

    def _processor_encode(self, images: list[torch.Tensor], users: list[str]) -> tuple[list[dict], dict]:
        """The HF processor's path: render each prompt, expand the image tokens, tokenize, patch the images."""
        texts = [self.prompt_text(u) for u in users]
        out = self.processor(text=texts, images=[[img] for img in images], padding=True, return_tensors="pt")
        vision_names = vision_input_names(self.processor)  # per image; everything else is per token
        per_token = [k for k in out if k not in vision_names]
        rows = []
        for r in range(len(texts)):
            keep = out["attention_mask"][r].bool()
            rows.append({k: out[k][r][keep] for k in per_token if k != "attention_mask"})
        vision = {k: v for k, v in out.items() if k not in per_token}
        return rows, vision


def long_tensor(values: list[int]) -> torch.Tensor:
    """A list of token ids as an int64 tensor (through numpy: ≈ 5× faster than ``torch.tensor`` on a list)."""
    return torch.from_numpy(np.array(values, dtype=np.int64))


def pad_rows(
    rows: list[dict[str, torch.Tensor]], pad_values: dict[str, int], left: bool
) -> dict[str, torch.Tensor]:
    """Stack variable-length 1-D fields, padding right (training) or left (generation), with an attention mask."""
    length = max(len(row["input_ids"]) for row in rows)
    batch: dict[str, torch.Tensor] = {}
    for key in rows[0]:
        fill = pad_values.get(key, 0)
        stacked = torch.full((len(rows), length), fill, dtype=rows[0][key].dtype)
        for r, row in enumerate(rows):
            n = len(row[key])
            if left:
                stacked[r, length - n :] = row[key]
            else:
                stacked[r, :n] = row[key]
        batch[key] = stacked
    mask = torch.zeros((len(rows), length), dtype=torch.long)
    for r, row in enumerate(rows):
        n = len(row["input_ids"])
        if left:
            mask[r, length - n :] = 1
        else:
            mask[r, :n] = 1
    batch["attention_mask"] = mask
    return batch


class Collator:
    """Turns dataset samples into model batches (picklable: it runs in DataLoader workers).

    Training batches hold ``input_ids`` (masked integers read ``?``), ``labels`` (the assistant turn only),
    ``action_mask`` and the vision tensors. Validation batches add left-padded ``prompt_*`` fields for
    constrained generation and the physical ``actions`` for the decoded-L1 metric.
    """

    def __init__(
        self,
        processor,
        representation: Representation,
        discretizer: Discretizer,
        units: ActionUnits,
        eos_token: str,
        train: bool,
        seed: int = 0,
        state_stats: ActionStats | None = None,
        state_bins: int | None = None,
    ) -> None:
        self.prompts = PromptBuilder(processor, representation, state_stats, state_bins)
        self.processor, self.representation, self.discretizer, self.units = (
            processor,
            representation,
            discretizer,
            units,
        )
        self.tokenizer = getattr(processor, "tokenizer", processor)
        self.ids = TokenIds.from_tokenizer(self.tokenizer, eos_token)
        self.pad_id = self.tokenizer.pad_token_id if self.tokenizer.pad_token_id is not None else self.ids.eos
        self.train, self.seed = train, seed
        self._rng: np.random.Generator | None = None
        self._clipped: str | None = None  # the first validation sample whose targets were clipped

    def _validation_target(self, chunk: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
        """A validation chunk and its bins, clipped to the action statistics when it leaves them.

        ``fit`` takes its statistics over the validation data too, so this happens only when a trained
        checkpoint is validated on other demos (``validate --ckpt_path`` with another ``data.val_source``): the
        model can write only the range it was trained on, so the targets it is scored against are clipped to
        it, with one warning naming the first such sample (a whole set far outside says other units)."""
        stats = self.discretizer.stats
        clipped = np.clip(
            chunk, np.asarray(stats.min, dtype=chunk.dtype), np.asarray(stats.max, dtype=chunk.dtype)
        )
        if self._clipped is None and not np.array_equal(clipped, chunk):
            self._clipped = name
            worst = float(np.abs(clipped - chunk).max())
            warnings.warn(
                f"validation targets of {name} lie outside the checkpoint's action statistics (by up to "
                f"{worst:.4g}); they are clipped to them (the range the model writes). Later samples may be "
                "too; this warns once",
                stacklevel=3,
            )
        return clipped, self.discretizer.encode(clipped, where=name)

    def reseed(self, *keys: int) -> None:
        """Make the next batches' masking randomness a function of ``(seed, *keys)`` (e.g. the batch index)."""
        self._rng = np.random.default_rng([self.seed, *keys])

    def _generator(self) -> np.random.Generator | None:
        if not self.train:
            return None
        if self._rng is None:
            info = torch.utils.data.get_worker_info()
            worker = info.id if info is not None else 0
            # torch seeds each worker differently per epoch; derive masking randomness from it.
            self._rng = np.random.default_rng([self.seed, worker, torch.initial_seed() % 2**32])
        return self._rng

    def __call__(self, samples: list[dict]) -> dict:
        rows, vision = self.prompts.encode(
            [s["image"] for s in samples],
            [s["instruction"] for s in samples],
            [s["state"].numpy() if "state" in s else None for s in samples],
        )
        rng = self._generator()
        full_rows = []
        for sample, row in zip(samples, rows, strict=True):
            chunk = sample["actions"].numpy()
            if self.train:
                bins = self.discretizer.encode(chunk, where=sample["name"])
            else:
                chunk, bins = self._validation_target(chunk, sample["name"])
            completion = self.representation.completion(
                self.tokenizer, self.ids, bins, chunk, self.units, rng
            )
            prompt_len = len(row["input_ids"])
            full = {
                "input_ids": torch.cat([row["input_ids"], long_tensor(completion.input_ids)]),
                "labels": torch.cat(
                    [torch.full((prompt_len,), IGNORE_INDEX), long_tensor(completion.labels)]
                ),
                "action_mask": torch.cat(
                    [
                        torch.zeros(prompt_len, dtype=torch.bool),
                        torch.from_numpy(np.array(completion.action_mask, dtype=bool)),
                    ]
                ),
            }
            for key in row:
                if key != "input_ids":  # per-token vision markers: the completion is text
                    full[key] = torch.cat(
                        [row[key], torch.zeros(len(completion.input_ids), dtype=row[key].dtype)]
                    )
            full_rows.append(full)
        batch = pad_rows(full_rows, {"input_ids": self.pad_id, "labels": IGNORE_INDEX}, left=False)
        batch.update(vision)
        if not self.train:
            prompt = pad_rows(rows, {"input_ids": self.pad_id}, left=True)
            batch.update({f"prompt_{k}": v for k, v in prompt.items()})
            batch["actions"] = torch.stack([s["actions"] for s in samples])
        return batch
