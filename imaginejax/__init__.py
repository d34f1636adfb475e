"""imaginejax: VLN-Imagine (visual imaginations for vision-and-language navigation) in JAX/Flax."""

__version__ = "0.1.0"
