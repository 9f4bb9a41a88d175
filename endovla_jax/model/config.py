"""Typed, frozen configuration of the Qwen2-VL policy, convertible to and from transformers' `Qwen2VLConfig`.

Presets: `qwen2vl_2b()` and `qwen2vl_7b()` carry the real checkpoint shapes; `tiny(...)` is the same architecture
at laptop-CPU size (its tokenizer, and so its vocab size and special ids, comes from the processor).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import jax.numpy as jnp

ATTENTION_IMPLS = ("xla", "cudnn")
# How a one-row decode step runs: XLA's ops, model/decode_kernels.py throughout, or its attention block + norms
# with XLA's MLP GEMMs; "auto" picks by backend and dtype when traced (decode_kernels.resolve).
DECODE_KERNELS = ("auto", "xla", "pallas", "pallas_attention")
# The attention over the KV cache of a decode step of several rows: XLA's ops or decode_kernels.attend_rows;
# "auto" picks by backend and dtype when traced (decode_kernels.resolve_batched_attention).
BATCHED_DECODE_ATTENTION = ("auto", "xla", "pallas")
SINGLE_ROW_MATMULS = ("plain", "rows2", "rows2_opaque")  # how Linear multiplies one row: layers.single_row_matmul
PREFILL_KERNELS = ("xla", "mosaic")  # the MLPs' first GEMM + activation of many rows: XLA or prefill_kernels
SIBLING_PROJECTIONS = ("auto", "xla", "separate")  # q/k/v and gate/up on one multi-row input: layers.sibling_inputs
VISION_QKV = ("one_gemm", "v_apart")  # the ViT attention's qkv projection: vision.VisionAttention
_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}


def as_jnp_dtype(name: str):
  """'float32' / 'bfloat16' / 'float16' -> the jnp dtype (configs keep strings so they stay YAML/JSON-friendly)."""
  if name not in _DTYPES:
    raise ValueError(f"unknown dtype {name!r}; expected one of {sorted(_DTYPES)}")
  return _DTYPES[name]


@dataclasses.dataclass(frozen=True)
class VisionConfig:
  """The ViT: `depth` blocks of width `embed_dim`; the merger maps 2x2 patches to `out_hidden_size` (= LLM width)."""
  depth: int = 32
  embed_dim: int = 1280
  num_heads: int = 16
  mlp_ratio: int = 4
  in_channels: int = 3
  patch_size: int = 14
  temporal_patch_size: int = 2
  spatial_merge_size: int = 2
  out_hidden_size: int = 1536
  rope_theta: float = 10000.0
  layer_norm_eps: float = 1e-6

  @property
  def head_dim(self) -> int:
    return self.embed_dim // self.num_heads

  @property
  def patch_dim(self) -> int:
    """Length of one flattened patch vector: C * temporal_patch * patch * patch (1176 for Qwen2-VL)."""
    return self.in_channels * self.temporal_patch_size * self.patch_size * self.patch_size

  @property
  def mlp_dim(self) -> int:
    return self.embed_dim * self.mlp_ratio


@dataclasses.dataclass(frozen=True)
class TextConfig:
  """The Qwen2 decoder. `head_dim` is hidden_size // num_heads, as in transformers' Qwen2VLAttention."""
  vocab_size: int = 151936
  hidden_size: int = 1536
  intermediate_size: int = 8960
  num_layers: int = 28
  num_heads: int = 12
  num_kv_heads: int = 2
  rms_norm_eps: float = 1e-6
  rope_theta: float = 1000000.0
  mrope_section: tuple[int, ...] = (16, 24, 24)
  max_position_embeddings: int = 32768

  @property
  def head_dim(self) -> int:
    return self.hidden_size // self.num_heads


