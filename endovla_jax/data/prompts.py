"""The paper's instruction prompts (appendix B) and answer texts.

Three prompt types:
  ia: action only                     -> "[1,-1]"
  ib: bounding box and action         -> "[x, y, w, h][1,-1]"   (x, y = top-left corner, pixels of the frame)
  id: direction words and action      -> "lower right[1,-1]"

The I_b wording in the paper says "left lower start point"; the paper's architecture section (and this project)
defines (x, y) as the top-left corner. We keep the paper's wording verbatim by default (`paper_wording=True`)
because a model is trained against that exact text; `paper_wording=False` says "top-left".
"""

from __future__ import annotations

from typing import Sequence

PROMPT_TYPES = ("ia", "ib", "id")
TASKS = ("pp", "ar", "cc")
DEFAULT_TARGET_NAMES = {"pp": "sphere polyp", "ar": "abnormal region", "cc": "black circular marker"}
# General-scene tasks (paper Table 4, zero-shot): the prompt names the current target of the sequence, in order.
GENERAL_TARGET_NAMES: dict[str, tuple[str, ...]] = {
    "corl": ("letter C", "letter O", "letter R", "letter L", "star icon"),
    "fruit": ("watermelon", "red apple", "pear", "banana"),
    "hole": ("hole",),
}

# Action vectors (a1, a2): a1 = +1 right / -1 left, a2 = +1 up / -1 down; (0, 0) = stop / target in focus region.
ACTIONS: tuple[tuple[int, int], ...] = ((1, 1), (-1, 1), (-1, -1), (1, -1), (0, 0))
ACTION_NAMES = {(1, 1): "upper right", (-1, 1): "upper left", (-1, -1): "lower left", (1, -1): "lower right",
                (0, 0): "center"}
ACTION_INDEX = {a: i for i, a in enumerate(ACTIONS)}

_MAPPING = ("If the target is at lower left, output [-1,-1]; upper right, [1,1]; lower right, [1,-1]; "
            "upper left, [-1,1]; at center, [0,0].")
_MAPPING_WORDS = ('If the target is at lower left, output "lower left[-1,-1]"; upper right, "upper right[1,1]"; '
                  'lower right, "lower right[1,-1]"; upper left, "upper left[-1,1]"; at center, "center[0,0]".')


def prompt_text(prompt_type: str, target_name: str, *, paper_wording: bool = True) -> str:
  """The instruction text that follows the image (the `<image>` prefix is the chat template's image slot)."""
  if prompt_type == "ia":
    return (f"I want you to act as a direction leader. Please find the target that is a {target_name} in the "
            f"image. {_MAPPING} Output action only.")
  if prompt_type == "ib":
    corner = "left lower" if paper_wording else "top-left"
    return (f"I want you to act as a expert for object detection and direction leader. Please find the target "
            f"that is a {target_name} in the image. To determine the bounding box of target, define its {corner} "
            f"start point as (x,y), the width is w, the height is h. {_MAPPING} Output bounding box and action.")
  if prompt_type == "id":
    return (f"I want you to act as a expert for direction leader. Please find the target that is a {target_name} "
            f"in the image. {_MAPPING_WORDS} Output direction and action.")
  raise ValueError(f"unknown prompt type {prompt_type!r}; expected one of {PROMPT_TYPES}")


def format_action(action: Sequence[int]) -> str:
  a1, a2 = (int(v) for v in action)
  if (a1, a2) not in ACTION_INDEX:
    raise ValueError(f"action {list(action)} is not one of {[list(a) for a in ACTIONS]}")
  return f"[{a1},{a2}]"


def format_bbox(bbox: Sequence[float]) -> str:
  x, y, w, h = (int(round(float(v))) for v in bbox)
  return f"[{x}, {y}, {w}, {h}]"


def answer_text(prompt_type: str, action: Sequence[int], bbox: Sequence[float] | None = None) -> str:
  """The target completion for a labelled frame."""
  if prompt_type == "ia":
    return format_action(action)
  if prompt_type == "ib":
    if bbox is None:
      raise ValueError("prompt type 'ib' needs a bbox")
    return format_bbox(bbox) + format_action(action)
  if prompt_type == "id":
    return ACTION_NAMES[tuple(int(v) for v in action)] + format_action(action)
  raise ValueError(f"unknown prompt type {prompt_type!r}; expected one of {PROMPT_TYPES}")
