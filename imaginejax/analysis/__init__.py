"""Analyses of trained agents: the paper's attention pivots (imaginejax.analysis.attention) on recorded or
rolled-out navigation inputs (imaginejax.analysis.recorded)."""
