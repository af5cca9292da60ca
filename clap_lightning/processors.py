"""Load Qwen-VL processors on machines without torchvision: hub checkpoints and the tiny offline models alike.

The stock `Qwen3VLProcessor` / `Qwen2_5_VLProcessor` insist on a video processor, and the Qwen video processors
need torchvision. The subclasses here carry only an image processor and a tokenizer (videos are unsupported).
"""

from __future__ import annotations

import functools
from typing import Any


@functools.cache
def no_video_processor_classes() -> dict[str, type]:
    """Map each supported `model_type` to a processor class without a video processor (built on first call)."""
    from transformers.models.qwen2_5_vl.processing_qwen2_5_vl import Qwen2_5_VLProcessor
    from transformers.models.qwen3_vl.processing_qwen3_vl import Qwen3VLProcessor

    qwen3 = _without_video(Qwen3VLProcessor)
    qwen2_5 = _without_video(Qwen2_5_VLProcessor)
    return {
        "qwen3_5": qwen3,
        "qwen3_5_moe": qwen3,
        "qwen3_vl": qwen3,
        "qwen3_vl_moe": qwen3,
        "qwen2_5_vl": qwen2_5,
    }


def _without_video(base: type) -> type:
    def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
        # The signature decides the sub-processors (`ProcessorMixin.get_attributes`): no `video_processor` here.
        kwargs.pop("video_processor", None)
        base.__init__(
            self, image_processor, tokenizer, video_processor=None, chat_template=chat_template, **kwargs
        )

    name = f"{base.__name__}NoVideo"
    doc = f"`{base.__name__}` with only an image processor and a tokenizer: loads without torchvision."
    namespace = {"__init__": __init__, "__module__": __name__, "__qualname__": name, "__doc__": doc}
    return type(name, (base,), namespace)


def processor_class_for(model_type: str) -> type:
    """Return the no-video processor class for a `model_type` (e.g. `"qwen3_5"`).

    Args:
        model_type: The `model_type` of a transformers config.
    """
    classes = no_video_processor_classes()
    if model_type not in classes:
        raise ValueError(
            f"No torchvision-free processor for model_type {model_type!r}; supported: {', '.join(sorted(classes))}"
        )
    return classes[model_type]


def register_processors() -> None:
    """Register the no-video processors with `AutoProcessor` (idempotent), so saved folders load back."""
    from transformers import AutoConfig, AutoProcessor
    from transformers.models.auto.processing_auto import PROCESSOR_MAPPING

    for model_type, processor_class in no_video_processor_classes().items():
        config_class = type(AutoConfig.for_model(model_type))
        if PROCESSOR_MAPPING._extra_content.get(config_class) is not processor_class:
            AutoProcessor.register(config_class, processor_class, exist_ok=True)


def torchvision_available() -> bool:
    """Whether transformers considers torchvision usable (a broken install counts as available there too)."""
    from transformers.utils import is_torchvision_available

    return is_torchvision_available()


def load_processor(name_or_path: str, **kwargs: Any):
    """Load the processor of a checkpoint, falling back to a no-video processor where torchvision is missing.

    `AutoProcessor` is tried first. Where it fails and torchvision is not installed, the processor is rebuilt
    from the same files with the class of `processor_class_for(model_type)`: this loads real hub checkpoints
    (e.g. `Qwen/Qwen3.5-0.8B`) as well as the tiny offline models.

    Args:
        name_or_path: Hub id or local folder of the checkpoint.
        **kwargs: Passed to `from_pretrained` (e.g. `local_files_only=True`, image size options).
    """
    from transformers import AutoConfig, AutoProcessor

    register_processors()
    try:
        return AutoProcessor.from_pretrained(name_or_path, **kwargs)
    except (ImportError, ValueError) as error:  # the stock processor wants a torchvision video processor
        if torchvision_available():
            raise
        hub_kwargs = {
            k: kwargs[k] for k in ("revision", "token", "cache_dir", "local_files_only") if k in kwargs
        }
        model_type = AutoConfig.from_pretrained(name_or_path, **hub_kwargs).model_type
        try:
            processor_class = processor_class_for(model_type)
        except ValueError as unsupported:
            raise unsupported from error
        return processor_class.from_pretrained(name_or_path, **kwargs)
