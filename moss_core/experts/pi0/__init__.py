"""pi0's Gemma action expert as a moss mixture [VLM prefix, action expert] (+ MoSS streams).

config      GemmaConfig, PI0Config and the "small" / "full" sizes
blocks      Gemma decoder blocks as mixture members (RMSNorm, RoPE, gated GELU)
modeling    the expert PI0, its prefix / action members and its mirrored physical stream member
conversion  reading / writing LeRobot pi0 safetensors checkpoints (configs and state dicts)
"""

from moss_core.experts.pi0.config import PI0Config
from moss_core.experts.pi0.modeling import PI0

__all__ = ["PI0", "PI0Config"]
