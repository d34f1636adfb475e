"""Pictures of what an agent did and what it imagined (matplotlib; files are drawn on the Agg canvas).

* :mod:`imaginejax.viz.episode`: one episode as a figure: the scan's navigation graph from above, the
  ground-truth and the agent's paths, DUET's GraphMap (visited / frontier nodes) at every step, the
  instruction with its sub-instructions and imagination flags, the imagination images, the per-step stop
  probability and decision, the episode's metrics. Axes-level pieces (``draw_graph``, ``draw_path``,
  ``mark_start_goal``, ...) for notebooks.
* :mod:`imaginejax.viz.rollout`: the per-episode records those figures draw, from a checkpoint's rollout
  (``predict``'s task and ``imaginejax.train.evaluation.predict_episodes``) or from a predictions file.
* :mod:`imaginejax.viz.images`: the images of an ``imaginejax imagine generate`` output folder.
* :mod:`imaginejax.viz.grid`: the imagination grid (sub-instructions and noun phrases next to their images).
* :mod:`imaginejax.viz.html`: a static page of many episode figures.
* :mod:`imaginejax.viz.cli`: ``imaginejax show episode``.
"""
