"""Typed configuration of the training app, registered as Hydra structured configs.

YAML files under `conf/` hold values only; the schema lives here, so a misspelt key or a wrong type is an error at
start-up rather than a silent default. The tree:

  phase      which phases run: sft | rft | dft (= sft, then rft initialised from it)
  model      backbone preset or local HF directory (`model.path`)
  data       where examples come from: the simulator-generated dataset (default) or a JSONL dataset directory
  task       pp | ar | cc | all
  prompt     ia | ib | id | mix (ia + ib, as the paper trains)
  lora       adapter rank / alpha / targets
  sft, rft   optimiser and schedule of each phase (paper values for real checkpoints; the tiny preset overrides them)
  vision_warmup  box-regression warm-up of the vision tower before SFT (tiny preset: from-scratch towers)
  box_readout    SFT's auxiliary box regression from the decoder's answer states (tiny preset: from-scratch decoders)
  rl         GRPO: group size, sampling, clipping, KL, loss aggregation, reward weights
  mesh       device mesh (data / fsdp / tensor), logical-axis sharding rules, multi-host start-up
             (schema: `endovla_jax.sharding.MeshConfig`)
"""

from __future__ import annotations

import dataclasses
from dataclasses import field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

from endovla_jax.sharding import MeshConfig


@dataclasses.dataclass
class ModelConfig:
  name: str = "tiny"                      # tiny | qwen2vl_2b | qwen2vl_7b | hf
  path: Optional[str] = None              # local HF checkpoint dir (config.json + *.safetensors + tokenizer files)
  dtype: str = "float32"                  # compute dtype
  param_dtype: str = "float32"            # storage dtype of base weights
  attention: str = "xla"                  # xla | cudnn (fused flash attention on NVIDIA GPUs, bf16 only)
  decode_kernels: str = "auto"            # auto | xla | pallas | pallas_attention: batch-1 decode step
                                          # (decode_kernels.py; auto = pallas_attention on a GPU for bf16/fp16)
  prefill_kernels: str = "xla"            # xla | mosaic: batched prefill's MLP GEMM + activation as one Mosaic GPU
                                          # kernel on Hopper (prefill_kernels.py; 2B batch 64 +3-5%, bf16 only)
  batched_decode_attention: str = "auto"  # auto | xla | pallas: decode steps of batch > 1 attend over the KV cache
                                          # with one Triton kernel a layer (decode_kernels.attend_rows; auto =
                                          # pallas on a GPU for bf16/fp16)
  # tiny preset only: where the random-initialised tiny checkpoint (weights + tokenizer) is built and cached
  tiny_seed: int = 0
  tiny_layers: int = 2                    # tiny preset only: decoder layers
  max_pixels: Optional[int] = None        # override of the image processor's max_pixels (None = checkpoint's)


def load_options(model: ModelConfig) -> dict:
  """What a run's `model:` section sets on a loaded checkpoint: `hf_io.load_pretrained`'s keyword arguments."""
  return dict(dtype=model.dtype, param_dtype=model.param_dtype, attention=model.attention,
              decode_kernels=model.decode_kernels, prefill_kernels=model.prefill_kernels,
              batched_decode_attention=model.batched_decode_attention)


@dataclasses.dataclass
class PromptRepeatsConfig:
  """Times each training example of a prompt type appears per epoch (1 each: the paper's mix). The tiny preset
  weights I_b, whose box digits need the most samples (conf/optim/tiny.yaml)."""
  ia: int = 1
  ib: int = 1
  id: int = 1


@dataclasses.dataclass
class DataConfig:
  source: str = "sim"                     # sim | jsonl
  path: Optional[str] = None              # jsonl: dataset dir; sim: where to write (None = cache dir by config)
  cache_dir: str = "${oc.env:HOME}/.cache/endovla_jax/datasets"
  size: str = "default"                   # sim generator size preset: default (paper-like) | small
  seed: int = 0
  frame_size: int = 400
  skip_invalid: bool = False              # jsonl: count, report and skip bad rows instead of failing
  max_train_examples: Optional[int] = None
  max_eval_examples: Optional[int] = None
  draw_box: bool = False                  # train on frames with the GT box drawn (paper Table 1's Img_gt)
  cache_gb: float = 2.0                   # frames' patches kept in host memory after first use (0 = off)
  cache_tower_features: bool = False      # SFT with a frozen vision tower: its features per frame computed once
  augment: str = "none"                   # none | flips: also train on mirrored PP/AR frames (data/augment.py)
  prompt_repeats: PromptRepeatsConfig = field(default_factory=PromptRepeatsConfig)


