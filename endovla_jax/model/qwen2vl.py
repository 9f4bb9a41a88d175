"""Qwen2-VL (`Qwen2VLForConditionalGeneration`) in Flax NNX.

Module tree (names mirror transformers, so `hf_io` maps checkpoints one to one):
  visual           VisionTower: patch_embed, blocks[i].{norm1, attn.{qkv, proj}, norm2, mlp.{fc1, fc2}},
                   merger.{ln_q, mlp_0, mlp_2}
  language_model   TextModel: embed_tokens, layers[i].{input_layernorm, self_attn.{q,k,v,o}_proj,
                   post_attention_layernorm, mlp.{gate,up,down}_proj}, norm
  lm_head          Linear (absent when tie_word_embeddings: logits use embed_tokens)

A batch, as the processor builds it on the host (everything shape-dependent precomputed, so the jitted model
takes arrays only and retraces only when shapes change):
  input_ids_bt        int32 (B, T)   text with `<|image_pad|>` (image_token_id) runs, one token per merged patch
  attention_mask_bt   int32 (B, T)   1 = real token, 0 = padding (left or right)
  position_ids_3bt    int32 (3, B, T) M-RoPE ids from `rope.get_rope_index` (also gives rope_deltas (B,))
  pixel_values_np     float (N, 1176) patches of every image in the batch, in image order (row-major over the
                                      flattened batch, as the image tokens appear)
  image_pos_hw_n2     int32 (N, 2)   per-patch 2D rotary ids     } from `rope.vision_patch_inputs(grid_thw)`;
  image_segment_n     int32 (N,)     per-patch image id, -1 = pad } padding patches allow bucketing N
  (or, for I images of one size, the stacked layout (I, P, 1176) / (I, P, 2) / (I, P): per-image attention,
  no N x N mask; `image_inputs(grid_thw, stacked=True)`; the usual case of 400x400 endoscope frames)
Padding patches must come in whole 2x2 merge windows after the real ones: their merged tokens are simply never
gathered. The image features are scattered into the token embeddings by a cumulative-sum index over the
image-token mask (no boolean indexing), so the number of image tokens in `input_ids_bt` must equal the number of
real merged patches (checked when called eagerly).

Entry points:
  model(input_ids_bt, attention_mask_bt, pixel_values_np=None, image_pos_hw_n2=None, image_segment_n=None,
        position_ids_3bt=None, kv_cache=None, cache_index=None)
      -> logits_btv, or (logits_btv, kv_cache) when a cache is given
  model.encode_images(pixel_values_np, image_pos_hw_n2, image_segment_n) -> image_embeds_md  (M = N / 4)
  model.embed(input_ids_bt, image_embeds_md=None)                          -> inputs_embeds_btd
  model.decode(inputs_embeds_btd, attention_mask_bt, position_ids_3bt, kv_cache=None, cache_index=None)
      -> (hidden_btd after the final norm, kv_cache or None)
  model.hidden_states(...same arguments as __call__...) -> (hidden_btd, kv_cache or None)
  (both also take `vision_features_np`, the tower's `visual.features` of the patches, in place of the pixels:
  training with a frozen tower computes those once per frame)
  model.logits(hidden_btd) -> logits_btv  (apply to a slice of hidden states for a memory-light loss)
KV cache: `text.init_cache(cfg.text, B, S_max, dtype=..., rope_delta_b=rope_deltas)`; prefill at cache_index 0
with the prompt's position ids, then decode steps with `position_ids_3bt=None`: positions are computed on
device as (valid tokens so far in the row) + rope_delta, as transformers does during generation. Without
images and without a cache, `position_ids_3bt=None` gives the running index over unpadded tokens.
Compute dtype `cfg.dtype` (e.g. bfloat16) with parameters stored in `cfg.param_dtype` (e.g. float32); softmax
and norms run in fp32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from endovla_jax.model.config import Qwen2VLConfig
from endovla_jax.model.layers import Linear
from endovla_jax.model.rope import stacked_vision_patch_inputs, text_position_ids, vision_patch_inputs
from endovla_jax.model.text import KVCache, TextModel
from endovla_jax.model.vision import VisionTower
from endovla_jax.sharding import constrain

Array = jax.Array


class Qwen2VL(nnx.Module):

  def __init__(self, cfg: Qwen2VLConfig, *, rngs: nnx.Rngs):
    self.cfg = cfg
    dtype, param_dtype = cfg.compute_dtype, cfg.weight_dtype
    self.visual = VisionTower(cfg.vision, dtype=dtype, param_dtype=param_dtype, rngs=rngs, attention=cfg.attention,
                              kernels=cfg.prefill_kernels, qkv_form=cfg.vision_qkv)
    self.language_model = TextModel(cfg.text, dtype=dtype, param_dtype=param_dtype, rngs=rngs,
                                   attention=cfg.attention, single_row=cfg.single_row_matmul,
                                   decode_kernels=cfg.decode_kernels, sibling_projections=cfg.sibling_projections,
                                   prefill_kernels=cfg.prefill_kernels,
                                   batched_decode_attention=cfg.batched_decode_attention)
    self.lm_head = None if cfg.tie_word_embeddings else Linear(
        cfg.text.hidden_size, cfg.text.vocab_size, use_bias=False, dtype=dtype, param_dtype=param_dtype, rngs=rngs,
        single_row=cfg.single_row_matmul)

  def encode_images(self, pixel_values_np: Array, image_pos_hw_n2: Array, image_segment_n: Array) -> Array:
    """Patches (N, 1176) or (I, P, 1176) -> merged visual tokens (N / merge^2, D) in the compute dtype."""
    return self.visual(pixel_values_np, image_pos_hw_n2, image_segment_n).astype(self.cfg.compute_dtype)

  def embed(self, input_ids_bt: Array, image_embeds_md: Array | None = None) -> Array:
    """Token embeddings with the k-th image token (flattened batch order) replaced by image_embeds_md[k]."""
    x_btd = self.language_model.embed_tokens(input_ids_bt)
    if image_embeds_md is None:
      return x_btd
    is_image_bt = input_ids_bt == self.cfg.image_token_id
    if not isinstance(is_image_bt, jax.core.Tracer):
      n_tokens = int(is_image_bt.sum())
      n_real = image_embeds_md.shape[0]
      if n_tokens > n_real:
        raise ValueError(f"input_ids hold {n_tokens} image tokens but only {n_real} image features were given")
    index_bt = jnp.cumsum(is_image_bt.reshape(-1)).reshape(is_image_bt.shape) - 1
    # Under a sharding plan the (small) table of visual tokens is whole on every device, so that gathering it by
    # batch-split token indices gives batch-split rows (XLA cannot reshard a width-split gather efficiently).
    image_embeds_md = constrain(image_embeds_md, (None, None))
    gathered_btd = jnp.take(image_embeds_md, jnp.clip(index_bt, 0, image_embeds_md.shape[0] - 1), axis=0)
    return jnp.where(is_image_bt[..., None], gathered_btd.astype(x_btd.dtype), x_btd)

  def decode(self, inputs_embeds_btd: Array, attention_mask_bt: Array, position_ids_3bt: Array | None = None,
             kv_cache: KVCache | None = None, cache_index: Array | int | None = None, *, unpadded: bool = False,
             last_only: bool = False) -> tuple[Array, KVCache | None]:
    """The decoder on input embeddings -> (hidden states after the final norm, updated cache or None).
    `unpadded`: no padding and an empty cache, known on the host (`text.TextModel`: the causal-only form);
    `last_only`: the last token's hidden state only, (B, 1, D) (`text.TextModel`)."""
    if position_ids_3bt is None:
      offset_b = None if kv_cache is None else kv_cache.valid_bs.sum(axis=1) + kv_cache.rope_delta_b
      position_ids_3bt = text_position_ids(attention_mask_bt, offset_b)
    return self.language_model(inputs_embeds_btd, position_ids_3bt, attention_mask_bt, kv_cache, cache_index,
                               unpadded=unpadded, last_only=last_only)

  def logits(self, hidden_btd: Array) -> Array:
    """(..., D) -> (..., V); under a sharding plan split by rows (vocabulary by the `act_vocab` rule)."""
    if self.lm_head is None:
      logits = self.language_model.embed_tokens.attend(hidden_btd)
    else:
      logits = self.lm_head(hidden_btd)
    return constrain(logits, ("batch",) + ("length",) * (logits.ndim - 2) + ("act_vocab",))

  def output_rows(self, ids_a: Array) -> Array | None:
    """(A, D): the output projection's rows of the token ids `ids_a` (embedding rows when tied), for `logits_at`;
    None when the LM head carries an active LoRA adapter (only the full `logits` include it)."""
    if self.lm_head is None:
      table = self.language_model.embed_tokens
      return jnp.take(table.embedding[...], ids_a, axis=0).astype(table.dtype)
    if self.lm_head.lora is not None and self.lm_head.lora.enabled:
      return None
    return jnp.take(self.lm_head.kernel[...], ids_a, axis=1).T.astype(self.lm_head.dtype)

  def logits_at(self, hidden_btd: Array, rows_ad: Array) -> Array:
    """(..., D) -> (..., A): `logits` at the A token ids whose `output_rows` are rows_ad (an A-wide matrix product
    instead of the vocabulary-wide one: grammar-constrained decoding picks among those tokens only)."""
    return hidden_btd.astype(rows_ad.dtype) @ rows_ad.T

  def hidden_states(self, input_ids_bt: Array, attention_mask_bt: Array, pixel_values_np: Array | None = None,
                    image_pos_hw_n2: Array | None = None, image_segment_n: Array | None = None,
                    position_ids_3bt: Array | None = None, kv_cache: KVCache | None = None,
                    cache_index: Array | int | None = None, vision_features_np: Array | None = None
                    ) -> tuple[Array, KVCache | None]:
    """`vision_features_np` (instead of pixels): the tower's `features` of the batch's patches, precomputed while
    the tower is frozen (training), so only the merger runs here."""
    image_embeds_md = None
    if vision_features_np is not None:
      if position_ids_3bt is None:
        raise ValueError("with vision_features_np, pass position_ids_3bt (rope.get_rope_index)")
      image_embeds_md = self.visual.merger(vision_features_np).astype(self.cfg.compute_dtype)
    elif pixel_values_np is not None:
      if image_pos_hw_n2 is None or image_segment_n is None or position_ids_3bt is None:
        raise ValueError("with pixel_values, pass image_pos_hw_n2 and image_segment_n (rope.vision_patch_inputs) "
                         "and position_ids_3bt (rope.get_rope_index)")
      image_embeds_md = self.encode_images(pixel_values_np, image_pos_hw_n2, image_segment_n)
    x_btd = self.embed(input_ids_bt, image_embeds_md)
    return self.decode(x_btd, attention_mask_bt, position_ids_3bt, kv_cache, cache_index)

  def __call__(self, input_ids_bt: Array, attention_mask_bt: Array, pixel_values_np: Array | None = None,
               image_pos_hw_n2: Array | None = None, image_segment_n: Array | None = None,
               position_ids_3bt: Array | None = None, kv_cache: KVCache | None = None,
               cache_index: Array | int | None = None, vision_features_np: Array | None = None):
    hidden_btd, cache = self.hidden_states(input_ids_bt, attention_mask_bt, pixel_values_np, image_pos_hw_n2,
                                           image_segment_n, position_ids_3bt, kv_cache, cache_index,
                                           vision_features_np)
    logits_btv = self.logits(hidden_btd)
    return logits_btv if kv_cache is None else (logits_btv, cache)


