"""Reed-Solomon forward error correction for FEEDBACK_N (protocol version 4, ROS-free).

A systematic RS code over GF(2^8) with the primitive polynomial x^8+x^4+x^3+x^2+1 (0x11D),
alpha = 2, and `PARITY_BYTES` = 6 parity symbols from the generator
g(x) = (x - alpha^0)(x - alpha^1)...(x - alpha^5): it corrects up to `MAX_ERRORS` = 3 byte
errors anywhere in a codeword of up to 255 bytes (firmware/PROTOCOL.md, "Forward error
correction"). A codeword is the message followed by its parity, the first byte the
highest-degree coefficient, so the whole word evaluates to 0 at alpha^0 ... alpha^5.

Decoding: syndromes, Berlekamp-Massey for the error locator, a Chien search for its roots,
and Forney's formula for the error values. A word with more errors than the code corrects is
reported (`UncorrectableError`) when the decoder can tell; when it cannot (a word closer to
another codeword) it "corrects" to that other codeword, which is why the frame's CRC is
checked after correction.
"""

from bowden_servo_ros.core.errors import ProtocolError

PRIMITIVE_POLYNOMIAL = 0x11D
PARITY_BYTES = 6
MAX_ERRORS = PARITY_BYTES // 2
MAX_CODEWORD = 255


class UncorrectableError(ProtocolError):
    """A Reed-Solomon codeword has more errors than the code can correct."""

    def __init__(self, reason):
        self.reason = reason
        super().__init__(f'Reed-Solomon: {reason}')


def _tables():
    exp = [0] * 512
    log = [0] * 256
    x = 1
    for i in range(255):
        exp[i] = x
        log[x] = i
        x <<= 1
        if x & 0x100:
            x ^= PRIMITIVE_POLYNOMIAL
    for i in range(255, 512):   # exp[log a + log b] needs no reduction mod 255
        exp[i] = exp[i - 255]
    return tuple(exp), tuple(log)


EXP, LOG = _tables()


def gf_mul(a, b):
    """Product in GF(2^8)."""
    if a == 0 or b == 0:
        return 0
    return EXP[LOG[a] + LOG[b]]


def gf_div(a, b):
    """Quotient a / b in GF(2^8); `ZeroDivisionError` for b = 0."""
    if b == 0:
        raise ZeroDivisionError('division by 0 in GF(2^8)')
    if a == 0:
        return 0
    return EXP[(LOG[a] - LOG[b]) % 255]


def gf_pow(a, n):
    """a^n in GF(2^8) (n any integer; a != 0 for n < 0)."""
    if a == 0:
        if n < 0:
            raise ZeroDivisionError('0 has no inverse in GF(2^8)')
        return 1 if n == 0 else 0
    return EXP[(LOG[a] * n) % 255]


def _generator():
    g = [1]   # highest-degree coefficient first
    for j in range(PARITY_BYTES):
        root = EXP[j]
        # g(x) (x - alpha^j): subtraction is xor in characteristic 2.
        g = [a ^ gf_mul(b, root) for a, b in zip(g + [0], [0] + g)]
    return tuple(g)


GENERATOR = _generator()
# Multiplication tables (256 entries each) by the generator's coefficients and by alpha^j:
# one lookup per byte and coefficient keeps the encoder and the syndromes cheap in Python.
_GENERATOR_MUL = tuple(tuple(gf_mul(c, x) for x in range(256)) for c in GENERATOR[1:])
_ALPHA_MUL = tuple(tuple(gf_mul(EXP[j], x) for x in range(256)) for j in range(PARITY_BYTES))


def rs_parity(message):
    """The `PARITY_BYTES` parity bytes of ``message`` (bytes, up to 249): C(x) x^6 mod g(x)."""
    if len(message) > MAX_CODEWORD - PARITY_BYTES:
        raise ValueError(f'{len(message)} message bytes: at most '
                         f'{MAX_CODEWORD - PARITY_BYTES}')
    g0, g1, g2, g3, g4, g5 = _GENERATOR_MUL
    p0 = p1 = p2 = p3 = p4 = p5 = 0
    for byte in message:   # the division's shift register, unrolled
        f = byte ^ p0
        p0 = p1 ^ g0[f]
        p1 = p2 ^ g1[f]
        p2 = p3 ^ g2[f]
        p3 = p4 ^ g3[f]
        p4 = p5 ^ g4[f]
        p5 = g5[f]
    return bytes((p0, p1, p2, p3, p4, p5))


