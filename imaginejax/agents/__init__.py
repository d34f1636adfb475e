"""Agents: compiled rollouts of the navigation models over the MatterSim-free environment.

`duet_agent`: the DUET-Imagine agent (rollout, losses, `spl` expert, DAgger), `batching`: host-side
episodes -> padded device batches in a few shape buckets.
"""
