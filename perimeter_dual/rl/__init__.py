"""PPO perimeter control: the gymnasium env over any Plant, a batched macro VecEnv, training and the PPO controller.

Importing this package imports gymnasium, stable-baselines3 and torch (the ``rl`` extra) and
registers the ids ``perimeter_dual/Macro-v0`` and ``perimeter_dual/Micro-v0`` in gymnasium's
registry; nothing else happens at import. ``import perimeter_dual`` alone imports none of it.
"""

from perimeter_dual.rl.controller import PPOController
from perimeter_dual.rl.env import PerimeterEnv
from perimeter_dual.rl.figures import (
    PolicyShape,
    check_1d_shape,
    plot_learning_curves,
    plot_policy,
    policy_rates_veh_h,
)
from perimeter_dual.rl.plants import (
    MACRO_ENV_ID,
    MICRO_ENV_ID,
    batch_macro_plant_factory,
    make_macro_env,
    make_micro_env,
    plant_factory,
    register_envs,
    training_plants,
)
from perimeter_dual.rl.policy import PrivilegedCriticPolicy
from perimeter_dual.rl.policy_io import ObservationNormaliser, PolicyMetadata, read_metadata, save_policy
from perimeter_dual.rl.spaces import (
    CRITIC_FEATURES,
    STATE_DESIGNS,
    ObservationScales,
    action_to_rate_veh_h,
    critic_features,
    policy_input,
    rate_to_action,
    reward_from_completed,
    state_dimension,
    state_vector,
)
from perimeter_dual.rl.state_designs import StateDesign, StudyState, state_design
from perimeter_dual.rl.training import (
    DEFAULT_RECIPE,
    DEFAULT_TRAINING_SEEDS,
    MESO_FINE_TUNING,
    MICRO_FINE_TUNING,
    STUDY_RECIPE,
    Recipe,
    TrainConfig,
    TrainConfigError,
    Trainer,
    TrainResult,
    batch_tts_h,
    fine_tune,
    train,
)
from perimeter_dual.rl.vec_env import BatchPlant, BatchPlantVecEnv

register_envs()

__all__ = [
    "CRITIC_FEATURES",
    "DEFAULT_RECIPE",
    "DEFAULT_TRAINING_SEEDS",
    "MACRO_ENV_ID",
    "MESO_FINE_TUNING",
    "MICRO_ENV_ID",
    "MICRO_FINE_TUNING",
    "STATE_DESIGNS",
    "STUDY_RECIPE",
    "BatchPlant",
    "BatchPlantVecEnv",
    "ObservationNormaliser",
    "ObservationScales",
    "PPOController",
    "PerimeterEnv",
    "PolicyMetadata",
    "PolicyShape",
    "PrivilegedCriticPolicy",
    "Recipe",
    "StateDesign",
    "StudyState",
    "TrainConfig",
    "TrainConfigError",
    "TrainResult",
    "Trainer",
    "action_to_rate_veh_h",
    "batch_macro_plant_factory",
    "batch_tts_h",
    "check_1d_shape",
    "critic_features",
    "fine_tune",
    "make_macro_env",
    "make_micro_env",
    "plant_factory",
    "plot_learning_curves",
    "plot_policy",
    "policy_input",
    "policy_rates_veh_h",
    "rate_to_action",
    "read_metadata",
    "register_envs",
    "reward_from_completed",
    "save_policy",
    "state_design",
    "state_dimension",
    "state_vector",
    "train",
    "training_plants",
]
