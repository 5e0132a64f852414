"""Controllers that see only observations: no control, fixed rate, PI (and, with extras, PPO)."""

from perimeter_dual.controllers.basic import FixedRate, NoControl, PIController, PIGains, pi_gains_from_mfd

__all__ = ["FixedRate", "NoControl", "PIController", "PIGains", "pi_gains_from_mfd"]
