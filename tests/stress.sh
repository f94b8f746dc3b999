#!/usr/bin/env bash
# The default test run with a CPU hog beside it, as on a busy shared machine: every test must
# pass however slow the machine is (no test waits on the wall clock). Run before submitting:
#   bash tests/stress.sh [ROUNDS] [pytest arguments...]
set -euo pipefail
cd "$(dirname "$0")/.."
rounds="${1:-1}"
shift || true
python3 -c 'while True: pass' &
hog=$!
trap 'kill "$hog" 2>/dev/null || true' EXIT
for ((k = 1; k <= rounds; k++)); do
    echo "stress round $k of $rounds (a busy loop on one core beside the suite)"
    pytest "$@"
done
