"""What a policy sees, and the one image preprocessing shared by training, simulator rollouts and the server."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch


@dataclass
class Observation:
    """One step of robot input, as the camera drivers or the simulator deliver it.

    Images are H×W×3 uint8 and upright: orientation is the source's business (the LIBERO env wrapper and the
    HDF5 reader rotate LIBERO's upside-down frames; the LeRobot copies are stored upright), never the model's.
    """

    agentview: np.ndarray
    wrist: np.ndarray
    instruction: str
    state: np.ndarray | None = None


TILINGS = ("squashed_halves", "side_by_side")
"""How the two cameras share the model's image."""

BACKENDS = ("torch", "kornia")
"""What crops, resizes and jitters the frames (`ImagePreprocessing.backend`)."""


def upright(frame: np.ndarray) -> np.ndarray:
    """A frame (or B frames) rotated by 180°: LIBERO's raw OpenGL frames are upside down."""
    frame = np.asarray(frame)
    if frame.ndim < 3 or not frame.flags.writeable:  # torch reads writable arrays only
        return np.ascontiguousarray(frame[..., ::-1, ::-1, :])
    return torch.from_numpy(frame).flip(-3, -2).numpy()  # 10× faster than numpy's copy of a reversed view


@dataclass
class ImagePreprocessing:
    """How the two camera frames become the single square image the VLM sees.

    Frames arrive upright (see `Observation`); nothing here flips them.

    Args:
        image_size: height of the output image; ``squashed_halves`` tiling makes it square (each camera
            ``image_size/2`` wide), ``side_by_side`` makes it ``image_size`` × ``2 * image_size``.
        crop_scale: side fraction of each camera frame kept by the crop (random in training, centred otherwise).
        tiling: ``squashed_halves`` (both cameras squeezed into one square image) or ``side_by_side`` (VLA-0:
            two ``image_size``-square crops next to each other).
        brightness: colour-jitter brightness factor in training.
        contrast: colour-jitter contrast factor in training.
        saturation: colour-jitter saturation factor in training.
        hue: colour-jitter hue factor in training.
        noise: std, in pixel levels (0–255), of Gaussian noise added to every pixel in training (renderers and
            cameras differ by a level here and there between two frames of the same scene).
        backend: ``torch`` (plain tensor ops: slicing crops, ``interpolate`` with antialias, jitter as per-image
            affine colour maps, hue a rotation about the grey axis; the default of new checkpoints, ≈ 8× faster per
            frame than kornia's on a CPU, ``benchmarks/bench_data.py``) or ``kornia`` (kornia's crops,
            antialiased resize and colour jitter: every checkpoint trained before ``torch`` became the default,
            and those written before the option existed read as it). The two resize to slightly different pixels
            (a mean difference of 0.03 on a 0–1 scale), so a checkpoint keeps the backend it was trained with: it
            is stored with its preprocessing.
    """

    image_size: int = 224
    crop_scale: float = 0.875
    tiling: str = "squashed_halves"
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05
    noise: float = 0.0
    backend: str = "torch"
    _jitter: object = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.image_size % 2:
            raise ValueError(
                f"image_size must be even (two cameras are tiled side by side), got {self.image_size}"
            )
        if not 0.0 < self.crop_scale <= 1.0:
            raise ValueError(f"crop_scale must be in (0, 1], got {self.crop_scale}")
        if not 0.0 <= self.noise < 255.0:
            raise ValueError(f"noise must be a pixel-level std in [0, 255), got {self.noise}")
        if self.tiling not in TILINGS:
            raise ValueError(f"tiling={self.tiling!r} is not one of {', '.join(TILINGS)}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend={self.backend!r} is not one of {', '.join(BACKENDS)}")

    def __call__(self, agentview: np.ndarray, wrist: np.ndarray, train: bool = False) -> torch.Tensor:
        """Preprocess one observation's upright frames (H×W×3 uint8 each) to a 3×S×S (or 3×S×2S) uint8 tensor."""
        return self.batch(agentview[None], wrist[None], train=train)[0]

    def batch(self, agentview: np.ndarray, wrist: np.ndarray, train: bool = False) -> torch.Tensor:
        """Preprocess B upright frames per camera (B×H×W×3 uint8) to B×3×S×S uint8 (B×3×S×2S side by side)."""
        camera = self._camera if self.backend == "kornia" else self._camera_torch
        tiles = [camera(frames, train) for frames in (agentview, wrist)]
        image = torch.cat(tiles, dim=-1)
        if train and any((self.brightness, self.contrast, self.saturation, self.hue)):
            image = self._color_jitter()(image) if self.backend == "kornia" else self._jitter_torch(image)
        if train and self.noise > 0:
            image = image + torch.randn_like(image) * (self.noise / 255.0)
        return (image.clamp(0, 1) * 255).round().to(torch.uint8)

    def _camera(self, frames: np.ndarray, train: bool) -> torch.Tensor:
        from kornia.augmentation import CenterCrop, RandomCrop
        from kornia.geometry.transform import resize

        x = _as_float_frames(frames)
        h, w = x.shape[-2:]
        crop = (max(1, round(h * self.crop_scale)), max(1, round(w * self.crop_scale)))
        if crop != (h, w):
            x = (RandomCrop(crop, p=1.0) if train else CenterCrop(crop, p=1.0))(x)
        width = self.image_size // 2 if self.tiling == "squashed_halves" else self.image_size
        size = (self.image_size, width)
        return resize(x, size, interpolation="bilinear", antialias=True)

    def _camera_torch(self, frames: np.ndarray, train: bool) -> torch.Tensor:
        import torch.nn.functional as F

        x = _as_uint8_frames(frames)  # cropped before the float conversion: the same values, fewer pixels
        h, w = x.shape[-2:]
        ch, cw = max(1, round(h * self.crop_scale)), max(1, round(w * self.crop_scale))
        if (ch, cw) != (h, w):
            if train:  # one random window per frame
                tops = torch.randint(0, h - ch + 1, (len(x),)).tolist()
                lefts = torch.randint(0, w - cw + 1, (len(x),)).tolist()
                x = torch.stack(
                    [f[:, t : t + ch, s : s + cw] for f, t, s in zip(x, tops, lefts, strict=True)]
                )
            else:
                top, left = (h - ch) // 2, (w - cw) // 2
                x = x[..., top : top + ch, left : left + cw]
        width = self.image_size // 2 if self.tiling == "squashed_halves" else self.image_size
        # NCHW: the same pixels as from channels-last memory, through a kernel ≈ 1.4× faster here
        x = x.contiguous().float() / 255.0
        return F.interpolate(
            x, size=(self.image_size, width), mode="bilinear", antialias=True, align_corners=False
        )

    def _jitter_torch(self, image: torch.Tensor) -> torch.Tensor:
        """Per-image random brightness, contrast, saturation and hue (B×3×H×W in 0–1), in that order (in place:
        ``image`` is the batch's own tensor)."""
        b = len(image)

        def factors(amount: float) -> torch.Tensor:
            return (1 + (torch.rand(b) * 2 - 1) * amount).clamp_(min=0).view(b, 1, 1, 1)

        def grey(x: torch.Tensor) -> torch.Tensor:
            return torch.nn.functional.conv2d(x, _GREY_WEIGHTS)

        if self.brightness:
            image = image.mul_(factors(self.brightness)).clamp_(0, 1)
        if self.contrast:
            mean = grey(image).mean((2, 3), keepdim=True)
            image = image.sub_(mean).mul_(factors(self.contrast)).add_(mean).clamp_(0, 1)
        if self.saturation:
            level = grey(image)
            image = image.sub_(level).mul_(factors(self.saturation)).add_(level).clamp_(0, 1)
        if self.hue:
            # rotation by ±hue turns about the grey axis (Rodrigues' formula on the unit vector (1, 1, 1)/√3)
            angle = (torch.rand(b) * 2 - 1) * self.hue * 2 * torch.pi
            cos, sin = torch.cos(angle).view(b, 1, 1), torch.sin(angle).view(b, 1, 1)
            rotation = _EYE * cos + (1 - cos) / 3 + _CROSS * sin
            image = torch.bmm(rotation, image.flatten(2)).view_as(image).clamp_(0, 1)
        return image

    def _color_jitter(self):
        if self._jitter is None:
            from kornia.augmentation import ColorJitter

            self._jitter = ColorJitter(self.brightness, self.contrast, self.saturation, self.hue, p=1.0)
        return self._jitter


_GREY_WEIGHTS = torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)  # luma, as a 1×1 convolution
_EYE = torch.eye(3)
_CROSS = torch.tensor([[0.0, -1.0, 1.0], [1.0, 0.0, -1.0], [-1.0, 1.0, 0.0]]) / 3**0.5  # (1, 1, 1)/√3 ×


def _as_float_frames(frames: np.ndarray) -> torch.Tensor:
    """B×H×W×3 uint8 frames as a B×3×H×W float tensor in 0–1."""
    return _as_uint8_frames(frames).float() / 255.0


def _as_uint8_frames(frames: np.ndarray) -> torch.Tensor:
    """B×H×W×3 uint8 frames as a B×3×H×W uint8 view of them."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(
            f"camera frames must be B×H×W×3 uint8, got shape {frames.shape} dtype {frames.dtype}"
        )
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)
