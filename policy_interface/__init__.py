"""What a policy author depends on: light (numpy and gymnasium only).

``PolicyBase``/``PolicyConfig`` match ``trifinger_rl_datasets``; a policy written for
that package runs unchanged.
"""

from .policy_base import ObservationType, PolicyBase, PolicyConfig

__all__ = ["ObservationType", "PolicyBase", "PolicyConfig"]
