"""The inpainting stage: fill the disocclusion holes of rendered novel views.

Input: rendered views (B, H, W, 3) uint8 RGB and their hole masks (B, H, W) bool (True = no
rendered surface). The holes are first dilated by ``InpaintConfig.dilate`` pixels (an elliptic
structuring element of diameter 2·dilate + 1), because pixels next to a hole are often stretched
or half-covered; the dilated mask is what the backend fills and what the result reports as
inpainted (those pixels must be left out of the ground-truth correspondence mask).

Outside the dilated mask the output is the rendered view, bit for bit: every backend's output
is pasted back only inside the mask (learned models, diffusion especially, change unmasked
pixels too). Images without holes are not passed to the backend at all.

Backends (``InpaintConfig.backend``):

- ``"harmonic"`` (default, no weights, batched on the device): the push-pull harmonic fill of
  :mod:`anymatch_warp.kernels.inpaint`, ``sweeps`` over-relaxation sweeps (factor ``omega``) on
  the finest pyramid level and more on coarser ones; the hole dilation runs on the device too.
  The same bits on CPU and CUDA, for any batch. On real photos with real render holes its PSNR
  inside the holes is above Telea's (``benchmarks/bench_inpaint.py``).
- ``"opencv"`` (no weights, CPU): ``cv2.inpaint`` with Telea (or Navier-Stokes), radius
  ``radius`` px.
- ``"lama"``: a LaMa ONNX export from a local file or a hub reference
  ``hf:ORG/NAME[@REV][:FILE]``. The layout is read from the session's inputs: two inputs (image
  [N, 3, H, W] in [0, 1], mask [N, 1, H, W] with 1 = hole; the mask input is the one whose name
  contains "mask", else the one with 1 channel) or one input [N, 4, H, W]
  (RGB in [0, 1] with the hole zeroed, then the mask). A graph with a fixed H×W (e.g. 512×512) gets
  the view resized to it (image area/linear, mask nearest) and its output resized back
  (linear); a dynamic graph gets the view reflect-padded to a multiple of 32 and the output
  cropped. The output [N, 3, H, W] is divided by ``lama_output_max`` (None: 255 for the
  two-input layout, whose common exports scale by 255 inside the graph; 1 for the 4-channel one).
  The batch dimension N: dynamic (the views of one ``fill_many`` call in one run) or 1 (one run
  per view, as many exports have it).
- ``"sd2"``: Stable Diffusion 2 inpainting through diffusers (optional extra) from a local model
  directory or a hub reference ``hf:ORG/NAME[@REV]`` in the Hugging Face cache,
  ``local_files_only=True`` and safetensors weights only; a pipeline naming components outside
  diffusers/transformers is refused; mask white = repaint; sizes rounded to multiples of 8. The
  views of one ``fill_many`` call are one pipeline call, each view's noise from its own generator
  seeded by its seed.

The network backends (LaMa, SD2) fill many views in one call (``fill_many``), and a network's
output may change in its last bits with the batch it is computed in (other kernels for another
batch, on a GPU above all). So the batch is the caller's choice and part of the result's
definition: :func:`inpaint` hands the backend all its views that have holes in one call, and the
render job calls it once per source image (that image's views), a group that does not depend on
the job's batch size or workers.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping, Protocol

import cv2
import numpy as np
import warp as wp

from anymatch_warp.config import config_from_dict
from anymatch_warp.errors import ConfigError, ModelError, ShapeError, one_line_reason
from anymatch_warp.hashing import file_sha256
from anymatch_warp.kernels import inpaint as inpaint_kernels
from anymatch_warp.kernels.arrays import device_name, is_torch, resolve_device
from anymatch_warp.models.hub import DIFFUSERS, file_kind, local_weights, refuse_remote_code
from anymatch_warp.models.networks import open_onnx_session

LAMA_WEIGHTS = file_kind(".onnx")


@dataclass(frozen=True)
class InpaintConfig:
    """Inpainting stage settings.

    Attributes:
        backend: ``"opencv"``, ``"harmonic"``, ``"lama"`` or ``"sd2"``.
        dilate: hole dilation margin in pixels (0 = fill the holes exactly).
        method: OpenCV algorithm, ``"telea"`` or ``"ns"``.
        radius: OpenCV inpainting radius in pixels.
        sweeps: harmonic fill's relaxation sweeps on the finest level (doubling per coarser one).
        omega: harmonic fill's over-relaxation factor, in (0, 2).
        weights: LaMa ``.onnx`` file or SD2 model directory, local or a hub reference in the cache
            (never downloaded here).
        lama_output_max: value of a white pixel in the LaMa output; None chooses by layout.
        prompt: SD2 text prompt.
        sd_steps: SD2 denoising steps.
        sd_guidance: SD2 classifier-free guidance scale.
        device: ``"auto"``, ``"cpu"`` or ``"cuda:N"`` (harmonic, LaMa, SD2).
    """

    backend: Literal["opencv", "harmonic", "lama", "sd2"] = "harmonic"
    dilate: int = 2
    method: Literal["telea", "ns"] = "telea"
    radius: int = 3
    sweeps: int = 4
    omega: float = 1.7
    weights: str | None = None
    lama_output_max: float | None = None
    prompt: str = ""
    sd_steps: int = 30
    sd_guidance: float = 7.5
    device: str = "auto"

    def __post_init__(self) -> None:
        if self.backend not in ("opencv", "harmonic", "lama", "sd2"):
            raise ConfigError(f"inpaint.backend: expected 'opencv', 'harmonic', 'lama' or 'sd2', got {self.backend!r}")
        if self.backend in ("lama", "sd2") and not self.weights:
            raise ConfigError(f"inpaint.weights: backend {self.backend!r} needs a local model path")
        if int(self.dilate) < 0 or int(self.radius) < 1:
            raise ConfigError(f"inpaint.dilate/radius: expected dilate >= 0 and radius >= 1, got {self.dilate!r}, "
                              f"{self.radius!r}")
        if not isinstance(self.sweeps, (int, np.integer)) or isinstance(self.sweeps, bool) or self.sweeps < 0:
            raise ConfigError(f"inpaint.sweeps: expected an integer >= 0, got {self.sweeps!r}")
        if not isinstance(self.omega, (int, float, np.number)) or not 0 < self.omega < 2:
            raise ConfigError(f"inpaint.omega: expected a number in (0, 2), got {self.omega!r}")
        if self.method not in ("telea", "ns"):
            raise ConfigError(f"inpaint.method: expected 'telea' or 'ns', got {self.method!r}")
        if self.lama_output_max is not None and not self.lama_output_max > 0:
            raise ConfigError(f"inpaint.lama_output_max: expected None or > 0, got {self.lama_output_max!r}")
        if int(self.sd_steps) < 1:
            raise ConfigError(f"inpaint.sd_steps: expected >= 1, got {self.sd_steps!r}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "InpaintConfig":
        """Build from a mapping (e.g. parsed YAML); unknown keys are a ConfigError."""
        return config_from_dict(cls, values, "inpaint")


@dataclass
class InpaintResult:
    """Output of the inpainting stage.

    Attributes:
        images: (B, H, W, 3) uint8 RGB; equal to the input outside ``masks``.
        masks: (B, H, W) bool, True = pixel made by the inpainter (the dilated holes).
        backend: name of the backend, e.g. ``"opencv-telea-r3"``, ``"warp-harmonic-s4-sor1.7"``,
            ``"lama:big-lama.onnx"``.
        weights_sha256: hex digest of the weights file (None for OpenCV and SD2 directories).
    """

    images: np.ndarray
    masks: np.ndarray
    backend: str
    weights_sha256: str | None = None


class Inpainter(Protocol):
    """Fills one view: ``name`` is recorded with the result. A network backend also has
    ``fill_many(images, masks, seeds)``, the same for (N, H, W, 3) / (N, H, W) / (N,) in one call
    (see the module docstring for the batch it sees)."""

    name: str

    def __call__(self, image: np.ndarray, mask: np.ndarray, seed: int) -> np.ndarray:
        """image (H, W, 3) uint8 RGB, mask (H, W) bool (True = fill) → (H, W, 3) uint8 RGB."""
        ...


def hole_element(margin: int) -> np.ndarray:
    """The structuring element of the hole dilation: (2·margin + 1)² uint8, OpenCV's ellipse."""
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1))


