"""Synthetic test sequences (demo.synthetic, Sec. VIII) rendered once per test process and shared."""
import functools


@functools.lru_cache(maxsize=4)
def synthetic_sequence(frames: int, size: int, seed: int):
    """(list of RGB frames, truth ParamTrack) of a gentle synthetic talking head."""
    from demo.synthetic import make_sequence
    seq = make_sequence(frames=frames, size=size, seed=seed)
    rendered = list(seq.frames)
    seq.close()
    return rendered, seq.truth
