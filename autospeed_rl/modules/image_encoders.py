"""Camera images to features: a small convnet for CPU budgets, ResNet-18 as ACT and BAKU use.

:class:`CameraEncoder` is what a policy holds: it reads ``("pixels", camera)`` uint8
``[*B, 3, h, w]`` for each of its cameras, normalises each image like the state (per-channel
statistics of the dataset, :func:`image_stats`), shifts it at random while training
(:func:`random_shift`, DrQ's augmentation, as BAKU uses) and encodes it with one backbone
shared by the cameras: :class:`ConvNet` or :class:`ResNet18`.

:class:`ResNet18` is torchvision's ``resnet18`` up to its average pool, written out here with
torchvision's parameter names: the torchvision wheels on the package registry are built for
CUDA and their operators do not load against the CPU build of torch this project pins. So
torchvision's pretrained weights load from a local file (``torch.save(resnet18(weights=...)
.state_dict(), path)`` where torchvision runs); nothing is fetched.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn

from autospeed_rl.keys import PIXELS_KEY

__all__ = [
    "BATCH_NORMS",
    "IMAGENET_STATS",
    "IMAGE_ENCODERS",
    "CameraEncoder",
    "ConvNet",
    "FrozenBatchNorm2d",
    "ResNet18",
    "check_backbone_options",
    "image_stats",
    "load_backbone_weights",
    "random_shift",
]

#: The backbones :class:`CameraEncoder` builds by name.
IMAGE_ENCODERS = ("conv", "resnet18")
#: How :class:`ResNet18`'s batch norms behave: ``train`` (torchvision's) or ``frozen``.
BATCH_NORMS = ("train", "frozen")
#: ``(loc, scale)`` per channel of the images torchvision's ImageNet weights were trained on.
IMAGENET_STATS = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))


def check_backbone_options(backbone: str, features: int | None, batch_norm: str) -> None:
    """Refuses a backbone, feature size and batch norm of :class:`CameraEncoder` that do not
    go together, naming them (the recipes' config check reuses it before anything runs)."""
    if backbone not in IMAGE_ENCODERS:
        raise ValueError(f"backbone must be one of {IMAGE_ENCODERS}, got {backbone!r}.")
    if batch_norm not in BATCH_NORMS:
        raise ValueError(f"batch_norm must be one of {BATCH_NORMS}, got {batch_norm!r}.")
    if features is not None and not (int(features) == features and features >= 1):
        raise ValueError(f"features must be an integer >= 1 or None, got {features}.")
    if backbone == "conv" and batch_norm != "train":
        raise ValueError(
            f"batch_norm={batch_norm!r} is ResNet-18's; the conv backbone has no batch norm."
        )
    if backbone == "resnet18" and features not in (None, ResNet18.out_features):
        raise ValueError(
            f"features={features}: ResNet-18 gives {ResNet18.out_features} per camera (None "
            f"or {ResNet18.out_features})."
        )


def random_shift(
    images: torch.Tensor, pad: int, *, generator: torch.Generator | None = None
) -> torch.Tensor:
    r"""DrQ's random shift: each image moved by up to ``pad`` pixels in each direction.

    Image ``n`` is padded by ``pad`` pixels on every side (edges replicated) and cropped
    back to ``h x w`` at an offset :math:`(o_y, o_x)` drawn uniformly in
    :math:`\{0, \dots, 2\,pad\}^2`: ``out[n, c, i, j] = padded[n, c, o_y + i, o_x + j]``.

    Args:
        images: ``[*B, C, h, w]`` floating point.
        pad: the largest shift in pixels, ``>= 0`` (0: the images as they are).

    Keyword Args:
        generator: the draws' generator (None: torch's global one).

    Returns:
        ``[*B, C, h, w]``.

    Examples:
        >>> images = torch.arange(16.0).reshape(1, 1, 4, 4)
        >>> random_shift(images, 0).equal(images)
        True
        >>> random_shift(images, 1).shape
        torch.Size([1, 1, 4, 4])
    """
    if int(pad) != pad or pad < 0:
        raise ValueError(f"pad must be an integer >= 0, got {pad}.")
    if images.dim() < 3 or not images.is_floating_point():
        raise ValueError(
            f"images must be floating point [*B, C, h, w], got {images.dtype} "
            f"{tuple(images.shape)}."
        )
    if pad == 0:
        return images
    *batch, channels, height, width = images.shape
    flat = images.reshape(-1, channels, height, width)
    padded = F.pad(flat, (pad, pad, pad, pad), mode="replicate")
    count = flat.shape[0]
    offsets = torch.randint(0, 2 * pad + 1, (count, 2), generator=generator)
    offsets = offsets.to(images.device)
    rows = offsets[:, :1] + torch.arange(height, device=images.device)  # [N, h]
    cols = offsets[:, 1:] + torch.arange(width, device=images.device)  # [N, w]
    n = torch.arange(count, device=images.device)[:, None, None]
    shifted = padded.permute(0, 2, 3, 1)[n, rows[:, :, None], cols[:, None, :]]  # [N, h, w, C]
    return shifted.permute(0, 3, 1, 2).reshape(images.shape)


def image_stats(
    frames: torch.Tensor, *, max_frames: int = 4096, min_scale: float = 1e-3
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel ``(loc, scale)`` ``[3]`` of a camera's frames, in units of ``frame / 255``.

    The mean and standard deviation over every pixel of at most ``max_frames`` frames,
    evenly spaced over the ``N`` (so that memory-mapped frames are read once, in part),
    accumulated as float64 sums a few frames at a time (the memory of one batch, whatever
    the image size); a channel of constant value gets scale 1 rather than a division by
    zero.

    Args:
        frames: uint8 ``[N, 3, h, w]``.
    """
    if frames.dtype != torch.uint8 or frames.dim() != 4 or frames.shape[1] != 3:
        raise ValueError(
            f"frames must be uint8 [N, 3, h, w], got {frames.dtype} {tuple(frames.shape)}."
        )
    if frames.shape[0] == 0:
        raise ValueError("frames is empty: no statistics to take.")
    index = torch.linspace(0, frames.shape[0] - 1, min(max_frames, frames.shape[0])).round()
    total, squares = torch.zeros(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    for part in index.long().split(64):
        sample = frames[part].to(torch.float64) / 255
        total += sample.sum((0, 2, 3))
        squares += sample.square().sum((0, 2, 3))
    count = len(index) * frames.shape[2] * frames.shape[3]
    loc = total / count
    scale = (squares / count - loc.square()).clamp_min(0).sqrt()
    scale = torch.where(scale < min_scale, torch.ones_like(scale), scale)
    return loc.float(), scale.float()


class ConvNet(nn.Module):
    """A small convnet for CPU budgets: ``[N, 3, h, w]`` to ``[N, out_features]``.

    Four 3x3 convolutions (32, 64, 128, 128 channels; strides 2, 2, 2, 1; ReLU), an
    adaptive average pool to 4 x 4 (any image size), a linear layer and a LayerNorm.

    Args:
        out_features: the feature size. Defaults to 64.
    """

    def __init__(self, out_features: int = 64) -> None:
        super().__init__()
        self.out_features = int(out_features)
        layers, channels = [], 3
        for width, stride in ((32, 2), (64, 2), (128, 2), (128, 1)):
            layers += [nn.Conv2d(channels, width, 3, stride=stride, padding=1), nn.ReLU()]
            channels = width
        self.convs = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(4), nn.Flatten())
        self.project = nn.Sequential(
            nn.Linear(channels * 16, out_features), nn.LayerNorm(out_features)
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.project(self.convs(images))


class FrozenBatchNorm2d(nn.Module):
    r"""A batch norm that always normalises by its stored statistics, trained by nothing.

    :math:`y = (x - \mu) / \sqrt{\sigma^2 + \epsilon}\, \gamma + \beta` per channel, with
    ``weight`` :math:`\gamma`, ``bias`` :math:`\beta`, ``running_mean`` :math:`\mu` and
    ``running_var`` :math:`\sigma^2` buffers named as :class:`~torch.nn.BatchNorm2d`'s (so its
    state_dict entries load here), as DETR and ACT freeze a pretrained ResNet's: the
    statistics a pretrained backbone was trained with stay those it sees, whatever the batch
    (one image at evaluation, a shard of a batch per process under DDP).

    Args:
        channels: the number of channels ``C`` of the ``[N, C, h, w]`` input.
    """

    def __init__(self, channels: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = float(eps)
        self.register_buffer("weight", torch.ones(channels))
        self.register_buffer("bias", torch.zeros(channels))
        self.register_buffer("running_mean", torch.zeros(channels))
        self.register_buffer("running_var", torch.ones(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale.view(1, -1, 1, 1) + shift.view(1, -1, 1, 1)


class _BasicBlock(nn.Module):
    """torchvision's ``BasicBlock``: two 3x3 convolutions and a residual connection."""

    def __init__(self, channels_in: int, channels: int, stride: int, norm: type) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(channels_in, channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = norm(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)
        self.bn2 = norm(channels)
        self.downsample = None
        if stride != 1 or channels_in != channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(channels_in, channels, 1, stride=stride, bias=False), norm(channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        identity = x if self.downsample is None else self.downsample(x)
        return F.relu(out + identity)


class ResNet18(nn.Module):
    """ResNet-18 (He et al. 2016) without its classifier: ``[N, 3, h, w]`` to ``[N, 512]``.

    torchvision's ``resnet18`` layer for layer, with its parameter names (``conv1``,
    ``bn1``, ``layer1.0.conv1``, ...) and initialisation (Kaiming normal, fan out), so
    that its ``state_dict`` loads here (:func:`load_backbone_weights`), ``fc`` left out.
    ImageNet weights were trained on images normalised by :data:`IMAGENET_STATS`, which
    :class:`CameraEncoder` can use in place of the dataset's.

    Keyword Args:
        batch_norm: ``"train"`` (torchvision's :class:`~torch.nn.BatchNorm2d`: batch
            statistics while training, running ones at evaluation; under DDP each process
            keeps its own running statistics unless the model is converted with
            :meth:`~torch.nn.SyncBatchNorm.convert_sync_batchnorm`, which needs GPUs) or
            ``"frozen"`` (:class:`FrozenBatchNorm2d`, ACT's choice for pretrained weights:
            their statistics and affine maps are kept as loaded). Defaults to ``"train"``.
    """

    out_features = 512

    def __init__(self, *, batch_norm: str = "train") -> None:
        super().__init__()
        if batch_norm not in BATCH_NORMS:
            raise ValueError(f"batch_norm must be one of {BATCH_NORMS}, got {batch_norm!r}.")
        norm = nn.BatchNorm2d if batch_norm == "train" else FrozenBatchNorm2d
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = norm(64)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        channels = 64
        for index, (width, stride) in enumerate(((64, 1), (128, 2), (256, 2), (512, 2))):
            blocks = nn.Sequential(
                _BasicBlock(channels, width, stride, norm), _BasicBlock(width, width, 1, norm)
            )
            self.add_module(f"layer{index + 1}", blocks)
            channels = width
        for module in self.modules():  # torchvision's initialisation
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(F.relu(self.bn1(self.conv1(images))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return x.mean((-2, -1))


def load_backbone_weights(backbone: nn.Module, path: str | Path) -> None:
    """Loads a saved ``state_dict`` into ``backbone`` (``torch.load(weights_only=True)``).

    A classifier's ``fc.*`` entries (torchvision's ResNet) are left out; any other
    parameter or running statistic missing from the file, or an entry the backbone does not
    have, is an error naming them.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model.image.weights: no file {path}.")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, Mapping) or not all(
        isinstance(v, torch.Tensor) for v in state.values()
    ):
        raise ValueError(f"{path} does not hold a state_dict (a mapping of names to tensors).")
    # BatchNorm's step counter is absent from files saved before PyTorch 0.4.1 (torchvision's
    # own ResNet-18 file among them), and a frozen batch norm has none: it only matters to a
    # momentum of None
    state = {
        k: v
        for k, v in state.items()
        if not k.startswith("fc.") and not k.endswith("num_batches_tracked")
    }
    own = {k: v for k, v in backbone.state_dict().items() if not k.endswith("num_batches_tracked")}
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(
            f"{path} is not a {type(backbone).__name__} state_dict: missing {missing[:5]}"
            f"{' ...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}"
            f"{' ...' if len(unexpected) > 5 else ''}."
        )
    wrong = [
        (k, tuple(own[k].shape), tuple(v.shape))
        for k, v in state.items()
        if v.shape != own[k].shape
    ]
    if wrong:
        key, expected, actual = wrong[0]
        raise ValueError(
            f"{path}: {key} must be shaped {expected} for a {type(backbone).__name__}, got "
            f"{actual} ({len(wrong)} entries of the wrong shape)."
        )
    backbone.load_state_dict(state, strict=False)


class CameraEncoder(nn.Module):
    r"""The cameras of a tensordict to one feature vector ``[*B, out_features]``.

    For each camera ``c``, in order, the uint8 image ``I_c`` ``[*B, 3, h_c, w_c]`` is
    normalised per channel, :math:`x_c = (I_c / 255 - \mu_c) / \sigma_c`, shifted at
    random by up to ``shift`` pixels while training (:func:`random_shift`), and encoded by
    the backbone the cameras share; the features are concatenated:
    ``out_features = len(cameras) * backbone.out_features``.

    Args:
        cameras: ``{camera: (h, w)}``, the cameras read and their image sizes.

    Keyword Args:
        backbone: ``"conv"`` (:class:`ConvNet`) or ``"resnet18"`` (:class:`ResNet18`).
            Defaults to ``"conv"``.
        features: the backbone's output size per camera; None: its own (:class:`ConvNet`'s
            default, :class:`ResNet18`'s 512, the only size it gives). Defaults to None.
        batch_norm: :class:`ResNet18`'s ``batch_norm`` (``"train"`` or ``"frozen"``; the
            convnet has none, so only ``"train"`` goes with it). Defaults to ``"train"``.
        shift: the random shift while training, in pixels (0: none). Defaults to 0.
        stats: ``{camera: (loc, scale)}``, each ``[3]`` (:func:`image_stats`); a camera
            left out gets 0 and 1. Buffers, saved with the policy.
        pixels_key: the entry that holds the cameras. Defaults to ``"pixels"``.

    Examples:
        >>> from tensordict import TensorDict
        >>> encoder = CameraEncoder({"top": (24, 32)}, features=16, shift=2)
        >>> td = TensorDict({("pixels", "top"): torch.zeros(5, 3, 24, 32, dtype=torch.uint8)}, [5])
        >>> encoder(td).shape
        torch.Size([5, 16])
    """

    def __init__(
        self,
        cameras: Mapping[str, Sequence[int]],
        *,
        backbone: str = "conv",
        features: int | None = None,
        batch_norm: str = "train",
        shift: int = 0,
        stats: Mapping[str, tuple[torch.Tensor, torch.Tensor]] | None = None,
        pixels_key: str = PIXELS_KEY,
    ) -> None:
        super().__init__()
        if not cameras:
            raise ValueError("cameras must name at least one camera.")
        check_backbone_options(backbone, features, batch_norm)
        if int(shift) != shift or shift < 0:
            raise ValueError(f"shift must be an integer >= 0, got {shift}.")
        self.sizes = {name: tuple(int(s) for s in size) for name, size in cameras.items()}
        self.cameras, self.shift = list(self.sizes), int(shift)
        if backbone == "conv":
            self.backbone = ConvNet() if features is None else ConvNet(features)
        else:
            self.backbone = ResNet18(batch_norm=batch_norm)
        self.out_features = len(self.cameras) * self.backbone.out_features
        stats = dict(stats or {})
        unknown = sorted(set(stats) - set(self.cameras))
        if unknown:
            raise ValueError(f"stats name cameras {unknown} that are not among {self.cameras}.")
        loc, scale = torch.zeros(len(self.cameras), 3), torch.ones(len(self.cameras), 3)
        for index, name in enumerate(self.cameras):
            if name not in stats:
                continue
            values = [torch.as_tensor(v).float() for v in stats[name]]
            if len(values) != 2 or any(v.shape != (3,) for v in values):
                raise ValueError(
                    f"stats[{name!r}] must be (loc, scale), each [3] (one per channel), got "
                    f"{[tuple(v.shape) for v in values]}."
                )
            if (
                not (torch.isfinite(values[0]).all() and torch.isfinite(values[1]).all())
                or not (values[1] > 0).all()
            ):
                raise ValueError(
                    f"stats[{name!r}] must be finite with scale > 0, got loc "
                    f"{values[0].tolist()}, scale {values[1].tolist()}."
                )
            loc[index], scale[index] = values
        self.register_buffer("image_loc", loc)
        self.register_buffer("image_scale", scale)
        self.in_keys = [(pixels_key, name) for name in self.cameras]

    def forward(self, tensordict: TensorDictBase) -> torch.Tensor:
        features = []
        for index, key in enumerate(self.in_keys):
            images = tensordict.get(key, default=None)
            if images is None:
                present = tensordict.get(key[0], default=None)
                found = sorted(present.keys()) if isinstance(present, TensorDictBase) else []
                raise KeyError(
                    f"{type(self).__name__}: the camera images {key!r} are missing (cameras "
                    f"under {key[0]!r}: {found or 'none'})."
                )
            expected = (3, *self.sizes[key[-1]])
            if images.dtype != torch.uint8 or tuple(images.shape[-3:]) != expected:
                shape = ", ".join(map(str, expected))
                raise ValueError(
                    f"{type(self).__name__}: {key!r} must be uint8 [*B, {shape}], got "
                    f"{images.dtype} {tuple(images.shape)}."
                )
            batch = images.shape[:-3]
            x = images.reshape(-1, *expected).float().div_(255)
            loc = self.image_loc[index].view(3, 1, 1)
            x = (x - loc) / self.image_scale[index].view(3, 1, 1)
            if self.training and self.shift:
                x = random_shift(x, self.shift)
            features.append(self.backbone(x).reshape(*batch, self.backbone.out_features))
        return torch.cat(features, -1)
