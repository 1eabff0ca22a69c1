"""GR00T N1.5's flow-matching action head as a moss action expert.

config      GR00TConfig (sizes; field names map to the checkpoint's action_head_cfg)
blocks      the DiT: AdaLN blocks, cross-attention (local) and self-attention (joint) blocks
modeling    the expert GR00T_N15, its action member and its mirrored physical stream member
conversion  reading / writing the released safetensors checkpoints (configs and state dicts)
"""

from moss_core.experts.gr00t_n15.config import GR00TConfig
from moss_core.experts.gr00t_n15.modeling import GR00T_N15

__all__ = ["GR00TConfig", "GR00T_N15"]