@dataclasses.dataclass
class LoRASettings:
  rank: int = 16
  alpha: float = 32.0
  dropout: float = 0.0
  targets: str = r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)$"
  train_merger: bool = False


@dataclasses.dataclass
class OptimConfig:
  lr: float = 2e-4
  schedule: str = "linear"                # linear (decay to 0) | cosine | constant
  warmup_steps: int = 0
  weight_decay: float = 0.0
  b1: float = 0.9
  b2: float = 0.999
  grad_clip: float = 1.0
  batch_size: int = 2
  epochs: float = 1.0
  max_steps: Optional[int] = None         # overrides epochs when set
  trainable: str = "lora"                 # lora: adapters (+ merger by lora.train_merger) | full: every weight


@dataclasses.dataclass
class VisionWarmupConfig:
  """Box-regression warm-up of the vision tower before SFT (endovla_jax.train.grounding): for models trained from
  scratch (the tiny preset); real checkpoints arrive pretrained, so it is off by default."""
  steps: int = 0                          # 0 = off
  lr: float = 1e-3                        # AdamW, cosine decay
  batch_size: int = 8                     # distinct training frames per step
  weight_decay: float = 0.01
  freeze: bool = True                     # sft.trainable=full: keep the warmed-up tower (not the merger) fixed


@dataclasses.dataclass
class BoxReadoutConfig:
  """SFT's auxiliary box regression from the decoder's answer states (endovla_jax.train.grounding.ReadoutModel):
  for decoders trained from scratch (the tiny preset); off by default."""
  weight: float = 0.0                     # 0 = off; loss = answer cross-entropy + weight * box MSE (frame fractions)


@dataclasses.dataclass
class RewardWeightsConfig:
  iou: float = 1.0
  ma: float = 1.0
  format: float = 1.0


@dataclasses.dataclass
class RLConfig:
  group_size: int = 4
  temperature: float = 1.0
  top_p: float = 1.0
  top_k: int = 0
  max_new_tokens: int = 24
  beta: float = 0.04
  eps_low: float = 0.2
  eps_high: Optional[float] = None
  mu: int = 1                             # policy updates per rollout batch (old log-probs kept)
  aggregation: str = "grpo"               # grpo (sequence mean) | dapo (token mean) | dr_grpo (constant)
  advantage_scale: str = "group"          # group (std of the group) | batch | none (Dr.GRPO)
  init_mode: str = "continue"             # dft: continue the SFT adapters | merge them into the base, new adapters
  constrained: bool = False               # grammar-constrained rollouts (format reward then always 1)
  weights: RewardWeightsConfig = field(default_factory=RewardWeightsConfig)


@dataclasses.dataclass
class TrainConfig:
  phase: str = MISSING                    # set with +phase=sft|rft|dft
  task: str = "pp"
  prompt: str = "mix"
  seed: int = 0
  resume: bool = False
  init_from: Optional[str] = None         # rft: a finished sft run directory
  log_every: int = 10
  checkpoint_every: int = 200
  keep_checkpoints: int = 2
  eval_at_end: bool = True
  eval_batch_size: int = 32
  progress: bool = True
  paper_wording: bool = True
  target_names: dict[str, str] = field(
      default_factory=lambda: {"pp": "sphere polyp", "ar": "abnormal region", "cc": "black circular marker"})
  model: ModelConfig = field(default_factory=ModelConfig)
  data: DataConfig = field(default_factory=DataConfig)
  lora: LoRASettings = field(default_factory=LoRASettings)
  sft: OptimConfig = field(default_factory=OptimConfig)
  vision_warmup: VisionWarmupConfig = field(default_factory=VisionWarmupConfig)
  box_readout: BoxReadoutConfig = field(default_factory=BoxReadoutConfig)
  rft: OptimConfig = field(default_factory=lambda: OptimConfig(lr=1e-5, batch_size=4))
  rl: RLConfig = field(default_factory=RLConfig)
  mesh: MeshConfig = field(default_factory=MeshConfig)


def register() -> None:
  cs = ConfigStore.instance()
  cs.store(name="train_schema", node=TrainConfig)


def to_dataclass(cfg: Any) -> TrainConfig:
  """A resolved OmegaConf node -> the plain dataclass tree (for code that should not see OmegaConf)."""
  from omegaconf import OmegaConf
  obj = OmegaConf.to_object(cfg)
  if not isinstance(obj, TrainConfig):
    raise TypeError(f"expected a TrainConfig node, got {type(obj).__name__}")
  return obj