def image_inputs(image_grid_thw: np.ndarray, spatial_merge_size: int = 2, num_patches: int | None = None,
                 stacked: bool = False) -> dict[str, np.ndarray]:
  """Host helper: the per-patch arrays of a batch's images, keyed as `Qwen2VL.__call__` arguments (packed
  layout, optionally padded to `num_patches`; or `stacked` for equal-size images, see `vision`)."""
  if stacked:
    pos, seg = stacked_vision_patch_inputs(image_grid_thw, spatial_merge_size)
  else:
    pos, seg = vision_patch_inputs(image_grid_thw, spatial_merge_size, num_patches)
  return {"image_pos_hw_n2": pos, "image_segment_n": seg}


def graph_def(cfg: Qwen2VLConfig) -> nnx.GraphDef:
  """The graph definition of a `Qwen2VL` for `cfg`, built without weights: merge it with the state of another
  model of the same shapes to run those weights under other static settings (attention, single-row matmul)."""
  return nnx.split(nnx.eval_shape(lambda: Qwen2VL(cfg, rngs=nnx.Rngs(0))))[0]


def random_model(cfg: Qwen2VLConfig, *, seed: int = 0, std: float = 0.02) -> Qwen2VL:
  """A `Qwen2VL` whose every parameter is drawn N(0, std) on the device, one jitted draw per distinct shape: the
  fast way to get real-shape weights for speed measurements (the module's own init, jitted, compiles for minutes
  at 2B; run eagerly it dispatches every initialiser op one by one). Norm weights are random too, so the outputs
  are meaningless: for benchmarks only."""
  graphdef, abstract = nnx.split(nnx.eval_shape(lambda: Qwen2VL(cfg, rngs=nnx.Rngs(0))))
  leaves, treedef = jax.tree.flatten(abstract)
  draw = jax.jit(lambda key, shape, dtype: std * jax.random.normal(key, shape, dtype), static_argnums=(1, 2))
  keys = jax.random.split(jax.random.key(seed), len(leaves))
  return nnx.merge(graphdef, jax.tree.unflatten(treedef, [draw(k, x.shape, x.dtype) for k, x in zip(keys, leaves)]))
