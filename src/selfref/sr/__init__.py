"""Self-Reference (SR): retrieve and attend to the agent's own past trajectories.

`memory` (reference memory + kNN), `query` (the PPO query module), `aggregate` (cross-attention
to a reference vector), `module` (the glue the training loop and DDPG call) and `agent` (an agent
with SR as its networks' extra input). See docs/sr.md.
"""

from selfref.sr.agent import make_agent, self_reference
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
    "make_agent",
    "self_reference",
]
