"""Reference-fixture replay harnesses: a recording of the original PyTorch code (the duet_tiny / hamt_tiny
formats of ``tests/data/reference``) replayed through the project's own functions, every recorded output
compared at atol 1e-4 with exact mask / -inf patterns (``compare``).

The harnesses take converted parameters: the caller converts the fixture's checkpoint
(``imaginejax.checkpoints_convert``, whose ``check-fixture`` command does exactly that), so this package
sits below the converters and never imports them.
"""