@dataclasses.dataclass(frozen=True)
class Qwen2VLConfig:
  """Whole-model configuration: vision tower, decoder, special token ids, and compute / parameter dtypes."""
  vision: VisionConfig = VisionConfig()
  text: TextConfig = TextConfig()
  image_token_id: int = 151655
  video_token_id: int = 151656
  vision_start_token_id: int = 151652
  vision_end_token_id: int = 151653
  eos_token_ids: tuple[int, ...] = (151645, 151643)
  pad_token_id: int = 151643
  bos_token_id: int | None = 151643
  tie_word_embeddings: bool = True
  dtype: str = "float32"        # compute dtype
  param_dtype: str = "float32"  # storage dtype of the weights
  # Softmax attention of the vision tower and of multi-token decoder calls (prefill, training): "xla" (einsum +
  # softmax, any backend) or "cudnn" (fused flash attention, NVIDIA GPUs, bf16/fp16). Single-token decode steps
  # always use the XLA form: one query row gains nothing from a fused kernel.
  attention: str = "xla"
  # How the decoder's projections multiply a single row (batch-1 decode): SINGLE_ROW_MATMULS. "rows2"
  # keeps XLA GPU from strength-reducing them into a materialised product (benchmarks/gemv_forms.py).
  single_row_matmul: str = "rows2"
  # The decoder's projections that read one multi-row input (q/k/v, gate/up; prefill, training, batched decode):
  # SIBLING_PROJECTIONS. "xla" lets XLA's dot merger run them as one GEMM over their concatenated weights,
  # "separate" keeps each its own GEMM, "auto" = "separate" from layers.SEPARATE_SIBLINGS_MIN_ROWS rows on
  # (the batch-1 prefill's merged gate/up GEMM is 2x slower on an H100), else "xla" (layers.sibling_inputs).
  sibling_projections: str = "auto"
  # A decode step of one row (batch 1, the real-time policy): "xla", "pallas" = 7 fused kernels per decoder layer
  # (endovla_jax/model/decode_kernels.py; Triton on a GPU, interpreted elsewhere), "pallas_attention" = those
  # for the norms and the attention block, XLA's GEMMs for the MLP, or "auto" = "pallas_attention" on a GPU for a
  # bf16/fp16 model (faster there, benchmarks/RESULTS.md), else "xla". Other calls keep XLA's ops.
  decode_kernels: str = "auto"
  # The attention over the KV cache in the one-token decode steps that are not the fused batch-1 step (batched
  # rollouts, or batch 1 with decode_kernels="xla"): "xla" (two batched GEMMs and the softmax between them, 5-6
  # kernels a layer) or "pallas" (one Triton kernel a layer, `decode_kernels.attend_rows`: each row's cache read
  # once, scores never in memory), where it applies: no sharding plan, a cache in the compute dtype that is whole
  # ATTEND_CHUNKs long (the Sampler allocates it so); elsewhere XLA's form. "auto" = "pallas" on a GPU for a
  # bf16/fp16 model (faster there at 2B/7B batch 64 and 16, benchmarks/RESULTS.md session 50), else "xla".
  batched_decode_attention: str = "auto"
  # The ViT MLP's fc1 + quick_gelu and the decoder MLP's gate/up + SwiGLU over many rows (batched prefill): "xla"
  # (cuBLAS, then the activation as its own pass) or "mosaic" (one Mosaic GPU kernel with the activation in its
  # epilogue, endovla_jax/model/prefill_kernels.py) where it applies: a Hopper GPU, bf16/fp16, one device, from
  # prefill_kernels.MIN_ROWS rows (and a batched decode step's gate/up: 8 to 64 rows), LoRA-free layers; elsewhere
  # XLA's form. Experimental; H100: 2B batch 64 +3-5%
  # frames/s, 7B batch 64 none, first call +32-49 s (session 44; ~20 s of it per-layer lowering, once per shape
  # since session 45, untimed on a GPU: benchmarks/RESULTS.md).
  prefill_kernels: str = "xla"
  # The ViT attention's qkv projection: "one_gemm" (one (E, 3E) GEMM; cuDNN's dense v operand is then a copy out
  # of its product) or "v_apart" (q|k and v as two GEMMs on distinct inputs, layers.sibling_inputs' "separate":
  # v needs no copy; same values). A LoRA-adapted qkv keeps one GEMM. Measured in benchmarks/prefill_forms.py
  # --parts vit_attention and latency.py --vision-qkv.
  vision_qkv: str = "one_gemm"

  def __post_init__(self):
    as_jnp_dtype(self.dtype)
    as_jnp_dtype(self.param_dtype)
    if self.attention not in ATTENTION_IMPLS:
      raise ValueError(f"attention={self.attention!r}; expected one of {ATTENTION_IMPLS}")
    if self.single_row_matmul not in SINGLE_ROW_MATMULS:
      raise ValueError(f"single_row_matmul={self.single_row_matmul!r}; expected one of {SINGLE_ROW_MATMULS}")
    if self.sibling_projections not in SIBLING_PROJECTIONS:
      raise ValueError(f"sibling_projections={self.sibling_projections!r}; expected one of {SIBLING_PROJECTIONS}")
    if self.prefill_kernels not in PREFILL_KERNELS:
      raise ValueError(f"prefill_kernels={self.prefill_kernels!r}; expected one of {PREFILL_KERNELS}")
    if self.prefill_kernels == "mosaic" and self.dtype == "float32":
      raise ValueError("prefill_kernels='mosaic' needs a bfloat16 or float16 compute dtype (wgmma); got 'float32'")
    if self.vision_qkv not in VISION_QKV:
      raise ValueError(f"vision_qkv={self.vision_qkv!r}; expected one of {VISION_QKV}")
    if self.decode_kernels not in DECODE_KERNELS:
      raise ValueError(f"decode_kernels={self.decode_kernels!r}; expected one of {DECODE_KERNELS}")
    if self.batched_decode_attention not in BATCHED_DECODE_ATTENTION:
      raise ValueError(f"batched_decode_attention={self.batched_decode_attention!r}; expected one of "
                       f"{BATCHED_DECODE_ATTENTION}")
    if self.attention == "cudnn" and self.dtype == "float32":
      raise ValueError("attention='cudnn' needs a bfloat16 or float16 compute dtype (cuDNN's fused attention has "
                       "no fp32 kernel); got dtype='float32'")
    t, v = self.text, self.vision
    if t.hidden_size % t.num_heads or t.num_heads % t.num_kv_heads:
      raise ValueError(f"text: hidden_size {t.hidden_size} / num_heads {t.num_heads} / num_kv_heads "
                       f"{t.num_kv_heads} must divide evenly")
    if 2 * sum(t.mrope_section) != t.head_dim:
      raise ValueError(f"text.mrope_section {t.mrope_section} must sum to head_dim/2 = {t.head_dim // 2}")
    if v.embed_dim % v.num_heads or v.head_dim % 4:
      raise ValueError(f"vision: embed_dim {v.embed_dim} / num_heads {v.num_heads} must give a head_dim "
                       f"divisible by 4 (2D rotary)")
    if v.out_hidden_size != t.hidden_size:
      raise ValueError(f"vision.out_hidden_size {v.out_hidden_size} must equal text.hidden_size {t.hidden_size}")

  @property
  def compute_dtype(self):
    return as_jnp_dtype(self.dtype)

  @property
  def weight_dtype(self):
    return as_jnp_dtype(self.param_dtype)

  def replace(self, **kwargs) -> Qwen2VLConfig:
    return dataclasses.replace(self, **kwargs)

  # --- transformers interop ---------------------------------------------------------------------------------

  @classmethod
  def from_hf(cls, hf: Any, *, dtype: str = "float32", param_dtype: str = "float32") -> Qwen2VLConfig:
    """From a transformers `Qwen2VLConfig` (or its `to_dict()`)."""
    d = hf if isinstance(hf, dict) else hf.to_dict()
    _check_architecture(d, "the given config")
    tc, vc = d["text_config"], d["vision_config"]
    rope = tc.get("rope_parameters") or tc.get("rope_scaling") or {}
    eos = tc.get("eos_token_id", d.get("eos_token_id"))
    eos = tuple(eos) if isinstance(eos, (list, tuple)) else ((eos,) if eos is not None else ())
    pad = tc.get("pad_token_id", d.get("pad_token_id"))
    bos = tc.get("bos_token_id", d.get("bos_token_id"))
    if pad is None:  # Qwen checkpoints leave pad unset and pad with <|endoftext|>, which is their bos id
      pad = bos if bos is not None else (eos[-1] if eos else 0)
    return cls(
        vision=VisionConfig(
            depth=vc["depth"], embed_dim=vc["embed_dim"], num_heads=vc["num_heads"],
            mlp_ratio=int(vc["mlp_ratio"]), in_channels=vc["in_channels"], patch_size=vc["patch_size"],
            temporal_patch_size=vc["temporal_patch_size"], spatial_merge_size=vc["spatial_merge_size"],
            out_hidden_size=vc["hidden_size"],
            rope_theta=float((vc.get("rope_parameters") or {}).get("rope_theta", 10000.0))),
        text=TextConfig(
            vocab_size=tc["vocab_size"], hidden_size=tc["hidden_size"], intermediate_size=tc["intermediate_size"],
            num_layers=tc["num_hidden_layers"], num_heads=tc["num_attention_heads"],
            num_kv_heads=tc.get("num_key_value_heads") or tc["num_attention_heads"],
            rms_norm_eps=tc["rms_norm_eps"],
            rope_theta=float(rope.get("rope_theta", tc.get("rope_theta", 1000000.0))),
            mrope_section=tuple(rope.get("mrope_section", (16, 24, 24))),
            max_position_embeddings=tc.get("max_position_embeddings", 32768)),
        image_token_id=d["image_token_id"], video_token_id=d["video_token_id"],
        vision_start_token_id=d["vision_start_token_id"], vision_end_token_id=d["vision_end_token_id"],
        eos_token_ids=eos, pad_token_id=pad, bos_token_id=bos,
        tie_word_embeddings=bool(d.get("tie_word_embeddings", tc.get("tie_word_embeddings", False))),
        dtype=dtype, param_dtype=param_dtype)

  def to_hf(self):
    """A transformers `Qwen2VLConfig` describing the same architecture (fp32 torch dtype)."""
    from transformers import Qwen2VLConfig as HFQwen2VLConfig  # lazy: torch-side import only when needed

    t, v = self.text, self.vision
    return HFQwen2VLConfig(
        text_config=dict(
            vocab_size=t.vocab_size, hidden_size=t.hidden_size, intermediate_size=t.intermediate_size,
            num_hidden_layers=t.num_layers, num_attention_heads=t.num_heads, num_key_value_heads=t.num_kv_heads,
            rms_norm_eps=t.rms_norm_eps, max_position_embeddings=t.max_position_embeddings,
            rope_parameters=dict(rope_type="default", rope_theta=t.rope_theta, mrope_section=list(t.mrope_section)),
            bos_token_id=self.bos_token_id, eos_token_id=list(self.eos_token_ids), pad_token_id=self.pad_token_id,
            tie_word_embeddings=self.tie_word_embeddings),
        vision_config=dict(
            depth=v.depth, embed_dim=v.embed_dim, hidden_size=v.out_hidden_size, num_heads=v.num_heads,
            mlp_ratio=v.mlp_ratio, in_channels=v.in_channels, patch_size=v.patch_size,
            temporal_patch_size=v.temporal_patch_size, spatial_merge_size=v.spatial_merge_size,
            rope_parameters=dict(rope_type="axial", rope_theta=v.rope_theta)),
        image_token_id=self.image_token_id, video_token_id=self.video_token_id,
        vision_start_token_id=self.vision_start_token_id, vision_end_token_id=self.vision_end_token_id,
        tie_word_embeddings=self.tie_word_embeddings)

  @classmethod
  def from_pretrained_dir(cls, path: str, *, dtype: str = "float32", param_dtype: str = "float32") -> Qwen2VLConfig:
    """Reads `path/config.json` (plain JSON, no network, no remote code)."""
    cfg_path = os.path.join(path, "config.json")
    if not os.path.isfile(cfg_path):
      raise FileNotFoundError(f"{cfg_path}: no config.json in checkpoint directory {path!r}")
    with open(cfg_path) as f:
      d = json.load(f)
    _check_architecture(d, cfg_path)
    # Normalise through transformers so defaults omitted from the file (and old `rope_scaling`) resolve as in HF.
    from transformers import Qwen2VLConfig as HFQwen2VLConfig
    cfg = cls.from_hf(HFQwen2VLConfig(**{k: v for k, v in d.items() if k != "model_type"}),
                      dtype=dtype, param_dtype=param_dtype)
    # Hub checkpoints keep the full stop list ([<|im_end|>, <|endoftext|>]) and the pad id in generation_config.json.
    gen_path = os.path.join(path, "generation_config.json")
    if os.path.isfile(gen_path):
      with open(gen_path) as f:
        gen = json.load(f)
      eos = gen.get("eos_token_id")
      if eos is not None:
        cfg = cfg.replace(eos_token_ids=tuple(eos) if isinstance(eos, list) else (eos,))
      if gen.get("pad_token_id") is not None:
        cfg = cfg.replace(pad_token_id=gen["pad_token_id"])
    return cfg


