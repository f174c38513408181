"""Adaptive binary range coder (LZMA-style, 32-bit, carry propagation) with a minimal flush for tiny packets.

The entropy coder behind the MPEG-4-FAP-style parameter coding (paper Sec. II: the animation parameters
are what travels); protocol/README.md "Entropy coding" specifies it bit for bit.
"""
from __future__ import annotations

PROB_BITS = 12
PROB_ONE = 1 << PROB_BITS        # probabilities are P(bit = 0) in units of 1/4096
ADAPT_SHIFT = 4                  # p += (4096 - p) >> 4 after a 0, p -= p >> 4 after a 1
TOP = 1 << 24                    # renormalise while range < 2^24
MASK32 = 0xFFFFFFFF
MAX_EG_PREFIX = 30               # Exp-Golomb prefixes longer than this are corrupt data


class CodingError(ValueError):
    """The coded bytes cannot be decoded (corrupt or foreign data); protocol wraps it in ProtocolError."""


def _adapt(p: int, bit: int) -> int:
    return p + ((PROB_ONE - p) >> ADAPT_SHIFT) if bit == 0 else p - (p >> ADAPT_SHIFT)


class RangeEncoder:
    """Encodes binary decisions with adaptive probabilities (`probs`, a list the caller owns and indexes by
    context) or equiprobable direct bits; `finish()` returns the shortest byte string that decodes."""

    def __init__(self):
        self.low = 0
        self.range = MASK32
        self._cache = 0
        self._cache_size = 1
        self._out = bytearray()

    def _shift_low(self):
        low = self.low
        if (low & MASK32) < 0xFF000000 or low > MASK32:
            carry = low >> 32
            temp = self._cache
            while True:
                self._out.append((temp + carry) & 0xFF)
                temp = 0xFF
                self._cache_size -= 1
                if self._cache_size == 0:
                    break
            self._cache = (low >> 24) & 0xFF
        self._cache_size += 1
        self.low = (low & 0x00FFFFFF) << 8

    @property
    def position(self) -> int:
        """How many bytes a decoder has read on reaching this point of the stream: the 4 it starts with, one per
        renormalisation since (each of which shifts one byte out of `low` here; RangeDecoder.position)."""
        return len(self._out) + self._cache_size + 3

    def encode_bit(self, probs: list, ctx: int, bit: int) -> None:
        p = probs[ctx]
        bound = (self.range >> PROB_BITS) * p
        if bit:
            self.low += bound
            self.range -= bound
        else:
            self.range = bound
        probs[ctx] = _adapt(p, bit)
        while self.range < TOP:
            self.range <<= 8
            self._shift_low()

    def encode_direct(self, value: int, nbits: int) -> None:
        """`nbits` equiprobable bits of `value`, most significant first."""
        for i in range(nbits - 1, -1, -1):
            self.range >>= 1
            if (value >> i) & 1:
                self.low += self.range
            while self.range < TOP:
                self.range <<= 8
                self._shift_low()

    def encode_exp_golomb(self, value: int, order: int) -> None:
        """Exp-Golomb code of order k of value >= 0 in direct bits: with v = value + 2^k and
        n = bitlen(v) - 1 - k, `n` one bits, a zero bit, then the low n + k bits of v."""
        v = value + (1 << order)
        n = v.bit_length() - 1 - order
        for _ in range(n):
            self.encode_direct(1, 1)
        self.encode_direct(0, 1)
        self.encode_direct(v & ((1 << (n + order)) - 1), n + order)

    def finish(self) -> bytes:
        """Pick the value in [low, low + range) with the most trailing zero bits, flush it, drop the
        always-zero first byte and strip trailing zero bytes (the decoder reads zeros past the end)."""
        low, high = self.low, self.low + self.range
        for k in range(40, -1, -1):
            v = ((low + (1 << k) - 1) >> k) << k
            if v < high:
                break
        self.low = v
        for _ in range(5):
            self._shift_low()
        out = bytes(self._out)
        if out[0] != 0:  # pragma: no cover - the interval never leaves [0, 1)
            raise AssertionError("range coder: first byte not zero")
        return out[1:].rstrip(b"\x00")


class RangeDecoder:
    """Mirror of RangeEncoder. Raises CodingError on data no encoder can produce."""

    def __init__(self, data: bytes):
        if data and data[-1] == 0:
            raise CodingError("non-canonical coded payload: ends with a zero byte")
        self._data = data
        self._pos = 0
        self.range = MASK32
        code = 0
        for _ in range(4):
            code = (code << 8) | self._next()
        if code >= self.range:
            raise CodingError("corrupt coded payload: initial code out of range")
        self.code = code

    @property
    def position(self) -> int:
        """How many bytes this decoder has read (zeros past the end included): RangeEncoder.position at the same
        point of the stream."""
        return self._pos

    def _next(self) -> int:
        pos = self._pos
        self._pos = pos + 1
        return self._data[pos] if pos < len(self._data) else 0

    def decode_bit(self, probs: list, ctx: int) -> int:
        p = probs[ctx]
        bound = (self.range >> PROB_BITS) * p
        if self.code < bound:
            self.range = bound
            bit = 0
        else:
            self.code -= bound
            self.range -= bound
            bit = 1
        probs[ctx] = _adapt(p, bit)
        while self.range < TOP:
            self.range <<= 8
            self.code = ((self.code << 8) | self._next()) & MASK32
        return bit

    def decode_direct(self, nbits: int) -> int:
        value = 0
        for _ in range(nbits):
            self.range >>= 1
            if self.code >= self.range:
                self.code -= self.range
                bit = 1
            else:
                bit = 0
            value = (value << 1) | bit
            while self.range < TOP:
                self.range <<= 8
                self.code = ((self.code << 8) | self._next()) & MASK32
        return value

    def decode_exp_golomb(self, order: int) -> int:
        n = 0
        while self.decode_direct(1):
            n += 1
            if n > MAX_EG_PREFIX:
                raise CodingError(f"corrupt coded payload: Exp-Golomb prefix longer than {MAX_EG_PREFIX}")
        v = (1 << (n + order)) | self.decode_direct(n + order)
        return v - (1 << order)

    def check_consumed(self) -> None:
        """After the last symbol: every payload byte must have been read (else trailing garbage)."""
        if self._pos < len(self._data):
            raise CodingError(f"coded payload has {len(self._data) - self._pos} unread trailing bytes")


def zigzag(value: int) -> int:
    """Signed to unsigned: 0, -1, 1, -2, 2 ... -> 0, 1, 2, 3, 4 ..."""
    return 2 * value if value >= 0 else -2 * value - 1


def unzigzag(u: int) -> int:
    return u >> 1 if u % 2 == 0 else -((u + 1) >> 1)
