#!/usr/bin/env bash
# Runs examples/cell_cycle.sh (the README's cell cycle) and checks what it shows: the PLC's PASS
# and release, the live force alert, and the release in the audit log as the PLC's.
#   example_cell_cycle_test.sh REPO BUILD_DIR
set -euo pipefail
out=$("$1/examples/cell_cycle.sh" "$2" 2>&1) || { echo "$out"; echo "cell_cycle.sh failed"; exit 1; }
echo "$out"
for expected in "PLC: verdict PASS" "PLC: job 1 released" ", 0 dropped," "alert force" \
                "released  plc@modbus-tcp"; do
  grep -qF "$expected" <<<"$out" || { echo "expected '$expected' in the output"; exit 1; }
done
