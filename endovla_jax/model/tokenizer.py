"""The `tiny` preset's tokenizer: a small byte-level BPE with Qwen2-VL's pipeline and special tokens.

Same pipeline as Qwen2's tokenizer (NFC normaliser, Qwen's split regex -- which isolates every digit, so numbers
are one token per digit -- then byte-level BPE and a byte-level decoder), trained with `tokenizers` on the
project's own texts (every prompt type x target name of `endovla_jax.data.prompts`, the answers, the chat
scaffolding) plus a generic English word list, so any text still tokenizes (byte fallback through the 256 byte
symbols) and round-trips exactly. Qwen2-VL's 14 special tokens follow the BPE vocab, in Qwen's order
(`<|endoftext|>` first), like Qwen's ids at the end of its vocab. The Qwen2-VL chat template is set on it.

`save_tiny_tokenizer(path)` writes tokenizer.json, tokenizer_config.json and special_tokens_map.json in Qwen's
layout (tokenizer_class Qwen2Tokenizer), so `AutoTokenizer.from_pretrained(path)` loads it like a real
checkpoint's; `save_tiny_processor(path)` adds a preprocessor_config.json with a smaller `max_pixels` (224*224: a
400x400 frame -> 224x224 -> 64 visual tokens instead of 196). Labels stay in original frame pixels either way.
Building is deterministic: the same files every time.
"""

from __future__ import annotations

import json
import os

from tokenizers import AddedToken, Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers

from endovla_jax.data import prompts
from endovla_jax.model.processor import DEFAULT_SYSTEM_PROMPT, QWEN2_VL_CHAT_TEMPLATE, ImageProcessorConfig

# Qwen2's pre-tokenizer split (transformers' Qwen2Tokenizer): `\p{N}` alone makes each digit its own piece.
QWEN2_SPLIT_REGEX = (r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|"
                     r"\s*[\r\n]+|\s+(?!\S)|\s+")
# Qwen2-VL's added tokens in id order (151643 ... 151656 in the real vocab).
QWEN2_VL_SPECIAL_TOKENS = (
    "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>", "<|box_start|>",
    "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>", "<|vision_end|>", "<|vision_pad|>",
    "<|image_pad|>", "<|video_pad|>")
# Embedding rows for the tiny model: >= len(tokenizer) (894: BPE symbols + the 14 special tokens), padded
# like Qwen's 151936 >= 151657. The BPE trainer stops earlier when the corpus has no more merges.
TINY_VOCAB_SIZE = 1024
TINY_IMAGE_CONFIG = ImageProcessorConfig(max_pixels=224 * 224)

_GENERIC_TEXT = """
the a an and or but if then else of to in on at by for with from into onto over under above below left right
up down upper lower top bottom center centre middle front back side near far inside outside between around
is are was were be been being have has had do does did will would can could should may might must shall not no
yes it its this that these those there here what which who whom whose where when why how all any each every
some many much more most less least few one two three four five six seven eight nine ten zero first second next
last new old big small large little long short high low good bad same other only also very just so than too
you your we our they their he she his her i me my us them him image picture photo frame video camera view scene
object target region area box bounding point start end width height size position location direction move
moving turn rotate bend bending step action output input answer question find detect locate track follow please
want act as expert leader define determine return give show tell describe explain look see watch keep stop go
polyp lesion marker tissue mucosa stomach colon lumen wall endoscope endoscopic robot robotic surgeon surgery
tip instrument circle circular ring sphere spherical black white red pink dark light bright color colour round
abnormal normal region patch shape edge corner pixel pixels coordinate coordinates x y w h
. , ; : ! ? ' " ( ) [ ] { } < > / \\ | - _ + = * & % $ # @ ~ ` ^
Hello, world! What is in this image? The answer is: [0, 0, 0, 0][0,0]. It's 12:30 - ok?
"""


def _training_corpus() -> list[str]:
  """Deterministic texts the BPE is trained on (order fixed)."""
  texts = ["system", "user", "assistant", DEFAULT_SYSTEM_PROMPT, _GENERIC_TEXT]
  for prompt_type in prompts.PROMPT_TYPES:
    for target in prompts.DEFAULT_TARGET_NAMES.values():
      for paper_wording in (True, False):
        texts.append(prompts.prompt_text(prompt_type, target, paper_wording=paper_wording))
  for action in prompts.ACTIONS:
    for prompt_type, bbox in (("ia", None), ("id", None), ("ib", (123, 45, 67, 89)), ("ib", (0, 399, 10, 1))):
      texts.append(prompts.answer_text(prompt_type, action, bbox))
  return texts


