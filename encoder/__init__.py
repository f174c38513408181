"""The encoder half of Fig. 1 (paper Sec. II): frame sources, the AAM tracker (Sec. IV-VII), enrolment,
coding, the analysis-by-synthesis. `from encoder import Encoder` is the embedding API (encoder.codec);
it is imported on first use, so `python -m encoder` starts without loading the tracker."""

__all__ = ["Encoder", "EncoderConfig", "EncoderOutput", "FrameReport"]


def __getattr__(name):
    if name in __all__:
        from encoder import codec
        return getattr(codec, name)
    raise AttributeError(f"module 'encoder' has no attribute {name!r}")
