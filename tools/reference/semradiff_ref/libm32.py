"""Bit-exact numpy ports of the Rust `libm` crate's (0.2.x, FreeBSD msun /
musl) `logf`, `cosf` and `sinf`, which runtime/src/math.rs uses by default.

Correctly rounded results differ from these routines in the last bit for a
few per cent of the arguments (logf: 7 % of the noise generator's 2^24
uniforms), so the noise port in model.py uses these to reproduce
runtime/src/semradiff/noise.rs bit for bit.

Every operation is one IEEE float32 (logf) or float64 (the sin / cos
kernels) operation in the Rust evaluation order; Rust never fuses a
multiply and an add, and neither does numpy's element-wise arithmetic.

Domain (asserted): logf for positive normal finite x; cosf / sinf for
finite |x| <= 9 pi / 4 (no large-argument reduction: the runtime only calls
them on Box-Muller angles in (0, 2 pi] and on sigma-embedding arguments
|c_noise freq| < 2).
"""
from __future__ import annotations

import math

import numpy as np

_f32 = np.float32


def _bits(x):
    return np.asarray(x, dtype=np.float32).view(np.uint32)


def _from_bits(b):
    return np.asarray(b, dtype=np.uint32).view(np.float32)


# logf constants (exact f32 values, written as in the source's hex comments)
_LN2_HI = _from_bits(np.uint32(0x3F317180))[()]
_LN2_LO = _from_bits(np.uint32(0x3717F7D1))[()]
_LG1 = _f32(0xAAAAAA * 2.0 ** -24)
_LG2 = _f32(0xCCCE13 * 2.0 ** -25)
_LG3 = _f32(0x91E9EE * 2.0 ** -25)
_LG4 = _f32(0xF89E26 * 2.0 ** -26)


def logf(x) -> np.ndarray:
    """libm::logf for positive normal finite float32 x (array or scalar)."""
    x = np.asarray(x, dtype=np.float32)
    ix = _bits(x).astype(np.uint32)
    if np.any((ix < 0x00800000) | (ix >= 0x7F800000)):
        raise ValueError("logf port: only positive normal finite arguments")
    one = ix == 0x3F800000
    ix = ix + np.uint32(0x3F800000 - 0x3F3504F3)
    k = (ix >> np.uint32(23)).astype(np.int32) - np.int32(0x7F)
    ix = (ix & np.uint32(0x007FFFFF)) + np.uint32(0x3F3504F3)
    xr = _from_bits(ix)
    f = xr - _f32(1.0)
    s = f / (_f32(2.0) + f)
    z = s * s
    w = z * z
    t1 = w * (_LG2 + w * _LG4)
    t2 = z * (_LG1 + w * _LG3)
    r = t2 + t1
    hfsq = _f32(0.5) * f * f
    dk = k.astype(np.float32)
    out = s * (hfsq + r) + dk * _LN2_LO - hfsq + f + dk * _LN2_HI
    return np.where(one, _f32(0.0), out).astype(np.float32)


# __cosdf / __sindf kernels (f64)
_C0 = -0.499999997251031003120
_C1 = 0.0416666233237390631894
_C2 = -0.00138867637746099294692
_C3 = 0.0000243904487962774090654
_S1 = -0.166666666416265235595
_S2 = 0.0083333293858894631756
_S3 = -0.000198393348360966317347
_S4 = 0.0000027183114939898219064

_PIO2 = math.pi / 2          # core::f64::consts::FRAC_PI_2
_P1, _P2, _P3, _P4 = 1.0 * _PIO2, 2.0 * _PIO2, 3.0 * _PIO2, 4.0 * _PIO2


def _k_cosf(x: np.ndarray) -> np.ndarray:
    z = x * x
    w = z * z
    r = _C2 + z * _C3
    return (((1.0 + z * _C0) + w * _C1) + (w * z) * r).astype(np.float32)


def _k_sinf(x: np.ndarray) -> np.ndarray:
    z = x * x
    w = z * z
    r = _S3 + z * _S4
    s = z * x
    return ((x + s * (_S1 + z * _S2)) + s * w * r).astype(np.float32)


def _prep(x):
    x = np.asarray(x, dtype=np.float32)
    b = _bits(x)
    sign = (b >> np.uint32(31)) != 0
    ix = b & np.uint32(0x7FFFFFFF)
    if np.any(ix > 0x40E231D5):
        raise ValueError("sinf/cosf port: only |x| <= 9 pi / 4 (no large-argument reduction)")
    return x, x.astype(np.float64), sign, ix


def cosf(x) -> np.ndarray:
    """libm::cosf for finite float32 |x| <= 9 pi / 4."""
    x, x64, sign, ix = _prep(x)
    sg = np.where(sign, 1.0, -1.0)  # x64 + C if sign else x64 - C  ==  x64 + sg C
    out = np.select(
        [ix < 0x39800000,
         ix <= 0x3F490FDA,
         (ix <= 0x407B53D1) & (ix > 0x4016CBE3),
         (ix <= 0x407B53D1) & sign,
         ix <= 0x407B53D1,
         (ix <= 0x40E231D5) & (ix > 0x40AFEDDF),
         (ix <= 0x40E231D5) & sign],
        [np.ones_like(x),
         _k_cosf(x64),
         -_k_cosf(x64 + sg * _P2),
         _k_sinf(x64 + _P1),
         _k_sinf(_P1 - x64),
         _k_cosf(x64 + sg * _P4),
         _k_sinf(-x64 - _P3)],
        default=_k_sinf(x64 - _P3))
    return np.asarray(out, dtype=np.float32)


def sinf(x) -> np.ndarray:
    """libm::sinf for finite float32 |x| <= 9 pi / 4."""
    x, x64, sign, ix = _prep(x)
    sg = np.where(sign, 1.0, -1.0)
    out = np.select(
        [ix < 0x39800000,
         ix <= 0x3F490FDA,
         (ix <= 0x407B53D1) & (ix <= 0x4016CBE3) & sign,
         (ix <= 0x407B53D1) & (ix <= 0x4016CBE3),
         ix <= 0x407B53D1,
         (ix <= 0x40E231D5) & (ix <= 0x40AFEDDF) & sign,
         (ix <= 0x40E231D5) & (ix <= 0x40AFEDDF)],
        [x,
         _k_sinf(x64),
         -_k_cosf(x64 + _P1),
         _k_cosf(x64 - _P1),
         _k_sinf(-(x64 + sg * _P2)),
         _k_cosf(x64 + _P3),
         -_k_cosf(x64 - _P3)],
        default=_k_sinf(x64 + sg * _P4))
    return np.asarray(out, dtype=np.float32)
