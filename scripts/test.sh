#!/usr/bin/env bash
# The default test run: set up .venv/ if needed, lint with ruff, run the test suite (which
# includes the docstring examples and a warnings-as-errors Sphinx build), then smoke-run the
# benchmarks once at tiny sizes. Extra arguments go to pytest.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash scripts/setup_env.sh
py="$root/.venv/bin/python"
export TTP_SHARED_DATA=${TTP_SHARED_DATA:-$root/../shared/data}

echo "== ruff"
"$py" -m ruff check ttp tests benchmarks examples docs
"$py" -m ruff format --check ttp tests benchmarks examples docs

echo "== pytest"
"$py" -m pytest -q "$@"

echo "== benchmarks (smoke: one round each, tiny sizes)"
TTP_BENCH_SMOKE=1 "$py" -m pytest -q benchmarks --benchmark-disable -p no:randomly