def dilate_holes(holes: np.ndarray, margin: int) -> np.ndarray:
    """(B, H, W) bool holes grown by ``margin`` px (elliptic element, diameter 2·margin + 1)."""
    if margin == 0:
        return holes.copy()
    element = hole_element(margin)
    return np.stack([cv2.dilate(h.astype(np.uint8), element) > 0 for h in holes])


class OpencvInpainter:
    """``cv2.inpaint`` (Telea or Navier-Stokes): no weights, CPU, blurry on large holes."""

    weights_sha256 = None

    def __init__(self, method: str = "telea", radius: int = 3):
        self.flag = cv2.INPAINT_TELEA if method == "telea" else cv2.INPAINT_NS
        self.radius = int(radius)
        self.name = f"opencv-{method}-r{self.radius}"

    def __call__(self, image, mask, seed):
        # cv2 treats 3-channel input as BGR only by name: the fill is per channel, so RGB is fine.
        return cv2.inpaint(image, mask.astype(np.uint8), self.radius, self.flag)


class HarmonicInpainter:
    """The push-pull harmonic fill (``kernels/inpaint.py``): no weights, batched on a Warp device.

    ``fill_batch`` takes and returns device data for many views at once (what :func:`inpaint_batch`
    calls); calling the object fills one view on the host, as every backend does.
    """

    weights_sha256 = None

    def __init__(self, sweeps: int = 4, omega: float = 1.7, *, device: Any = "auto"):
        self.sweeps, self.omega = int(sweeps), float(omega)
        self.device = resolve_device(device)
        self.name = f"warp-harmonic-s{self.sweeps}-sor{self.omega:g}"

    def fill_batch(self, images: Any, masks: Any):
        """images (B, H, W, 3) uint8, masks (B, H, W) bool/uint8 (nonzero = fill; numpy, torch or
        ``wp.array``) → (B, H, W) ``wp.vec3ub`` on ``device``, equal to ``images`` outside the masks."""
        return inpaint_kernels.harmonic_fill(images, masks, sweeps=self.sweeps, omega=self.omega, device=self.device)

    def __call__(self, image, mask, seed):
        return self.fill_batch(np.asarray(image)[None], np.asarray(mask)[None]).numpy()[0]


