"""The DUET-Imagine agent as one compiled program (API skeleton: bodies follow in the next commits).

Public API (stable; the train loop codes against it):

  AgentConfig                 frozen dataclass: max_action_len, ml_weight, cosine_weight, feat_dropout,
                              expert, n_max (GraphMap node slots), alignment loss options, null_imaginations
  AgentEnv(world, view_feats) the device-resident world (environment.WorldArrays) + (R, 36, D) view features
  rollout(params, batch, rng, *, env, model_config, agent_config, mode, train=None, train_ml=None)
        -> RolloutOutput      mode: 'teacher' | 'argmax' | 'sample'
  dagger_loss(params, batch, rng, *, env, model_config, agent_config, sample_batch=None)
        -> (scalar loss, metrics dict)   teacher rollout (ml_weight) + sampled rollout (1.0)
  trajectories(output, world, batch_meta) -> per item list of viewpoint segments (host)
  predictions(output, world, batch_meta) -> [{'instr_id', 'trajectory'}] for imaginejax.eval
"""
from __future__ import annotations