def _check_architecture(d: dict, where: str) -> None:
  model_type = d.get("model_type")
  archs = d.get("architectures") or []
  if model_type != "qwen2_vl" or any(a != "Qwen2VLForConditionalGeneration" for a in archs):
    raise ValueError(f"{where}: expected a Qwen2-VL config (model_type 'qwen2_vl', architecture "
                     f"'Qwen2VLForConditionalGeneration'), got model_type={model_type!r}, architectures={archs!r}")


def qwen2vl_2b(**kwargs) -> Qwen2VLConfig:
  """Qwen2-VL-2B(-Instruct): 675M ViT + 1.5B Qwen2 decoder, tied embeddings."""
  return Qwen2VLConfig(
      vision=VisionConfig(out_hidden_size=1536),
      text=TextConfig(vocab_size=151936, hidden_size=1536, intermediate_size=8960, num_layers=28, num_heads=12,
                      num_kv_heads=2, rms_norm_eps=1e-6, rope_theta=1000000.0),
      tie_word_embeddings=True, **kwargs)


def qwen2vl_7b(**kwargs) -> Qwen2VLConfig:
  """Qwen2-VL-7B(-Instruct): same ViT, 7B Qwen2 decoder, untied LM head."""
  return Qwen2VLConfig(
      vision=VisionConfig(out_hidden_size=3584),
      text=TextConfig(vocab_size=152064, hidden_size=3584, intermediate_size=18944, num_layers=28, num_heads=28,
                      num_kv_heads=4, rms_norm_eps=1e-6, rope_theta=1000000.0),
      tie_word_embeddings=False, **kwargs)


