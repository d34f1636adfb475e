"""Builders of data folders: the bundled sample world (``sample_world``) and a synthetic folder at the real
data's scale (``synthetic``, ``imaginejax data synthesize``). They sit above the loaders (``imaginejax.data``),
the imagination pipeline's landmark filter and segmenter (``imaginejax.imagine``) and the world
(``imaginejax.env``); nothing below imports them."""
