#!/usr/bin/env bash
# The tests marked slow (the scipy multi-start references of the solver, the CUB example's
# quick run on the real annotations, the bad-input sweep, SIGKILL-and-resume of the
# reproduction example, ...): about 3 minutes more on 2 cores. The default test
# command smoke-runs what they cover at smaller sizes; CI runs these too. Extra arguments go to
# pytest.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
bash scripts/setup_env.sh
export TTP_SHARED_DATA=${TTP_SHARED_DATA:-$root/../shared/data}
exec "$root/.venv/bin/python" -m pytest -q -m slow -p no:randomly "$@"