def _many_inputs(name: str, images: Any, masks: Any, seeds: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``fill_many``'s arguments checked: (N, H, W, 3) uint8, (N, H, W) bool, (N,) int."""
    images, masks, seeds = np.asarray(images), np.asarray(masks), np.asarray(seeds)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ShapeError(f"{name} images", "(N, H, W, 3) uint8", f"{images.shape} {images.dtype}")
    if masks.shape != images.shape[:3] or masks.dtype != np.bool_:
        raise ShapeError(f"{name} masks", f"{images.shape[:3]} bool", f"{masks.shape} {masks.dtype}")
    if seeds.shape != images.shape[:1]:
        raise ShapeError(f"{name} seeds", f"({images.shape[0]},)", seeds.shape)
    return images, masks, seeds


class LamaInpainter:
    """A LaMa ONNX export in either input layout (see the module docstring).

    ``batched``: the graph's batch dimension is dynamic, so ``fill_many`` runs its N views in one
    ``session.run``; else (a batch of 1) it runs them one by one.
    """

    def __init__(self, path: str | Path, *, device: Any = "auto", output_max: float | None = None):
        self.path, label, _ = local_weights(path, LAMA_WEIGHTS)
        self.session = open_onnx_session(self.path, device=device, n_inputs=(1, 2))
        inputs = self.session.get_inputs()
        shapes = [list(i.shape) for i in inputs]
        if any(len(s) != 4 for s in shapes):
            raise ModelError(self.path, f"inputs must be NCHW, got shapes {shapes}")
        if len(inputs) == 2:
            by_name = [i for i, x in enumerate(inputs) if "mask" in x.name.lower()]
            by_channels = [i for i, s in enumerate(shapes) if s[1] == 1]
            pick = by_name if len(by_name) == 1 else by_channels
            if len(pick) != 1:
                raise ModelError(self.path, f"cannot tell the mask input among {[i.name for i in inputs]}")
            self.mask_name = inputs[pick[0]].name
            self.image_name = inputs[1 - pick[0]].name
            self.layout = "image+mask"
        else:
            if isinstance(shapes[0][1], int) and shapes[0][1] != 4:
                raise ModelError(self.path, f"a single-input LaMa takes 4 channels (RGB + mask), got {shapes[0][1]}")
            self.image_name, self.mask_name, self.layout = inputs[0].name, None, "rgbm"
        h, w = shapes[0][2], shapes[0][3]
        self.fixed = (h, w) if isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0 else None
        fixed_batch = [s[0] for s in shapes if isinstance(s[0], int) and s[0] > 0]
        if any(b != 1 for b in fixed_batch):
            raise ModelError(self.path, f"batch dimension fixed at {max(fixed_batch)}: a LaMa export takes a batch "
                                        "of 1 or a dynamic one")
        self.batched = not fixed_batch
        self.output_max = float(output_max if output_max is not None
                                else (255.0 if self.layout == "image+mask" else 1.0))
        self.name = f"lama:{label}"
        self.weights_sha256 = file_sha256(self.path)

    def _fit(self, image: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h, w = mask.shape
        if self.fixed is not None:
            fh, fw = self.fixed
            interp = cv2.INTER_AREA if fh * fw < h * w else cv2.INTER_LINEAR
            im = cv2.resize(image, (fw, fh), interpolation=interp)
            m = cv2.resize(mask.astype(np.uint8), (fw, fh), interpolation=cv2.INTER_NEAREST_EXACT) > 0
            return im, m
        ph, pw = -h % 32, -w % 32
        im = cv2.copyMakeBorder(image, 0, ph, 0, pw, cv2.BORDER_REFLECT_101) if ph or pw else image
        m = np.pad(mask, ((0, ph), (0, pw))) if ph or pw else mask
        return im, m

    def _run(self, feeds: dict[str, np.ndarray], n: int, fitted: tuple[int, int]) -> np.ndarray:
        try:
            y = np.asarray(self.session.run(None, feeds)[0], np.float32)
        except Exception as exc:
            raise ModelError(self.path, f"inference failed ({one_line_reason(exc)})") from None
        if y.shape != (n, 3) + fitted:
            raise ModelError(self.path, f"output shape {y.shape}, expected {(n, 3) + fitted}")
        return y

    def fill_many(self, images: np.ndarray, masks: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        """Fill N views of one size: one ``session.run`` when ``batched``, else one per view.

        Args:
            images: (N, H, W, 3) uint8 RGB.
            masks: (N, H, W) bool, True = fill.
            seeds: (N,) int (unused: LaMa is deterministic).

        Returns:
            (N, H, W, 3) uint8 RGB, the network's output everywhere (pasted back by :func:`inpaint`).
        """
        images, masks, _ = _many_inputs(self.name, images, masks, seeds)
        n, h, w = masks.shape
        fitted = [self._fit(im, m) for im, m in zip(images, masks)]
        x = np.stack([im for im, _ in fitted]).astype(np.float32).transpose(0, 3, 1, 2) / 255.0
        mk = np.stack([m for _, m in fitted]).astype(np.float32)[:, None]
        if self.layout == "image+mask":
            feeds = {self.image_name: x, self.mask_name: mk}
        else:
            feeds = {self.image_name: np.concatenate([x * (1.0 - mk), mk], axis=1)}
        size = mk.shape[2:]
        if self.batched:
            y = self._run(feeds, n, size)
        else:
            y = np.concatenate([self._run({k: a[j : j + 1] for k, a in feeds.items()}, 1, size) for j in range(n)])
        out = np.clip(y.transpose(0, 2, 3, 1) * (255.0 / self.output_max), 0, 255)
        out = np.rint(out).astype(np.uint8)
        if self.fixed is not None:
            if out.shape[1:3] == (h, w):
                return out
            return np.stack([cv2.resize(o, (w, h), interpolation=cv2.INTER_LINEAR) for o in out])
        return np.ascontiguousarray(out[:, :h, :w])

    def __call__(self, image, mask, seed):
        return self.fill_many(np.asarray(image)[None], np.asarray(mask)[None], np.array([seed]))[0]


class Sd2Inpainter:
    """Stable Diffusion 2 inpainting (diffusers) from a local directory or a cached hub model;
    never downloads; safetensors weights only."""

    weights_sha256 = None

    def __init__(self, path: str | Path, *, device: Any = "auto", prompt: str = "", steps: int = 30,
                 guidance: float = 7.5):
        self.path, label, _ = local_weights(path, DIFFUSERS)
        try:
            from diffusers import StableDiffusionInpaintPipeline
        except ImportError:
            raise ModelError(
                self.path, "the sd2 backend needs diffusers (pip install 'anymatch-warp[diffusers]')"
            ) from None
        if not self.path.is_dir():
            raise ModelError(self.path, "no such model directory (a local diffusers folder with model_index.json)")
        refuse_remote_code(self.path, str(path))
        import torch

        self._torch = torch
        self.device = device_name(device)
        dtype = torch.float16 if self.device.startswith("cuda") else torch.float32
        import warnings

        from diffusers.utils import logging as diffusers_logging
        from transformers.utils import logging as transformers_logging

        bars = [(m, m.is_progress_bar_enabled()) for m in (diffusers_logging, transformers_logging)]
        for m, _ in bars:
            m.disable_progress_bar()  # loading bars would break into the run's log
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FutureWarning)  # torch_dtype is dtype in newer diffusers
                # safetensors only: a pickled .bin could run code when unpickled
                pipe = StableDiffusionInpaintPipeline.from_pretrained(str(self.path), torch_dtype=dtype,
                                                                      local_files_only=True, use_safetensors=True)
        except Exception as exc:
            raise ModelError(self.path, f"not a loadable diffusers inpainting model ({one_line_reason(exc)})") from None
        finally:
            for m, on in bars:
                if on:
                    m.enable_progress_bar()
        pipe.set_progress_bar_config(disable=True)
        self.pipe = pipe.to(self.device)
        self.prompt, self.steps, self.guidance = prompt, int(steps), float(guidance)
        self.name = f"sd2:{label}"
        # the pipeline's scheduler holds the state of the call in progress: one call at a time
        self._lock = threading.Lock()

    def fill_many(self, images: np.ndarray, masks: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        """Fill N views of one size in one pipeline call, view j's noise from its own
        ``torch.Generator`` seeded by ``seeds[j]`` (float16 on CUDA).

        Args:
            images: (N, H, W, 3) uint8 RGB.
            masks: (N, H, W) bool, True = repaint.
            seeds: (N,) int noise seeds.

        Returns:
            (N, H, W, 3) uint8 RGB, the pipeline's output resized back to H×W where the sizes were
            rounded to multiples of 8.
        """
        from PIL import Image

        images, masks, seeds = _many_inputs(self.name, images, masks, seeds)
        n, h, w = masks.shape
        th, tw = max(8, round(h / 8) * 8), max(8, round(w / 8) * 8)  # latents are 1/8 size
        generators = [self._torch.Generator(device=self.device).manual_seed(int(s)) for s in seeds]
        with self._lock:
            results = self.pipe(
                prompt=[self.prompt] * n,
                image=[Image.fromarray(im) for im in images],
                mask_image=[Image.fromarray(m.astype(np.uint8) * 255) for m in masks],  # white = repaint
                height=th,
                width=tw,
                num_inference_steps=self.steps,
                guidance_scale=self.guidance,
                generator=generators,
            ).images
        outs = [np.asarray(r.convert("RGB")) for r in results]
        return np.stack([o if o.shape[:2] == (h, w) else cv2.resize(o, (w, h), interpolation=cv2.INTER_LINEAR)
                         for o in outs])

    def __call__(self, image, mask, seed):
        return self.fill_many(np.asarray(image)[None], np.asarray(mask)[None], np.array([seed]))[0]


def make_inpainter(config: InpaintConfig) -> Inpainter:
    """The backend ``config.backend`` names, loaded once for many batches."""
    if config.backend == "opencv":
        return OpencvInpainter(config.method, config.radius)
    if config.backend == "harmonic":
        return HarmonicInpainter(config.sweeps, config.omega, device=config.device)
    if config.backend == "lama":
        return LamaInpainter(config.weights, device=config.device, output_max=config.lama_output_max)
    return Sd2Inpainter(config.weights, device=config.device, prompt=config.prompt, steps=config.sd_steps,
                        guidance=config.sd_guidance)


def inpaint(
    images: np.ndarray, holes: np.ndarray, inpainter: Inpainter, *, dilate: int = 2, seeds: np.ndarray | None = None
) -> InpaintResult:
    """The inpainting stage over a batch.

    Args:
        images: (B, H, W, 3) uint8 RGB rendered novel views.
        holes: (B, H, W) bool, True = no rendered surface.
        inpainter: from :func:`make_inpainter`.
        dilate: hole margin in pixels (``InpaintConfig.dilate``).
        seeds: optional (B,) int per-sample noise seeds (used by ``sd2``), e.g. drawn from each
            sample's own generator; default 0..B-1.

    Returns:
        InpaintResult: filled views, bit-identical to ``images`` outside the dilated holes.

    A network backend (``fill_many``) gets every view with holes in one call, so its output may
    depend on which views come together: callers that need the same bits whatever their own
    batching pass a fixed group (the render job: the views of one source image).
    """
    images, holes = np.asarray(images), np.asarray(holes)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ShapeError("images", "(B, H, W, 3) uint8", f"{images.shape} {images.dtype}")
    if holes.shape != images.shape[:3] or holes.dtype != np.bool_:
        raise ShapeError("holes", f"{images.shape[:3]} bool", f"{holes.shape} {holes.dtype}")
    if int(dilate) < 0:
        raise ConfigError(f"inpaint.dilate: expected >= 0, got {dilate!r}")
    if seeds is not None and np.asarray(seeds).shape != (images.shape[0],):
        raise ShapeError("seeds", f"({images.shape[0]},)", np.asarray(seeds).shape)
    if hasattr(inpainter, "fill_batch"):
        return _inpaint_on_device(images, holes, inpainter, int(dilate))
    masks = dilate_holes(holes, int(dilate))
    seeds = np.arange(images.shape[0]) if seeds is None else np.asarray(seeds)
    todo = [i for i in range(images.shape[0]) if masks[i].any()]
    if hasattr(inpainter, "fill_many"):
        fills = np.asarray(inpainter.fill_many(images[todo], masks[todo], seeds[todo])) if todo else []
        if len(fills) != len(todo):
            raise ShapeError(f"{inpainter.name} output", f"{len(todo)} views", f"{len(fills)}")
    else:
        fills = (np.asarray(inpainter(images[i], masks[i], int(seeds[i]))) for i in todo)
    out = images.copy()
    for i, filled in zip(todo, fills):
        if filled.shape != images.shape[1:] or filled.dtype != np.uint8:
            raise ShapeError(f"{inpainter.name} output", f"{images.shape[1:]} uint8", f"{filled.shape} {filled.dtype}")
        out[i][masks[i]] = filled[masks[i]]  # paste back: only hole pixels come from the model
    return InpaintResult(out, masks, inpainter.name, getattr(inpainter, "weights_sha256", None))


def _inpaint_on_device(images: Any, holes: Any, inpainter: Any, dilate: int) -> InpaintResult:
    """Dilation and fill of a batched backend on its device: torch in → torch out (zero-copy on
    that device), anything else → numpy."""
    masks = inpaint_kernels.dilate_holes(holes, hole_element(dilate), device=inpainter.device)
    filled = inpainter.fill_batch(images, masks)
    if is_torch(images):
        import torch

        return InpaintResult(wp.to_torch(filled), wp.to_torch(masks).view(torch.bool), inpainter.name)
    return InpaintResult(filled.numpy(), masks.numpy().view(np.bool_), inpainter.name)


def inpaint_batch(
    images: Any, holes: Any, inpainter: Inpainter, *, dilate: int = 2, seeds: np.ndarray | None = None
) -> InpaintResult:
    """The inpainting stage over many views at once (all views of one image, or of several), on
    the device for a batched backend (``"harmonic"``).

    Args:
        images: (B, H, W, 3) uint8 RGB rendered novel views, numpy or torch.
        holes: (B, H, W) bool, True = no rendered surface, numpy or torch.
        inpainter, dilate, seeds: as :func:`inpaint`.

    Returns:
        InpaintResult whose images and masks are torch tensors (on the backend's device for a
        batched backend, else on ``images``' device) when ``images`` is one, else numpy arrays;
        the same values as :func:`inpaint`.
    """
    as_torch = is_torch(images)
    shape = tuple(images.shape)
    dtype = str(images.dtype)
    if len(shape) != 4 or shape[-1] != 3 or dtype not in ("uint8", "torch.uint8"):
        raise ShapeError("images", "(B, H, W, 3) uint8", f"{shape} {dtype}")
    if tuple(holes.shape) != shape[:3] or str(holes.dtype) not in ("bool", "torch.bool"):
        raise ShapeError("holes", f"{shape[:3]} bool", f"{tuple(holes.shape)} {holes.dtype}")
    if int(dilate) < 0:
        raise ConfigError(f"inpaint.dilate: expected >= 0, got {dilate!r}")
    if seeds is not None and np.asarray(seeds).shape != (shape[0],):
        raise ShapeError("seeds", f"({shape[0]},)", np.asarray(seeds).shape)
    if hasattr(inpainter, "fill_batch"):
        return _inpaint_on_device(images, holes, inpainter, int(dilate))
    if not as_torch:
        return inpaint(images, holes, inpainter, dilate=dilate, seeds=seeds)
    import torch

    result = inpaint(images.cpu().numpy(), holes.cpu().numpy(), inpainter, dilate=dilate, seeds=seeds)
    return InpaintResult(torch.from_numpy(result.images).to(images.device),
                         torch.from_numpy(result.masks).to(images.device), result.backend, result.weights_sha256)


def masked_ground_truth(valid1: Any, inpainted: Any, depth1: Any, corr1to0: Any, corr0to1: Any,
                        visible0: Any) -> tuple[Any, Any, Any, Any]:
    """The ground truth as written: the rendered maps without the inpainted pixels (numpy or torch).

    The one definition of it: the render job masks its batches with it, and format 2's reader
    (``data.codec``) masks the views it derives on load with it, so both give the same bits.

    Args:
        valid1, inpainted: (B, H1, W1) bool, the rendered mask and the inpainted (dilated) holes.
        depth1: (B, H1, W1) float32, or None (homography pairs: no depth); corr1to0: (B, H1, W1, 2)
            float32; corr0to1: (B, H, W, 2) float32; visible0: (B, H, W) bool (``synthesize_views``).
            depth1, corr1to0, or corr0to1 with visible0, may be None where the caller does not
            want that result (a reader deriving some arrays only): its result is then None.

    Returns:
        (valid1 & ~inpainted, depth1 with 0 outside it, corr1to0 with NaN outside it, visible0
        cleared where the view-0 pixel lands, rounded to the nearest pixel, on a view-1 pixel
        outside it).
    """
    valid = valid1 & ~inpainted
    if is_torch(valid):
        import torch

        where, rint, nan, zero = torch.where, torch.round, float("nan"), 0.0
        batch = torch.arange(valid.shape[0], device=valid.device)[:, None, None]
    else:
        where, rint, nan, zero = np.where, np.rint, np.float32(np.nan), np.float32(0)
        batch = np.arange(valid.shape[0])[:, None, None]
    corr1to0 = None if corr1to0 is None else where(valid[..., None], corr1to0, nan)
    depth1 = None if depth1 is None else where(valid, depth1, zero)
    if corr0to1 is None or visible0 is None:
        return valid, depth1, corr1to0, None
    h1, w1 = valid.shape[1:]
    q = rint(corr0to1)
    x, y = q[..., 0], q[..., 1]
    inside = visible0 & (x >= 0) & (x < w1) & (y >= 0) & (y < h1)  # NaN compares False
    xi, yi = where(inside, x, zero), where(inside, y, zero)  # in range, so the integer cast is exact
    xi, yi = (xi.long(), yi.long()) if is_torch(xi) else (xi.astype(np.int64), yi.astype(np.int64))
    visible0 = inside & valid[batch, yi, xi]
    return valid, depth1, corr1to0, visible0
