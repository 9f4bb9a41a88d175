"""EndoVLA in JAX: a Qwen2-VL + LoRA vision-language-action policy for robotic endoscope tracking."""

__version__ = "0.1.0"
