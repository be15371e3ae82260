#!/usr/bin/env bash
# The default test run: set up .venv/ if needed, lint with ruff, run the test suite (which
# includes the docstring examples and a warnings-as-errors Sphinx build) but the tests marked
# slow, then smoke-run the benchmarks once at tiny sizes. Extra arguments go to pytest.
# pytest runs in TTP_TEST_WORKERS processes (pytest-xdist; default 2, 0 runs in this process):
# most of the suite is small ops and subprocesses that leave a second core idle.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash scripts/setup_env.sh
py="$root/.venv/bin/python"
export TTP_SHARED_DATA=${TTP_SHARED_DATA:-$root/../shared/data}

echo "== ruff"
"$py" -m ruff check ttp tests benchmarks examples docs scripts
"$py" -m ruff format --check ttp tests benchmarks examples docs scripts

workers=(-n "${TTP_TEST_WORKERS:-2}")

echo "== pytest (not the tests marked slow: scripts/test_slow.sh runs those)"
"$py" -m pytest -q -m "not slow" "${workers[@]}" "$@"

# The tests whose results a CPU could change (data generation, caches, training and resume)
# once more under another BLAS code path, torch's scalar kernels and one thread, so that a
# result that holds only for this machine's vector width or thread count fails here first.
echo "== pytest, portability pass (MKL_CBWR=COMPATIBLE, ATEN_CPU_CAPABILITY=default, 1 thread)"
MKL_CBWR=COMPATIBLE ATEN_CPU_CAPABILITY=default OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 \
    "$py" -m pytest -q -p no:randomly "${workers[@]}" tests/data tests/models/test_trainer.py

echo "== benchmarks (smoke: one round each, tiny sizes)"
TTP_BENCH_SMOKE=1 "$py" -m pytest -q benchmarks --benchmark-disable -p no:randomly
