"""A Qwen-VL processor's outputs computed in torch, for frames the preprocessing already brought to its size.

transformers' Qwen2-VL image processor (which Qwen2.5-VL, Qwen3-VL and Qwen3.5 use) converts each image to
numpy, resizes it to ``smart_resize``'s size, rescales, normalises and cuts it into patches; the processor then
expands ``<|image_pad|>`` to one token per merged patch and tokenizes the whole prompt. On a CPU that was the
largest stage of the training data path (``benchmarks/bench_data.py`` measures it). Here:

- pixels: frames whose size ``smart_resize`` keeps (the quickstart's 128 px with the small tiny model) are
  normalised and patched with one reshape and permute for the whole batch; frames it resizes (the paper configs'
  224 px, enlarged to the released processor's 256 px minimum) are resized first with PIL as the processor's PIL
  backend does (a processor of the torchvision backend resizes with its own kernels: such frames take its path);
- tokens: the chat template's text before and after the user turn (``PromptBuilder``'s frame) is tokenized once
  per image token count; each row tokenizes only its user turn (instruction, state) between them. Special tokens
  (``<|vision_end|>``, ``<|im_end|>``) bound that text, so its tokens do not depend on what surrounds it.

Every new input signature (image size, prompt frame) is computed both ways on its first batch and compared (ids
and token types equal, pixel values within float rounding); a difference turns the fast path off for good with
a warning naming what differed, so the outputs are always the processor's. Processors of other families, and
frames a torchvision-backend processor would resize, take the processor's own path.
"""

from __future__ import annotations

import sys
import warnings

import numpy as np
import torch

_PIXEL_TOLERANCE = 1e-5  # the processor normalises in float32 numpy, here in float32 torch