def rs_encode(message):
    """The systematic codeword: ``message`` followed by its parity."""
    return bytes(message) + rs_parity(message)


def syndromes(codeword):
    """S_j = c(alpha^j) for j = 0 .. PARITY_BYTES-1; all zero for a codeword."""
    m1, m2, m3, m4, m5 = _ALPHA_MUL[1:]
    s0 = s1 = s2 = s3 = s4 = s5 = 0
    for byte in codeword:   # Horner at each root: s = s alpha^j + byte
        s0 ^= byte
        s1 = m1[s1] ^ byte
        s2 = m2[s2] ^ byte
        s3 = m3[s3] ^ byte
        s4 = m4[s4] ^ byte
        s5 = m5[s5] ^ byte
    return [s0, s1, s2, s3, s4, s5]


def _berlekamp_massey(synd):
    """The error locator Lambda(x) (lowest degree first) and its length L."""
    locator = [1]
    previous = [1]
    length = 0
    shift = 1
    last_discrepancy = 1
    for n, s in enumerate(synd):
        d = s
        for i in range(1, min(length, len(locator) - 1) + 1):
            d ^= gf_mul(locator[i], synd[n - i])
        if d == 0:
            shift += 1
            continue
        coefficient = gf_div(d, last_discrepancy)
        updated = locator + [0] * max(0, len(previous) + shift - len(locator))
        for i, b in enumerate(previous):
            updated[i + shift] ^= gf_mul(coefficient, b)
        if 2 * length <= n:
            previous = locator
            length = n + 1 - length
            last_discrepancy = d
            shift = 1
        else:
            shift += 1
        locator = updated
    while len(locator) > 1 and locator[-1] == 0:
        locator.pop()
    return locator, length


def _poly_eval_low(poly, x):
    """Evaluate a lowest-degree-first polynomial at x."""
    y = 0
    for c in reversed(poly):
        y = gf_mul(y, x) ^ c
    return y


def _chien(locator, n):
    """Positions i of the word whose locator X = alpha^(n-1-i) has Lambda(1/X) = 0.

    Term k of Lambda(alpha^-e) is alpha^(log Lambda_k - k e): a lookup per term and
    position, in the log domain.
    """
    terms = [(LOG[c], k) for k, c in enumerate(locator) if k and c]
    constant = locator[0]
    positions = []
    for i in range(n):
        e = n - 1 - i
        value = constant
        for log_c, k in terms:
            value ^= EXP[(log_c - k * e) % 255]
        if value == 0:
            positions.append(i)
    return positions


def rs_correct(codeword):
    """Correct up to `MAX_ERRORS` byte errors in ``codeword`` (message + parity).

    Returns ``(corrected, errors)``: the corrected codeword (bytes) and how many bytes were
    changed (0 for a clean word). Raises `UncorrectableError` when the errors are detectably
    beyond the code.
    """
    word = bytearray(codeword)
    n = len(word)
    if not PARITY_BYTES < n <= MAX_CODEWORD:
        raise UncorrectableError(f'a codeword of {n} bytes')
    synd = syndromes(word)
    if not any(synd):
        return bytes(word), 0
    locator, length = _berlekamp_massey(synd)
    if length > MAX_ERRORS or len(locator) - 1 != length:
        raise UncorrectableError(f'more than {MAX_ERRORS} errors')
    positions = _chien(locator, n)
    if len(positions) != length:
        raise UncorrectableError(f'the error locator has {len(positions)} roots in the word, '
                                 f'{length} expected')
    # Forney (first consecutive root alpha^0): e = X Omega(1/X) / Lambda'(1/X).
    omega = [0] * PARITY_BYTES
    for i, s in enumerate(synd):
        for k, c in enumerate(locator):
            if i + k < PARITY_BYTES:
                omega[i + k] ^= gf_mul(s, c)
    derivative = [c if k % 2 == 0 else 0 for k, c in enumerate(locator[1:])]
    for i in positions:
        x = EXP[n - 1 - i]
        x_inv = EXP[(255 - (n - 1 - i)) % 255]
        denominator = _poly_eval_low(derivative, x_inv)
        if denominator == 0:
            raise UncorrectableError('a repeated root of the error locator')
        magnitude = gf_mul(x, gf_div(_poly_eval_low(omega, x_inv), denominator))
        if magnitude == 0:
            raise UncorrectableError('an error of value 0')
        word[i] ^= magnitude
    if any(syndromes(word)):
        raise UncorrectableError('the corrected word is not a codeword')
    return bytes(word), length