def tiny(vocab_size: int, *, image_token_id: int, video_token_id: int, vision_start_token_id: int,
         vision_end_token_id: int, eos_token_ids: tuple[int, ...], pad_token_id: int, bos_token_id: int | None = None,
         num_layers: int = 2, tie_word_embeddings: bool = True, rope_theta: float = 10000.0,
         mrope_section: tuple[int, ...] = (4, 6, 6), **kwargs) -> Qwen2VLConfig:
  """Same architecture at CPU-trainable size: ViT depth 2 x 64 wide, decoder hidden 128 (4 heads of 32, 2 KV)."""
  return Qwen2VLConfig(
      vision=VisionConfig(depth=2, embed_dim=64, num_heads=4, out_hidden_size=128),
      text=TextConfig(vocab_size=vocab_size, hidden_size=128, intermediate_size=256, num_layers=num_layers,
                      num_heads=4, num_kv_heads=2, rope_theta=rope_theta, mrope_section=tuple(mrope_section),
                      max_position_embeddings=4096),
      image_token_id=image_token_id, video_token_id=video_token_id, vision_start_token_id=vision_start_token_id,
      vision_end_token_id=vision_end_token_id, eos_token_ids=tuple(eos_token_ids), pad_token_id=pad_token_id,
      bos_token_id=bos_token_id, tie_word_embeddings=tie_word_embeddings, **kwargs)
