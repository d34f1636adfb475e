"""Analyses of trained agents: the paper's attention pivots. ``attention`` holds the statistics; the
attention comes out of the models themselves, over a checkpoint's own argmax rollout (``rollout``) or a
recorded fixture run's navigation inputs (``recorded``); ``figures`` draws a split's summary."""
