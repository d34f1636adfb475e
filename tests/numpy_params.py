"""Random model parameters drawn with numpy at a param table's shapes and inits (imported by the tests, not
collected). The models' own initialisers draw each tensor with jax.random, which on a CPU compiles one small
program per distinct shape (~0.5-1 s each, 15-20 per model); tests whose checks hold for any weights draw
them here instead: the same distributions (the table's normal / uniform scale, zeros, ones, zeroed rows),
no compilation."""
from __future__ import annotations

import numpy as np

from imaginejax.models import param_table as PT


def table_params(table, seed: int) -> dict:
    """The params pytree of ``table`` (a model's ``param_table(config)``), float32 numpy leaves."""
    rng = np.random.default_rng(seed)

    def leaf(row):   # the table's init (param_table.draw_tensor) with numpy's samplers
        return PT.draw_tensor(row, rng.standard_normal, lambda shape, low, high: rng.uniform(low, high, shape),
                              np, np.float32)

    PT.check_table(table)
    return PT.build_tree(table, leaf)


def duet_params(config, seed: int) -> dict:
    from imaginejax.models import duet
    return table_params(duet.param_table(config), seed)


def hamt_agent_params(config, seed: int) -> dict:
    """A HAMT agent's one tree (hamt_task.init_params' layout): the VLN-BERT + 'critic'."""
    from imaginejax.agents import hamt_agent as H
    from imaginejax.models import hamt
    return H.agent_params(table_params(hamt.param_table(config), seed),
                          table_params(hamt.critic_param_table(config), seed + 1))