def build_tiny_tokenizer_object() -> Tokenizer:
  """The raw `tokenizers.Tokenizer` (BPE trained on `_training_corpus`, Qwen special tokens appended)."""
  tok = Tokenizer(models.BPE(unk_token=None, fuse_unk=False, byte_fallback=False))
  tok.normalizer = normalizers.NFC()
  tok.pre_tokenizer = pre_tokenizers.Sequence([
      pre_tokenizers.Split(Regex(QWEN2_SPLIT_REGEX), behavior="isolated", invert=False),
      pre_tokenizers.ByteLevel(add_prefix_space=False, trim_offsets=False, use_regex=False),
  ])
  tok.decoder = decoders.ByteLevel(add_prefix_space=False, trim_offsets=False, use_regex=False)
  trainer = trainers.BpeTrainer(
      vocab_size=TINY_VOCAB_SIZE - len(QWEN2_VL_SPECIAL_TOKENS), min_frequency=1, show_progress=False,
      initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), special_tokens=[])
  tok.train_from_iterator(_training_corpus(), trainer=trainer)
  tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in QWEN2_VL_SPECIAL_TOKENS])
  return tok


def _tokenizer_config(tok: Tokenizer) -> dict:
  """tokenizer_config.json in the layout of Qwen2-VL-Instruct's."""
  added = {str(tok.token_to_id(t)): {"content": t, "lstrip": False, "normalized": False, "rstrip": False,
                                     "single_word": False, "special": True} for t in QWEN2_VL_SPECIAL_TOKENS}
  return {
      "tokenizer_class": "Qwen2Tokenizer", "added_tokens_decoder": added,
      "additional_special_tokens": [t for t in QWEN2_VL_SPECIAL_TOKENS[1:]],
      "bos_token": None, "eos_token": "<|im_end|>", "pad_token": "<|endoftext|>", "unk_token": None,
      "chat_template": QWEN2_VL_CHAT_TEMPLATE, "clean_up_tokenization_spaces": False, "errors": "replace",
      "model_max_length": 32768, "split_special_tokens": False, "add_prefix_space": False,
  }


def _write_json(path: str, obj: dict) -> None:
  with open(path, "w") as f:
    json.dump(obj, f, indent=2, ensure_ascii=False, sort_keys=True)
    f.write("\n")


def save_tiny_tokenizer(path: str | os.PathLike) -> None:
  """Writes tokenizer.json, tokenizer_config.json and special_tokens_map.json to `path`."""
  path = os.fspath(path)
  os.makedirs(path, exist_ok=True)
  tok = build_tiny_tokenizer_object()
  with open(os.path.join(path, "tokenizer.json"), "w") as f:
    f.write(tok.to_str(pretty=True))
  config = _tokenizer_config(tok)
  _write_json(os.path.join(path, "tokenizer_config.json"), config)
  _write_json(os.path.join(path, "special_tokens_map.json"),
              {k: config[k] for k in ("additional_special_tokens", "eos_token", "pad_token")})


def save_tiny_processor(path: str | os.PathLike, image_config: ImageProcessorConfig = TINY_IMAGE_CONFIG) -> None:
  """The tiny checkpoint's processor files: the tokenizer's plus preprocessor_config.json."""
  save_tiny_tokenizer(path)
  image_config.save(path)


def build_tiny_tokenizer():
  """The tiny tokenizer as a transformers tokenizer (what `AutoTokenizer` returns for `save_tiny_tokenizer`'s
  files: same vocab, ids, special tokens and chat template)."""
  from transformers import PreTrainedTokenizerFast  # deferred: transformers is slow to import
  tok = build_tiny_tokenizer_object()
  config = _tokenizer_config(tok)
  return PreTrainedTokenizerFast(
      tokenizer_object=tok, eos_token=config["eos_token"], pad_token=config["pad_token"],
      additional_special_tokens=config["additional_special_tokens"], chat_template=config["chat_template"],
      clean_up_tokenization_spaces=False, model_max_length=config["model_max_length"])


__all__ = ["QWEN2_SPLIT_REGEX", "QWEN2_VL_SPECIAL_TOKENS", "TINY_IMAGE_CONFIG", "TINY_VOCAB_SIZE",
           "build_tiny_tokenizer", "build_tiny_tokenizer_object", "save_tiny_processor", "save_tiny_tokenizer"]
