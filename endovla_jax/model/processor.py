"""Qwen2-VL processor: image preprocessing, the chat template, tokenization, loss masks and batch collation.

Images (host path, `preprocess_images`): the same computation as transformers' `Qwen2VLImageProcessor` (its PIL
backend; torchvision is not installable here): `smart_resize` to multiples of patch * merge (28) within
[min_pixels, max_pixels], PIL bicubic resize of the uint8 image, rescale by 1/255 (in float64, then float32),
CLIP mean/std normalisation, the frame repeated `temporal_patch_size` (2) times, and patches flattened in 2x2
merge-window order to `pixel_values` (N, C*T*P*P = 1176) with `image_grid_thw` (n_images, 3). Tests: bit-identical
to transformers on random images of many sizes and aspect ratios.

Images (device path, `preprocess_frames`): a jittable jnp version for a batch of same-size uint8 frames
(the closed-loop simulator). PIL's bicubic resampling is a separable pair of 1-D convolutions with fixed-point
weights (22 fractional bits), each pass rounded and clipped to uint8. `resize_weights` builds those exact weights
on the host (numpy, static per frame size) and the device applies them as two dense matmuls at float32 `HIGHEST`
precision, rounding between passes like PIL and in the pass order the installed Pillow uses (`_pass_order`).
The only difference left is float32 summation versus PIL's integer sums: a resized pixel can differ by one uint8
level when its exact value lies near a rounding boundary, and a first-pass flip can reach the second pass and
flip it too (two levels). How often depends on the CPU's float sums: two 400x400 frames (940k values) differ at
0-8 values, max 1 level, on an AMD AVX2 CPU, and at 0.094%, max 2 levels (2 values), on an Intel AVX-512 one.
`jax.image.resize(method="bicubic")` uses the same Keys kernel but float weights and no rounding between passes:
on the same frames it differs from PIL by up to ~20 levels (mean 0.27), so it is not used.

Text (`tokenize`, `encode`): the Qwen2-VL-Instruct chat template (`QWEN2_VL_CHAT_TEMPLATE`, the checkpoints' own):

  <|im_start|>system\\nYou are a helpful assistant.<|im_end|>\\n<|im_start|>user\\n
  <|vision_start|><|image_pad|><|vision_end|>{instruction}<|im_end|>\\n<|im_start|>assistant\\n{answer}<|im_end|>\\n

The user content is [image(s), text] (the paper's "<image>" prefix is the image slot; "<image>" markers in the
instruction, if any, place the images). Each image's single `<|image_pad|>` is expanded to
grid_t * grid_h * grid_w / merge^2 copies, as `Qwen2VLProcessor` does. The prompt (up to and including
"<|im_start|>assistant\\n") and the answer ("{answer}<|im_end|>\\n") are tokenized separately, so a sampler's prompt
ids are exactly the prefix of the SFT ids; tests check the concatenation equals tokenizing the whole chat text.

Loss mask: 1 on the answer tokens, the closing `<|im_end|>` and the trailing "\\n", as the official Qwen2-VL
fine-tuning code (qwen-vl-finetune: the assistant turn minus its 3-token "<|im_start|>assistant\\n" header) and
LLaMA-Factory's qwen2_vl template label the assistant turn. The newline is predicted after `<|im_end|>`, which
stops generation, so it never changes sampling; it keeps SFT identical to the reference recipe.
`mm_token_type_ids` is 1 on `<|image_pad|>` tokens and 0 elsewhere (transformers 5 needs it for M-RoPE).

Special ids are read from the tokenizer (`SpecialTokens.from_tokenizer`), never hard-coded. transformers'
`Qwen2VLProcessor` cannot be built here (its constructor requires a video processor class, which needs
torchvision); the tests run its `__call__` with that constructor check bypassed as the reference for ids,
attention mask and mm_token_type_ids.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

Array = jax.Array

PREPROCESSOR_CONFIG_NAME = "preprocessor_config.json"
PROCESSOR_CONFIG_NAME = "processor_config.json"
OPENAI_CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
_PIL_BICUBIC = 3  # PIL.Image.Resampling.BICUBIC, the only resample Qwen2-VL checkpoints use
_PIL_PRECISION_BITS = 32 - 8 - 2  # fixed-point fraction bits of PIL's 8-bit resampling (Resample.c)

DEFAULT_SYSTEM_PROMPT = "You are a helpful assistant."
IMAGE_MARKER = "<image>"

# The chat template shipped with Qwen2-VL-2B/7B-Instruct (chat_template.json). Set on the tiny tokenizer and used as
# the reference construction in tests; `tokenize` builds the same text directly so it can split prompt and answer.
QWEN2_VL_CHAT_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}{% for message in messages %}"
    "{% if loop.first and message['role'] != 'system' %}<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n"
    "{% endif %}<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}{{ message['content'] }}"
    "<|im_end|>\n{% else %}{% for content in message['content'] %}{% if content['type'] == 'image' or 'image' in "
    "content or 'image_url' in content %}{% set image_count.value = image_count.value + 1 %}{% if add_vision_id %}"
    "Picture {{ image_count.value }}: {% endif %}<|vision_start|><|image_pad|><|vision_end|>{% elif content['type'] "
    "== 'video' or 'video' in content %}{% set video_count.value = video_count.value + 1 %}{% if add_vision_id %}"
    "Video {{ video_count.value }}: {% endif %}<|vision_start|><|video_pad|><|vision_end|>{% elif 'text' in content "
    "%}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n{% endif %}{% endfor %}{% if add_generation_prompt %}"
    "<|im_start|>assistant\n{% endif %}")


# ----------------------------------------------------------------------------------------------------------------
# Image processor config
# ----------------------------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class ImageProcessorConfig:
  """The fields of a Qwen2-VL `preprocessor_config.json` that change the output (defaults = Qwen2-VL's)."""
  min_pixels: int = 56 * 56
  max_pixels: int = 28 * 28 * 1280
  patch_size: int = 14
  temporal_patch_size: int = 2
  merge_size: int = 2
  image_mean: tuple[float, float, float] = OPENAI_CLIP_MEAN
  image_std: tuple[float, float, float] = OPENAI_CLIP_STD
  rescale_factor: float = 1 / 255

  def __post_init__(self):
    if not 0 < self.min_pixels <= self.max_pixels:
      raise ValueError(f"need 0 < min_pixels <= max_pixels, got {self.min_pixels}, {self.max_pixels}")
    if len(self.image_mean) != 3 or len(self.image_std) != 3:
      raise ValueError(f"image_mean / image_std need 3 values, got {self.image_mean} / {self.image_std}")

  @property
  def factor(self) -> int:
    """Side lengths are multiples of this (28 for Qwen2-VL)."""
    return self.patch_size * self.merge_size

  @property
  def patch_dim(self) -> int:
    """Length of one flattened patch vector: 3 * T * P * P (1176)."""
    return 3 * self.temporal_patch_size * self.patch_size ** 2

  @classmethod
  def from_dict(cls, d: dict[str, Any], *, source: str = "preprocessor config") -> ImageProcessorConfig:
    """Reads transformers' format. As in `Qwen2VLImageProcessor.__init__`, `min_pixels` / `max_pixels` override
    `size["shortest_edge"]` / `size["longest_edge"]`. Options Qwen2-VL never changes must keep their defaults."""
    for key, want in (("do_resize", True), ("do_rescale", True), ("do_normalize", True), ("resample", _PIL_BICUBIC)):
      if key in d and d[key] != want:
        raise ValueError(f"{source}: {key}={d[key]!r} is not supported (expected {want!r})")
    size = d.get("size") or {}
    kwargs: dict[str, Any] = {}
    for field, size_key in (("min_pixels", "shortest_edge"), ("max_pixels", "longest_edge")):
      value = d.get(field, size.get(size_key))
      if value is not None:
        kwargs[field] = int(value)
    for field in ("patch_size", "temporal_patch_size", "merge_size"):
      if d.get(field) is not None:
        kwargs[field] = int(d[field])
    for field in ("image_mean", "image_std"):
      if d.get(field) is not None:
        kwargs[field] = tuple(float(v) for v in d[field])
    if d.get("rescale_factor") is not None:
      kwargs["rescale_factor"] = float(d["rescale_factor"])
    try:
      return cls(**kwargs)
    except ValueError as e:
      raise ValueError(f"{source}: {e}") from None

  @classmethod
  def from_dir(cls, path: str | os.PathLike) -> ImageProcessorConfig:
    """Reads a checkpoint directory's `preprocessor_config.json` (the hub layout) or, failing that, the
    "image_processor" entry of the `processor_config.json` that transformers 5's processor `save_pretrained`
    writes."""
    path = os.fspath(path)
    for name, key in ((PREPROCESSOR_CONFIG_NAME, None), (PROCESSOR_CONFIG_NAME, "image_processor")):
      file = os.path.join(path, name)
      if not os.path.isfile(file):
        continue
      with open(file) as f:
        try:
          d = json.load(f)
        except json.JSONDecodeError as e:
          raise ValueError(f"{file}: not valid JSON ({e})") from None
      if key is not None:
        if not isinstance(d.get(key), dict):
          raise ValueError(f"{file}: no {key!r} entry")
        d = d[key]
      return cls.from_dict(d, source=file)
    raise FileNotFoundError(f"{path}: no {PREPROCESSOR_CONFIG_NAME} or {PROCESSOR_CONFIG_NAME} in the checkpoint "
                            "directory")

  def to_dict(self) -> dict[str, Any]:
    """transformers' `preprocessor_config.json` content (`Qwen2VLImageProcessor.from_pretrained` reads it)."""
    return {
        "image_processor_type": "Qwen2VLImageProcessor", "do_resize": True, "resample": _PIL_BICUBIC,
        "do_rescale": True, "rescale_factor": self.rescale_factor, "do_normalize": True,
        "image_mean": list(self.image_mean), "image_std": list(self.image_std), "do_convert_rgb": True,
        "min_pixels": self.min_pixels, "max_pixels": self.max_pixels,
        "size": {"shortest_edge": self.min_pixels, "longest_edge": self.max_pixels},
        "patch_size": self.patch_size, "temporal_patch_size": self.temporal_patch_size,
        "merge_size": self.merge_size,
    }

  def save(self, path: str | os.PathLike) -> str:
    """Writes `<path>/preprocessor_config.json`; returns the file name."""
    os.makedirs(path, exist_ok=True)
    file = os.path.join(os.fspath(path), PREPROCESSOR_CONFIG_NAME)
    with open(file, "w") as f:
      json.dump(self.to_dict(), f, indent=2, sort_keys=True)
      f.write("\n")
    return file


# ----------------------------------------------------------------------------------------------------------------
# Image preprocessing
# ----------------------------------------------------------------------------------------------------------------

def smart_resize(height: int, width: int, cfg: ImageProcessorConfig) -> tuple[int, int]:
  """Target (height, width): multiples of `cfg.factor`, area within [min_pixels, max_pixels], aspect kept.

  Same arithmetic as transformers' `smart_resize` (round, then a sqrt rescale down with floor or up with ceil).
  """
  if height <= 0 or width <= 0:
    raise ValueError(f"image of zero size: {height}x{width} (height x width)")
  if max(height, width) / min(height, width) > 200:
    raise ValueError(f"image {height}x{width}: aspect ratio must be at most 200")
  factor = cfg.factor
  h_bar = round(height / factor) * factor
  w_bar = round(width / factor) * factor
  if h_bar * w_bar > cfg.max_pixels:
    beta = math.sqrt((height * width) / cfg.max_pixels)
    h_bar = max(factor, math.floor(height / beta / factor) * factor)
    w_bar = max(factor, math.floor(width / beta / factor) * factor)
  elif h_bar * w_bar < cfg.min_pixels:
    beta = math.sqrt(cfg.min_pixels / (height * width))
    h_bar = math.ceil(height * beta / factor) * factor
    w_bar = math.ceil(width * beta / factor) * factor
  return h_bar, w_bar


def image_grid_thw(height: int, width: int, cfg: ImageProcessorConfig) -> tuple[int, int, int]:
  """(grid_t, grid_h, grid_w) in patches of an image of this size: one frame -> grid_t = 1."""
  h, w = smart_resize(height, width, cfg)
  return 1, h // cfg.patch_size, w // cfg.patch_size


def num_image_tokens(grid_thw: Sequence[int], cfg: ImageProcessorConfig) -> int:
  """`<|image_pad|>` tokens of one image: its patches / merge^2 (196 for a 400x400 frame with defaults)."""
  t, h, w = (int(v) for v in grid_thw)
  return t * h * w // cfg.merge_size ** 2


def _as_uint8_image(image: Any, name: str) -> np.ndarray:
  """A PIL image (converted to RGB) or a uint8 (H, W, 3) array -> uint8 (H, W, 3); anything else is an error."""
  if isinstance(image, Image.Image):
    image = np.asarray(image.convert("RGB"))
  if not isinstance(image, np.ndarray):
    raise TypeError(f"{name}: expected a uint8 numpy array (H, W, 3) or a PIL image, got {type(image).__name__}")
  if image.ndim != 3 or image.shape[-1] != 3:
    raise ValueError(f"{name}: expected shape (H, W, 3), got {image.shape}")
  if image.dtype != np.uint8:
    raise TypeError(f"{name}: expected dtype uint8, got {image.dtype}")
  if image.shape[0] == 0 or image.shape[1] == 0:
    raise ValueError(f"{name}: image of zero size {image.shape}")
  return image


def _normalize(x_hwc: np.ndarray, cfg: ImageProcessorConfig) -> np.ndarray:
  """uint8 -> float32 (x / 255 - mean) / std, in transformers' precision (rescale in float64, then float32)."""
  x = (x_hwc.astype(np.float64) * cfg.rescale_factor).astype(np.float32)
  return (x - np.asarray(cfg.image_mean, np.float32)) / np.asarray(cfg.image_std, np.float32)


def _patchify(x_hwc, cfg: ImageProcessorConfig, xp=np):
  """(H, W, C) -> (N, C*T*P*P): patches in merge-window order (row-major over windows, then 2x2 inside a
  window), each vector laid out (C, T, P, P) with the frame repeated T times."""
  h, w, c = x_hwc.shape
  p, m, t = cfg.patch_size, cfg.merge_size, cfg.temporal_patch_size
  gh, gw = h // p, w // p
  x = x_hwc.reshape(gh // m, m, p, gw // m, m, p, c)
  x = x.transpose(0, 3, 1, 4, 6, 2, 5)  # (gh/m, gw/m, m, m, C, P, P)
  x = xp.broadcast_to(x[:, :, :, :, :, None], (*x.shape[:5], t, p, p))
  return x.reshape(gh * gw, c * t * p * p)


def preprocess_image(image: Any, cfg: ImageProcessorConfig, *, name: str = "image"
                     ) -> tuple[np.ndarray, tuple[int, int, int]]:
  """One image (uint8 (H, W, 3) or PIL) -> (patches (N, patch_dim) float32, (grid_t, grid_h, grid_w))."""
  image = _as_uint8_image(image, name)
  height, width = smart_resize(image.shape[0], image.shape[1], cfg)
  resized = np.asarray(Image.fromarray(image).resize((width, height), resample=Image.Resampling.BICUBIC))
  return _patchify(_normalize(resized, cfg), cfg), (1, height // cfg.patch_size, width // cfg.patch_size)


def preprocess_images(images: Sequence[Any], cfg: ImageProcessorConfig) -> tuple[np.ndarray, np.ndarray]:
  """Images -> (pixel_values (sum N_i, patch_dim) float32, image_grid_thw (n_images, 3) int32)."""
  if len(images) == 0:
    return np.zeros((0, cfg.patch_dim), np.float32), np.zeros((0, 3), np.int32)
  patches, grids = zip(*(preprocess_image(im, cfg, name=f"image {i}") for i, im in enumerate(images)))
  return np.concatenate(patches, axis=0), np.asarray(grids, np.int32)


@functools.lru_cache(maxsize=None)
def resize_weights(in_size: int, out_size: int) -> np.ndarray:
  """PIL's 8-bit bicubic resampling weights as a dense, read-only (out_size, in_size) float32 matrix.

  Mirrors Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc`: Keys cubic kernel (a = -0.5) of support 2,
  widened by the scale when downsampling (antialiasing), taps clipped to the image and renormalised, then rounded
  to 22-bit fixed point. Values k / 2^22 are exact in float32.
  """
  scale = in_size / out_size
  filterscale = max(scale, 1.0)
  support = 2.0 * filterscale
  w = np.zeros((out_size, in_size), np.float64)
  for xx in range(out_size):
    center = (xx + 0.5) * scale
    xmin = max(int(center - support + 0.5), 0)
    xmax = min(int(center + support + 0.5), in_size)
    # Same float64 operations in the same order as Pillow's C, so the fixed-point rounding below agrees.
    x = np.abs((np.arange(xmin, xmax) - center + 0.5) * (1.0 / filterscale))
    k = np.where(x < 1.0, ((-0.5 + 2.0) * x - (-0.5 + 3.0)) * x * x + 1.0,
                 np.where(x < 2.0, (((x - 5.0) * x + 8.0) * x - 4.0) * -0.5, 0.0))
    total = np.cumsum(k)[-1] if len(k) else 0.0  # sequential, like C's loop (np.sum is pairwise)
    w[xx, xmin:xmax] = k / total if total != 0.0 else k
  one = float(1 << _PIL_PRECISION_BITS)
  fixed = np.where(w < 0, np.trunc(-0.5 + w * one), np.trunc(0.5 + w * one))  # C's (int) cast truncates
  weights = (fixed / one).astype(np.float32)
  weights.setflags(write=False)
  return weights


def _resize_pass(x, weights_oi: np.ndarray, axis: int, xp=jnp):
  """One PIL resampling pass along `axis` of a float image holding uint8 values: weighted sum, round half up,
  clip to [0, 255] (PIL adds 2^21 and shifts right by 22)."""
  if xp is np:
    y = np.tensordot(x, weights_oi, axes=([axis], [1]))
  else:
    y = jnp.tensordot(x, jnp.asarray(weights_oi), axes=([axis], [1]), precision=jax.lax.Precision.HIGHEST)
  y = xp.moveaxis(y, -1, axis)
  return xp.clip(xp.floor(y + 0.5), 0.0, 255.0)


@functools.lru_cache(maxsize=None)
def _pass_order(in_hw: tuple[int, int], out_hw: tuple[int, int]) -> tuple[int, ...]:
  """Axes in the order the installed Pillow resamples them (only axes whose size changes).

  Pillow <= 12 always runs the horizontal pass first; Pillow 13 sometimes starts with the vertical one, and the
  uint8 rounding between passes makes the order visible. Rather than encode a version-specific rule, resize a
  random probe of this size with PIL once and keep the order that reproduces it.
  """
  axes = tuple(a for a in (1, 0) if in_hw[a] != out_hw[a])
  if len(axes) < 2:
    return axes
  probe = np.random.default_rng(0).integers(0, 256, (*in_hw, 3), dtype=np.uint8)
  want = np.asarray(Image.fromarray(probe).resize(out_hw[::-1], resample=Image.Resampling.BICUBIC), np.float32)

  def mismatches(order):  # the wrong order misses ~half the pixels, the right one a handful at most
    x = probe.astype(np.float32)
    for a in order:
      x = _resize_pass(x, resize_weights(in_hw[a], out_hw[a]), a, xp=np)
    return int(np.count_nonzero(x != want))

  return min((axes, axes[::-1]), key=mismatches)


def preprocess_frames(frames_bhwc: Array, cfg: ImageProcessorConfig) -> Array:
  """Jittable device path: uint8 frames (B, H, W, 3) of one size -> pixel_values (B * N, patch_dim) float32.

  Same layout as `preprocess_images` on the B frames (image b's patches at rows b*N .. (b+1)*N - 1; each has
  grid `image_grid_thw(H, W, cfg)`), and the same values up to the rare +-1 level rounding described in the
  module docstring. `cfg` is static (a frozen dataclass: pass it via closure or `static_argnames`).
  """
  if frames_bhwc.ndim != 4 or frames_bhwc.shape[-1] != 3:
    raise ValueError(f"frames: expected shape (B, H, W, 3), got {frames_bhwc.shape}")
  if frames_bhwc.dtype != jnp.uint8:
    raise TypeError(f"frames: expected dtype uint8, got {frames_bhwc.dtype}")
  _, in_h, in_w, _ = frames_bhwc.shape
  out_h, out_w = smart_resize(in_h, in_w, cfg)
  mean = jnp.asarray(cfg.image_mean, jnp.float32)
  std = jnp.asarray(cfg.image_std, jnp.float32)

  order = _pass_order((in_h, in_w), (out_h, out_w))  # PIL skips a pass whose size does not change

  def one_frame(frame_hwc: Array) -> Array:
    x = frame_hwc.astype(jnp.float32)
    for axis in order:
      x = _resize_pass(x, resize_weights((in_h, in_w)[axis], (out_h, out_w)[axis]), axis)
    x = (x * jnp.float32(cfg.rescale_factor) - mean) / std
    return _patchify(x, cfg, xp=jnp)

  patches_bnd = jax.vmap(one_frame)(frames_bhwc)
  return patches_bnd.reshape(-1, cfg.patch_dim)


# ----------------------------------------------------------------------------------------------------------------
# Chat template and tokenization
# ----------------------------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class SpecialTokens:
  """Ids of Qwen2-VL's special tokens, read from a tokenizer. `stop_ids` end generation (as generation_config)."""
  im_start: int
  im_end: int
  endoftext: int
  vision_start: int
  vision_end: int
  image_pad: int
  pad: int

  @property
  def stop_ids(self) -> tuple[int, int]:
    return self.im_end, self.endoftext

  @classmethod
  def from_tokenizer(cls, tokenizer) -> SpecialTokens:
    names = {"im_start": "<|im_start|>", "im_end": "<|im_end|>", "endoftext": "<|endoftext|>",
             "vision_start": "<|vision_start|>", "vision_end": "<|vision_end|>", "image_pad": "<|image_pad|>"}
    vocab = tokenizer.get_vocab()
    missing = [tok for tok in names.values() if tok not in vocab]
    if missing:
      raise ValueError(f"tokenizer {getattr(tokenizer, 'name_or_path', '')!r} lacks Qwen2-VL special tokens {missing}")
    ids = {field: vocab[tok] for field, tok in names.items()}
    pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else ids["endoftext"]
    return cls(pad=int(pad), **ids)


@dataclasses.dataclass(frozen=True, eq=False)
class TokenizedExample:
  """One unpadded sample. Arrays are (T,) int32; `prompt_len` tokens of prompt, then the answer (if any)."""
  input_ids: np.ndarray
  loss_mask: np.ndarray
  mm_token_type_ids: np.ndarray
  image_grid_thw: np.ndarray  # (n_images, 3) int32
  prompt_len: int

  @property
  def length(self) -> int:
    return int(self.input_ids.shape[0])


@dataclasses.dataclass(frozen=True, eq=False)
class Example(TokenizedExample):
  """A tokenized sample with its images' `pixel_values` (sum N_i, patch_dim) float32."""
  pixel_values: np.ndarray


def chat_text(instruction: str, num_images: int, *, system_prompt: str = DEFAULT_SYSTEM_PROMPT) -> str:
  """The chat prompt of one user turn, ending with the generation header "<|im_start|>assistant\\n".

  Images go where the instruction has "<image>" markers, or before the text if it has none (user content
  [image, ..., text], as the paper's "<image>..." prompts mean).
  """
  image_slot = "<|vision_start|><|image_pad|><|vision_end|>"
  markers = instruction.count(IMAGE_MARKER)
  if markers == 0:
    user = image_slot * num_images + instruction
  elif markers == num_images:
    user = instruction.replace(IMAGE_MARKER, image_slot)
  else:
    raise ValueError(f"instruction has {markers} {IMAGE_MARKER!r} markers but there are {num_images} images")
  return (f"<|im_start|>system\n{system_prompt}<|im_end|>\n<|im_start|>user\n{user}<|im_end|>\n"
          f"<|im_start|>assistant\n")


def answer_suffix(answer: str) -> str:
  """The assistant turn after its header: what SFT trains on (`loss_mask` = 1)."""
  return f"{answer}<|im_end|>\n"


def _encode(tokenizer, text: str) -> list[int]:
  return list(tokenizer(text, add_special_tokens=False)["input_ids"])


def tokenize(tokenizer, special: SpecialTokens, grid_thw: np.ndarray | Sequence[Sequence[int]], instruction: str,
             answer: str | None, cfg: ImageProcessorConfig, *,
             system_prompt: str = DEFAULT_SYSTEM_PROMPT) -> TokenizedExample:
  """Token ids of one sample whose images have grids `grid_thw` (n_images, 3): no pixels needed (the simulator
  tokenizes its fixed prompt once). `answer=None` gives the generation prompt only."""
  grid_thw = np.asarray(grid_thw, np.int32).reshape(-1, 3)
  prompt = _encode(tokenizer, chat_text(instruction, len(grid_thw), system_prompt=system_prompt))
  answer_ids = [] if answer is None else _encode(tokenizer, answer_suffix(answer))
  # Image slots come only from the template: image / vision tokens written inside the texts are refused.
  n_pad = prompt.count(special.image_pad)
  if n_pad != len(grid_thw) or prompt.count(special.vision_start) != len(grid_thw) or any(
      i in (special.image_pad, special.vision_start, special.vision_end) for i in answer_ids):
    raise ValueError(f"instruction/answer text contains vision special tokens: {n_pad} image slots for "
                     f"{len(grid_thw)} images (instruction {instruction[:60]!r}..., answer {answer!r})")
  ids: list[int] = []
  mm: list[int] = []
  images = iter(grid_thw)
  for tok in prompt:
    n = num_image_tokens(next(images), cfg) if tok == special.image_pad else 1
    ids.extend([tok] * n)
    mm.extend([int(tok == special.image_pad)] * n)
  prompt_len = len(ids)
  ids.extend(answer_ids)
  mm.extend([0] * len(answer_ids))
  loss = [0] * prompt_len + [1] * len(answer_ids)
  return TokenizedExample(input_ids=np.asarray(ids, np.int32), loss_mask=np.asarray(loss, np.int32),
                          mm_token_type_ids=np.asarray(mm, np.int32), image_grid_thw=grid_thw,
                          prompt_len=prompt_len)


# ----------------------------------------------------------------------------------------------------------------
# Batching
# ----------------------------------------------------------------------------------------------------------------

def bucket_length(length: int, buckets: Sequence[int] | None) -> int:
  """The smallest bucket >= length (or `length` itself when `buckets` is None)."""
  if buckets is None:
    return length
  fitting = [b for b in sorted(buckets) if b >= length]
  if not fitting:
    raise ValueError(f"sequence of {length} tokens exceeds the largest length bucket {max(buckets)}")
  return fitting[0]


def collate(examples: Sequence[TokenizedExample], pad_id: int, *, padding_side: str = "right",
            buckets: Sequence[int] | None = None) -> dict[str, np.ndarray]:
  """Pads examples to one length (the longest, rounded up to a bucket) and stacks them.

  Returns numpy arrays: input_ids, attention_mask, loss_mask, mm_token_type_ids (B, L) int32; image_grid_thw
  (n_images, 3) int32 and, when the examples carry pixels, pixel_values (sum N, patch_dim) float32, both in
  sample order (the order the model scatters image features). Samplers pad prompts on the left (so every row's
  last token is at L - 1); the trainer pads full sequences on the right.
  """
  if padding_side not in ("left", "right"):
    raise ValueError(f"padding_side must be 'left' or 'right', got {padding_side!r}")
  if not examples:
    raise ValueError("collate: no examples")
  length = bucket_length(max(e.length for e in examples), buckets)
  out = {"input_ids": np.full((len(examples), length), pad_id, np.int32)}
  for key in ("attention_mask", "loss_mask", "mm_token_type_ids"):
    out[key] = np.zeros((len(examples), length), np.int32)
  for b, e in enumerate(examples):
    cols = slice(0, e.length) if padding_side == "right" else slice(length - e.length, length)
    out["input_ids"][b, cols] = e.input_ids
    out["attention_mask"][b, cols] = 1
    out["loss_mask"][b, cols] = e.loss_mask
    out["mm_token_type_ids"][b, cols] = e.mm_token_type_ids
  out["image_grid_thw"] = np.concatenate([e.image_grid_thw for e in examples], axis=0).astype(np.int32)
  with_pixels = [isinstance(e, Example) for e in examples]
  if any(with_pixels):
    if not all(with_pixels):
      raise ValueError("collate: some examples carry pixel_values and some do not")
    out["pixel_values"] = np.concatenate([e.pixel_values for e in examples], axis=0)
  return out


# ----------------------------------------------------------------------------------------------------------------
# The processor: a tokenizer + an image config
# ----------------------------------------------------------------------------------------------------------------

class Processor:
  """Qwen2-VL processor of one checkpoint: `encode` samples, `collate` batches, `decode` generations."""

  def __init__(self, tokenizer, image_config: ImageProcessorConfig, *,
               system_prompt: str = DEFAULT_SYSTEM_PROMPT):
    self.tokenizer = tokenizer
    self.image_config = image_config
    self.special = SpecialTokens.from_tokenizer(tokenizer)
    self.system_prompt = system_prompt

  @classmethod
  def from_dir(cls, path: str | os.PathLike, *, max_pixels: int | None = None, **kwargs) -> Processor:
    """Loads a checkpoint directory's tokenizer (transformers AutoTokenizer, local files only) and
    preprocessor_config.json; `max_pixels` overrides the checkpoint's."""
    from transformers import AutoTokenizer  # deferred: transformers is slow to import
    tokenizer = AutoTokenizer.from_pretrained(os.fspath(path), local_files_only=True)
    cfg = ImageProcessorConfig.from_dir(path)
    if max_pixels is not None:
      cfg = dataclasses.replace(cfg, max_pixels=int(max_pixels))
    return cls(tokenizer, cfg, **kwargs)

  def tokenize(self, grid_thw: np.ndarray | Sequence[Sequence[int]], instruction: str,
               answer: str | None = None) -> TokenizedExample:
    """Tokens only, for images of known grids (see `image_grid_thw(H, W, cfg)`)."""
    return tokenize(self.tokenizer, self.special, grid_thw, instruction, answer, self.image_config,
                    system_prompt=self.system_prompt)

  def encode(self, images: Sequence[Any], instruction: str, answer: str | None = None) -> Example:
    """Images (uint8 (H, W, 3) arrays or PIL) + instruction (+ answer for SFT) -> one Example."""
    pixel_values, grid_thw = preprocess_images(images, self.image_config)
    t = self.tokenize(grid_thw, instruction, answer)
    return Example(**{f.name: getattr(t, f.name) for f in dataclasses.fields(t)}, pixel_values=pixel_values)

  def collate(self, examples: Sequence[TokenizedExample], *, padding_side: str = "right",
              buckets: Sequence[int] | None = None) -> dict[str, np.ndarray]:
    return collate(examples, self.special.pad, padding_side=padding_side, buckets=buckets)

  def decode(self, ids: Sequence[int], *, skip_special_tokens: bool = True) -> str:
    return self.tokenizer.decode(list(ids), skip_special_tokens=skip_special_tokens,
                                 clean_up_tokenization_spaces=False)
