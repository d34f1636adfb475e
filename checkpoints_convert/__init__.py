"""Converters between the original PyTorch DUET / HAMT checkpoints and imaginejax params."""
