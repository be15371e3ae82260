"""Smooth coefficient functions of ``x = theta^2`` that are 0/0 at ``theta = 0``.

Every SO(3) formula here is ``I``, ``hat(w)`` and ``w w^T`` weighted by such functions
(``sin(theta)/theta``, ``(1 - cos(theta))/theta^2``, ...). Each is evaluated as a closed form
away from zero and as its Taylor series in ``x`` near zero, with the two branches selected
after a safe input has been substituted into the closed form, so that neither values nor
gradients can become NaN.

Threshold, per dtype. The series keeps five terms, so its truncation error is about
``|c_5| x^5`` (relative to ``c_0``). The closed form is exact in value but its derivative, as
autograd forms it, subtracts two terms of size ``1/x`` that agree to ``O(1)``, losing about
``eps / x``. The two errors are equal at ``x* = (eps / |c_5 / c_0|)^(1/6)``, which is the
threshold: below it the series is used. For ``sin(theta)/theta`` this gives ``x* = 1.30``
(``theta = 1.14``) in float32 and ``x* = 0.046`` (``theta = 0.21``) in float64, and the worst
relative error of either branch at the switch is about ``eps^(5/6)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch


class SeriesFunction:
    """``f(x)`` from a closed form and the first ``M + 1`` Taylor coefficients in ``x``.

    Args:
        closed_form: evaluates ``f`` for ``x`` away from zero.
        coefficients: ``c_0 .. c_M``; ``c_0 .. c_{M-1}`` are summed near zero and ``c_M`` sets
            the threshold (see the module docstring; there ``M = 5``). A series whose
            coefficients shrink slowly (``atan(t)/t``: ``1 / (2k + 1)``) needs more terms for
            its truncation error to reach ``eps`` near the threshold.
    """

    def __init__(
        self, closed_form: Callable[[torch.Tensor], torch.Tensor], coefficients: Sequence[float]
    ) -> None:
        if len(coefficients) < 3:
            raise ValueError(f"coefficients: expected at least 3 values, got {len(coefficients)}")
        self.closed_form = closed_form
        self.coefficients = tuple(float(c) for c in coefficients[:-1])
        self._order = len(coefficients) - 1
        self._relative_last = abs(coefficients[-1] / coefficients[0])
        self._thresholds: dict[torch.dtype, float] = {}

    def threshold(self, dtype: torch.dtype) -> float:
        """The value of ``x`` below which the series is used, for ``dtype``."""
        if dtype not in self._thresholds:
            eps, m = torch.finfo(dtype).eps, self._order
            if m == 5:  # truncation error against the closed form's derivative error
                self._thresholds[dtype] = (eps / self._relative_last) ** (1.0 / (m + 1))
            else:  # a long series: its derivative's truncation error m c_m x^(m-1) at eps
                self._thresholds[dtype] = (eps / (m * self._relative_last)) ** (1.0 / (m - 1))
        return self._thresholds[dtype]

    def series(self, x: torch.Tensor) -> torch.Tensor:
        c = self.coefficients
        if len(c) == 5:  # Horner, written out (the form every five-term series has always had)
            return c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * c[4])))
        # a long series: the powers by one cumulative product, summed smallest first
        powers = x.unsqueeze(-1).expand(*x.shape, len(c) - 1).cumprod(-1)
        tail = powers * x.new_tensor(c[1:])
        return c[0] + tail.flip(-1).sum(-1)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        thr = self.threshold(x.dtype)
        small = x < thr
        safe = torch.where(small, torch.full_like(x, thr), x)
        # each branch sees only inputs it is taken for: a series of a huge x overflows, and
        # where's zero-weighted gradient of inf is NaN
        near = torch.where(small, x, torch.zeros_like(x))
        return torch.where(small, self.series(near), self.closed_form(safe))


def _sqrt(x: torch.Tensor) -> torch.Tensor:
    return torch.sqrt(x)


def _sin_over(x: torch.Tensor) -> torch.Tensor:
    theta = _sqrt(x)
    return torch.sin(theta) / theta


def _one_minus_cos_over(x: torch.Tensor) -> torch.Tensor:
    half = 0.5 * _sqrt(x)
    sinc_half = torch.sin(half) / half
    return 0.5 * sinc_half * sinc_half


def _theta_minus_sin_over(x: torch.Tensor) -> torch.Tensor:
    theta = _sqrt(x)
    return (theta - torch.sin(theta)) / (x * theta)


def _inverse_jacobian_coefficient(x: torch.Tensor) -> torch.Tensor:
    half = 0.5 * _sqrt(x)
    return (1.0 - half * torch.cos(half) / torch.sin(half)) / x


def _asin_over(x: torch.Tensor) -> torch.Tensor:
    s = _sqrt(x)
    return torch.asin(s.clamp(max=1.0)) / s


def _atan_over(x: torch.Tensor) -> torch.Tensor:
    t = _sqrt(x)
    return torch.atan(t) / t


def _cos_half(x: torch.Tensor) -> torch.Tensor:
    return torch.cos(0.5 * _sqrt(x))


def _sin_half_over(x: torch.Tensor) -> torch.Tensor:
    theta = _sqrt(x)
    return torch.sin(0.5 * theta) / theta


def _alternating(denominators: Sequence[float]) -> list[float]:
    return [(-1.0) ** k / d for k, d in enumerate(denominators)]


#: ``sin(theta) / theta``
SIN_OVER_THETA = SeriesFunction(
    _sin_over, _alternating([math.factorial(2 * k + 1) for k in range(6)])
)
#: ``(1 - cos(theta)) / theta^2``
ONE_MINUS_COS_OVER_THETA2 = SeriesFunction(
    _one_minus_cos_over, _alternating([math.factorial(2 * k + 2) for k in range(6)])
)
#: ``(theta - sin(theta)) / theta^3``
THETA_MINUS_SIN_OVER_THETA3 = SeriesFunction(
    _theta_minus_sin_over, _alternating([math.factorial(2 * k + 3) for k in range(6)])
)
#: ``1/theta^2 - (1 + cos(theta)) / (2 theta sin(theta))``, the ``hat(w)^2`` coefficient of the
#: inverse SO(3) Jacobians; its series is ``sum_k |B_{2k+2}| / (2k+2)! x^k`` (Bernoulli numbers).
INVERSE_JACOBIAN_COEFFICIENT = SeriesFunction(
    _inverse_jacobian_coefficient,
    [1 / 12, 1 / 720, 1 / 30240, 1 / 1209600, 1 / 47900160, 691 / 1307674368000],
)
#: ``asin(s) / s`` as a function of ``x = s^2`` (``theta / sin(theta)`` for theta < pi/2)
ASIN_OVER = SeriesFunction(
    _asin_over,
    [math.factorial(2 * k) / (4**k * math.factorial(k) ** 2 * (2 * k + 1)) for k in range(6)],
)
#: terms of the ``atan(t) / t`` series: its coefficients ``1 / (2k + 1)`` shrink slowly, and
#: with five terms so3_log erred by 250 eps in value and 2700 eps in its Jacobian just below
#: the switch (float64); with 24 both stay within a few eps on either side (tests/geometry)
ATAN_TERMS = 24
#: ``atan(t) / t`` as a function of ``x = t^2`` (so3_log's small-angle branch, with
#: ``t = |v| / c = tan(theta)``, the same function as its closed form off the manifold too)
ATAN_OVER = SeriesFunction(_atan_over, _alternating([2 * k + 1 for k in range(ATAN_TERMS + 1)]))
#: ``cos(theta / 2)``
COS_HALF = SeriesFunction(_cos_half, _alternating([4**k * math.factorial(2 * k) for k in range(6)]))
#: ``sin(theta / 2) / theta``
SIN_HALF_OVER_THETA = SeriesFunction(
    _sin_half_over, _alternating([2 * 4**k * math.factorial(2 * k + 1) for k in range(6)])
)


def safe_norm(squared: torch.Tensor) -> torch.Tensor:
    """``sqrt(squared)`` whose gradient at exactly zero is zero instead of NaN."""
    positive = squared > 0
    return torch.sqrt(torch.where(positive, squared, torch.ones_like(squared))) * positive
