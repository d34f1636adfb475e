"""optim: the three-stage optax schedule of VLN-Imagine finetuning."""
from imaginejax.optim.three_stage import (
    BASE,
    GROUPS,
    IMAGINATION_MLP,
    IMAGINATION_TYPE_EMBEDDING,
    NEW_GROUPS,
    ThreeStageConfig,
    ThreeStageState,
    effective_learning_rates,
    group_labels,
    learning_rates_in_state,
    parameter_names,
    stage_at,
    stage_boundaries,
    three_stage_adamw,
)

__all__ = [
    "BASE",
    "GROUPS",
    "IMAGINATION_MLP",
    "IMAGINATION_TYPE_EMBEDDING",
    "NEW_GROUPS",
    "ThreeStageConfig",
    "ThreeStageState",
    "effective_learning_rates",
    "group_labels",
    "learning_rates_in_state",
    "parameter_names",
    "stage_at",
    "stage_boundaries",
    "three_stage_adamw",
]
