"""The synthetic category gives the same samples whatever the batching, the thread count, the
BLAS code path and torch's vector dispatch: each setting runs in its own process (the
environment variables are read when MKL and ATen load), and all must agree value for value."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

SCRIPT = """
import hashlib, sys, tempfile, torch
from ttp.data import SyntheticCategory
torch.set_num_threads(int(sys.argv[1]))
with tempfile.TemporaryDirectory() as cache:
    data = SyntheticCategory("val", size=9, image_size=24, progress=False,
                             batch_size=int(sys.argv[2]), cache_dir=cache)
    batch = data.batch(range(9))
h = hashlib.sha1()
for key in sorted(batch):
    h.update(key.encode())
    h.update(batch[key].contiguous().numpy().tobytes())
print(h.hexdigest())
"""

#: (environment, threads, generation batch size): BLAS code paths (MKL's AVX2 path is the one
#: MKL takes on AMD CPUs), torch's vector dispatch, one and two threads, batches that split the
#: nine samples differently
SETTINGS = [
    ({"MKL_CBWR": "COMPATIBLE"}, 1, 9),
    ({"MKL_CBWR": "AVX2"}, 2, 4),
    ({"MKL_CBWR": "AVX"}, 1, 2),
    ({"ATEN_CPU_CAPABILITY": "default"}, 1, 1),
    ({"ATEN_CPU_CAPABILITY": "avx2"}, 2, 5),
]


def _digest(env: dict[str, str], threads: int, batch_size: int) -> str:
    full = {**os.environ, **env}
    result = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(threads), str(batch_size)],
        env=full,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout.strip().splitlines()[-1]


@pytest.mark.parametrize("setting", SETTINGS[1:], ids=lambda s: f"{s[0]}-t{s[1]}-b{s[2]}")
def test_generation_is_the_same_under_every_setting(setting, reference_digest):
    assert _digest(*setting) == reference_digest


@pytest.fixture(scope="module")
def reference_digest() -> str:
    return _digest(*SETTINGS[0])
