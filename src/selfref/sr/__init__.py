"""Self-Reference (SR): retrieve and attend to the agent's own past trajectories.

`memory` (reference memory + kNN), `query` (the PPO query module), `aggregate` (cross-attention
to a reference vector) and `module` (the glue the training loop and DDPG call). See docs/sr.md.
"""

from selfref.sr.aggregate import Aggregator
from selfref.sr.memory import ReferenceMemory
from selfref.sr.module import MODES, SelfReference, SRConfig
from selfref.sr.query import PPOConfig, QueryModule

__all__ = [
    "MODES",
    "Aggregator",
    "PPOConfig",
    "QueryModule",
    "ReferenceMemory",
    "SRConfig",
    "SelfReference",
]
