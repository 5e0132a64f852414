"""Controllers that see only observations: no control, fixed rate, PI, queue-balanced PI (and, with
extras, PPO)."""

from perimeter_dual.controllers.basic import FixedRate, NoControl, PIController, PIGains, pi_gains_from_mfd
from perimeter_dual.controllers.per_gate import QueueBalancedPI, balanced_split, gate_classes, split_class_rates

__all__ = [
    "FixedRate",
    "NoControl",
    "PIController",
    "PIGains",
    "QueueBalancedPI",
    "balanced_split",
    "gate_classes",
    "pi_gains_from_mfd",
    "split_class_rates",
]
