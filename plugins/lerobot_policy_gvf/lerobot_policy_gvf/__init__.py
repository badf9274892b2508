"""gvf's proposal and imitation models as LeRobot policy types: `lerobot-train --policy.type=gvf_imitation`.

LeRobot's scripts import this distribution at start (its name begins with lerobot_policy_). Importing gvf's model
registers its configs as the `gvf_proposal` and `gvf_imitation` choices of `PreTrainedConfig`; LeRobot then finds the
policy class and the processors beside the config (gvf/policies/proposal.py, by LeRobot's naming convention), and the
processor step `gvf_first_frame` is registered by importing gvf/policies/lerobot_processor.py. What LeRobot's sampler
cannot give these models, and so which settings are refused under lerobot-train, that module's docstring lists.

The trained policy (`--output_dir`) loads in gvf as one of its own: `gvf eval --method imitation --imitation DIR`.
"""

from gvf.policies import lerobot_processor, proposal  # noqa: F401  (imported to register)
from gvf.policies.proposal import ImitationConfig, ProposalConfig

__all__ = ["ImitationConfig", "ProposalConfig"]