class QwenVLInputs:
    """Token and pixel inputs equal to ``processor(text=..., images=...)`` for Qwen-VL-family processors.

    Args:
        processor: the backbone's HF processor (tokenizer + Qwen2-VL-style image processor).
    """

    def __init__(self, processor) -> None:
        self.processor = processor
        self.tokenizer = getattr(processor, "tokenizer", processor)
        image = processor.image_processor
        self.patch, self.merge = int(image.patch_size), int(image.merge_size)
        self.temporal = int(image.temporal_patch_size)
        self.scale = float(image.rescale_factor) if image.do_rescale else 1.0
        self.mean = torch.tensor(image.image_mean, dtype=torch.float32).view(1, -1, 1, 1)
        self.std = torch.tensor(image.image_std, dtype=torch.float32).view(1, -1, 1, 1)
        self.normalize = bool(image.do_normalize)
        size = image.size
        get = size.get if isinstance(size, dict) else lambda key: getattr(size, key, None)
        self.min_pixels, self.max_pixels = get("shortest_edge"), get("longest_edge")
        self.resize = getattr(image, "do_resize", True) is not False
        # the size rule of this image processor's own module (None: unknown, its frames take the processor)
        self.smart_resize = getattr(sys.modules.get(type(image).__module__), "smart_resize", None)
        # the PIL backend resizes uint8 frames with PIL (``np_resize``): reproduced exactly by calling PIL
        self.pil_resample = getattr(image, "resample", None) if type(image).__name__.endswith("Pil") else None
        self.image_token = processor.image_token
        self.image_id = self.tokenizer.convert_tokens_to_ids(self.image_token)
        self.mm_token_types = bool(getattr(processor, "return_mm_token_type_ids", False))
        self.enabled = True
        self._checked: set = set()
        self._head: dict[tuple[str, int], list[int]] = {}
        self._tail: dict[str, list[int]] = {}

    @classmethod
    def supports(cls, processor) -> bool:
        """Whether ``processor`` is a Qwen-VL-family processor this class reproduces."""
        image = getattr(processor, "image_processor", None)
        needed = ("patch_size", "merge_size", "temporal_patch_size", "image_mean", "image_std", "size")
        if image is None or not all(getattr(image, name, None) is not None for name in needed):
            return False
        return getattr(processor, "image_token", None) is not None and "Qwen2VLImageProcessor" in "".join(
            c.__name__ for c in type(image).__mro__
        )

    def target_size(self, height: int, width: int) -> tuple[int, int] | None:
        """The size the processor brings a ``height`` × ``width`` image to, or None where unknown here."""
        factor = self.patch * self.merge
        if not self.resize:
            return (height, width) if height % factor == 0 and width % factor == 0 else None
        if self.min_pixels is None or self.max_pixels is None or self.smart_resize is None:
            return None
        return tuple(
            self.smart_resize(
                height, width, factor=factor, min_pixels=self.min_pixels, max_pixels=self.max_pixels
            )
        )

    def encode(
        self, images: list[torch.Tensor], frame: tuple[str, str] | None, user_texts: list[str]
    ) -> dict[str, torch.Tensor | list[torch.Tensor]] | None:
        """``rows`` (each row's unpadded ``input_ids`` and, for processors that return them,
        ``mm_token_type_ids``) and ``vision`` (``pixel_values``, ``image_grid_thw``), or None where this path does not apply
        (then the caller runs the processor).

        Args:
            images: one 3×H×W uint8 tensor per row, all of one size.
            frame: the chat template's text before and after the user turn (``PromptBuilder``); None: no fast path.
            user_texts: each row's user turn (instruction, then the state line when the prompt has one).
        """
        if not self.enabled or frame is None or not images:
            return None
        shape = tuple(images[0].shape)
        if len(shape) != 3 or any(tuple(i.shape) != shape for i in images) or images[0].dtype != torch.uint8:
            return None
        head, tail = frame
        if head.count(self.image_token) != 1:
            return None
        target = self.target_size(shape[1], shape[2])
        if target is None:
            return None
        if target != shape[1:]:
            if self.pil_resample is None:
                return None
            images = [self._pil_resize(image, target) for image in images]
        pixels, grid = self._pixels(torch.stack(images))
        tokens = int(grid[0].prod()) // self.merge**2
        head_ids = self._head.get((head, tokens))
        if head_ids is None:
            text = head.replace(self.image_token, self.image_token * tokens)
            head_ids = self._head[(head, tokens)] = self.tokenizer(text, add_special_tokens=False)[
                "input_ids"
            ]
        tail_ids = self._tail.get(tail)
        if tail_ids is None:
            tail_ids = self._tail[tail] = self.tokenizer(tail, add_special_tokens=False)["input_ids"]
        middles = self.tokenizer(list(user_texts), add_special_tokens=False)["input_ids"]
        rows = []
        for middle in middles:
            ids = torch.from_numpy(np.array(head_ids + middle + tail_ids, dtype=np.int64))
            row = {"input_ids": ids}
            if self.mm_token_types:
                row["mm_token_type_ids"] = (ids == self.image_id).long()
            rows.append(row)
        return {"rows": rows, "vision": {"pixel_values": pixels, "image_grid_thw": grid}}

    def checked(self, key) -> bool:
        """Whether encodings of ``key`` (image size, prompt frame) were found equal to the processor's."""
        return self.enabled and key in self._checked

    def check(self, key, fast: dict, rows: list[dict], vision: dict) -> bool:
        """Compare a fast encoding with the processor's (``rows``, ``vision``) once per ``key``; on a difference
        warn and turn this path off. Returns whether the fast encoding may be used."""
        if key in self._checked:
            return self.enabled
        problem = _difference(fast, rows, vision)
        if problem is not None:
            self.enabled = False
            warnings.warn(
                f"the fast Qwen-VL input path differs from {type(self.processor).__name__} ({problem}): using the "
                "processor for every batch from now on",
                stacklevel=3,
            )
            return False
        self._checked.add(key)
        return True

    def _pil_resize(self, image: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        from PIL import Image

        frame = Image.fromarray(image.permute(1, 2, 0).numpy())
        resized = frame.resize((size[1], size[0]), resample=Image.Resampling(int(self.pil_resample)))
        return torch.from_numpy(np.array(resized)).permute(2, 0, 1)

    def _pixels(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """B×C×H×W uint8 → (B·gh·gw)×(C·t·p·p) float32 patches in the processor's order, and B×3 grids."""
        b, c, h, w = images.shape
        p, m, t = self.patch, self.merge, self.temporal
        x = images.float()
        if self.scale != 1.0:
            x = x * self.scale
        if self.normalize:
            x = (x - self.mean) / self.std
        gh, gw = h // p, w // p
        x = x.reshape(b, c, gh // m, m, p, gw // m, m, p)
        x = x.permute(0, 2, 5, 3, 6, 1, 4, 7)  # b, gh/m, gw/m, m, m, c, p, p
        x = x.unsqueeze(6).expand(*x.shape[:6], t, p, p)
        pixels = x.reshape(b * gh * gw, c * t * p * p)
        grid = torch.tensor([[1, gh, gw]] * b, dtype=torch.long)
        return pixels, grid


def _difference(fast: dict, rows: list[dict], vision: dict) -> str | None:
    """What differs between a fast encoding and the processor's, or None."""
    if set(vision) != {"pixel_values", "image_grid_thw"}:
        return f"the processor returns image inputs {sorted(vision)}"
    mine = fast["vision"]
    if not torch.equal(mine["image_grid_thw"], vision["image_grid_thw"].long()):
        return "image_grid_thw"
    reference = vision["pixel_values"]
    if reference.shape != mine["pixel_values"].shape or reference.dtype != mine["pixel_values"].dtype:
        return f"pixel_values {mine['pixel_values'].dtype} {tuple(mine['pixel_values'].shape)} against {reference.dtype} {tuple(reference.shape)}"
    error = (reference - mine["pixel_values"]).abs().max().item()
    if error > _PIXEL_TOLERANCE:
        return f"pixel_values differ by up to {error:.2e}"
    for r, (row, theirs) in enumerate(zip(fast["rows"], rows, strict=True)):
        if set(row) != set(theirs):
            return f"row {r} fields {sorted(row)} against {sorted(theirs)}"
        for key, value in theirs.items():
            if row[key].dtype != value.dtype or not torch.equal(row[key], value):
                return f"row {r} {key}"
    return None
