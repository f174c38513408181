"""The decoder half of Fig. 1 (paper Sec. II): the receiving state machine, the reorder buffer, rendering,
outputs. `from decoder import Decoder` is the embedding API (decoder.codec); it is imported on first use, so
`python -m decoder` starts without loading the renderer."""

__all__ = ["Decoder", "RenderedFrame"]


def __getattr__(name):
    if name in __all__:
        from decoder import codec
        return getattr(codec, name)
    raise AttributeError(f"module 'decoder' has no attribute {name!r}")
