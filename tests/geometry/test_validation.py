"""The value checks: ``all_finite`` against ``isfinite(x).all()``, ``check_values``' messages."""

from __future__ import annotations

import pytest
import torch

from ttp.geometry import all_finite, check_values

DTYPES = [torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.complex64]


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("bad", [None, float("nan"), float("inf"), float("-inf")], ids=str)
@pytest.mark.parametrize("numel", [1, 7, 4099])
def test_all_finite_matches_the_elementwise_test(dtype, bad, numel) -> None:
    g = torch.Generator().manual_seed(numel)
    x = torch.randn(numel, generator=g).to(dtype)
    if bad is not None:
        x[int(torch.randint(numel, (), generator=g))] = bad
    assert all_finite(x) == bool(torch.isfinite(x).all())
    assert all_finite(x.view(-1, 1).expand(-1, 3).t()) == all_finite(x)  # strided views too


def test_all_finite_at_the_edges_of_the_range() -> None:
    big = torch.finfo(torch.float32).max
    assert all_finite(torch.tensor([big, -big, big]))  # a sum would overflow; the check does not
    assert all_finite(torch.tensor([torch.finfo(torch.float32).tiny / 4]))  # subnormal
    assert all_finite(torch.empty(0, 3))
    assert all_finite(torch.tensor([1, 2, 3]))  # integer and bool tensors cannot hold NaN
    assert all_finite(torch.tensor([True, False]))
    assert not all_finite(torch.tensor([complex(0.0, float("nan"))]))


def test_check_values_messages() -> None:
    x = torch.tensor([0.0, 0.5, float("nan"), float("inf")])
    with pytest.raises(ValueError, match=r"^x: expected finite values, got 2 NaN or infinite$"):
        check_values(x, "x")
    y = torch.tensor([-0.25, 0.5, 2.0])
    with pytest.raises(ValueError, match=r"^y: expected values in \[0.0, 1.0\], got a smallest"):
        check_values(y, "y", low=0.0, high=1.0)
    with pytest.raises(ValueError, match=r"^y: expected values <= 1.0, got a largest value of 2"):
        check_values(y, "y", high=1.0)
    with pytest.raises(ValueError, match=r"^y: expected positive values, got a smallest value"):
        check_values(y, "y", positive=True)
    with pytest.raises(ValueError, match=r"^z: expected positive values"):
        check_values(torch.tensor([0.0, 1.0]), "z", positive=True)
    check_values(torch.tensor([0.0, 1.0]), "mask", low=0.0, high=1.0)  # bounds are inclusive
    check_values(torch.empty(0), "empty", low=0.0, positive=True)


def test_check_values_rounds_the_bound_to_the_dtype() -> None:
    # 0.7 in float32 is 0.699999988: a float32 value equal to it is not below the bound 0.7
    # (compared in float64 it would be)
    check_values(torch.tensor([0.7], dtype=torch.float32), "x", low=0.7)
    with pytest.raises(ValueError, match=r"got a smallest value of 0\.0625$"):
        check_values(torch.tensor([0.0625, 0.5], dtype=torch.float32), "x", low=0.1)
