#!/usr/bin/env bash
# A whole cell cycle on virtual buses, with surfgrind-rig as the cell PLC and the robot: an
# operator stores the plate program for the PLC; the PLC (the rig) validates it over the daemon's
# Modbus handshake, reads PASS and releases it; the robot (the rig) then plays it over CAN in UDP
# (cannelloni) with the wheel pressing 10 % harder than planned, and the daemon, following the
# release live, predicts the deeper removal and raises a force alert. About 15 s.
#   examples/cell_cycle.sh [BUILD_DIR]     (default: build/release)
set -euo pipefail
cd "$(dirname "$0")/.."
build=${1:-build/release}
cli="$build/service/surfgrind"
daemon="$build/service/surfgrindd"
rig="$build/service/rig/surfgrind-rig"
work=$(mktemp -d)
pid=""
cleanup() {
  if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then kill -TERM "$pid"; wait "$pid" || true; fi
  rm -rf "$work"
}
trap cleanup EXIT

# Two free UDP ports for the CAN-over-UDP link: the daemon's end and the rig's.
read -r daemon_udp rig_udp < <(/usr/bin/python3 -c '
import socket
s = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
for x in s: x.bind(("127.0.0.1", 0))
print(*[x.getsockname()[1] for x in s])')
cat >"$work/surfgrindd.toml" <<TOML
[cell_link]
kind = "cannelloni"
local_address = "127.0.0.1"
local_port = $daemon_udp
remote_address = "127.0.0.1"
remote_port = $rig_udp

[modbus_server]
enabled = true
bind_address = "127.0.0.1"
port = 0
TOML
# The plate pass of examples/plate_pass.json with a band of +-1 mm (so that it passes), and its
# sampling coarsened to 1 mm so that it builds in a moment.
/usr/bin/python3 - "$work/plate.json" <<'PY'
import json, sys
job = json.load(open("examples/plate_pass.json"))
job["tolerance"] = {"lowerMm": -1.0, "upperMm": 1.0}
job["workpiece"]["sampling"]["spacingMm"] = 1.0
job["cell"]["wheel"]["contactModel"] = "WINKLER"
job["program"]["name"] = "plate-pass-cell"
json.dump(job, open(sys.argv[1], "w"), indent=1)
PY

echo "== starting surfgrindd: cannelloni cell link on UDP $daemon_udp, PLC Modbus server"
"$daemon" --config "$work/surfgrindd.toml" --listen 127.0.0.1:0 --store "$work/store" \
  --metrics-listen "" --log-level warn >"$work/stdout" 2>"$work/daemon.log" &
pid=$!
for _ in $(seq 1 200); do
  grep -q "listening on port" "$work/stdout" 2>/dev/null && break
  kill -0 "$pid" 2>/dev/null || { cat "$work/daemon.log"; exit 1; }
  sleep 0.05
done
port=$(sed -n 's/.*listening on port \([0-9]*\).*/\1/p' "$work/stdout")
plc_port=$(sed -n 's/.*PLC Modbus on port \([0-9]*\).*/\1/p' "$work/stdout")
export SURFGRIND_SERVER="127.0.0.1:$port"
echo "   $(cat "$work/stdout")"

echo "== the operator stores the program as PLC program 7"
"$cli" plc put 7 "$work/plate.json"

echo "== the PLC validates and releases it; the robot plays it with 10 % more force"
"$cli" live watch --interval-ms 1000 >"$work/live.txt" 2>&1 &
watch_pid=$!
"$rig" --plc-server "127.0.0.1:$plc_port" --plc-program 7 --job "$work/plate.json" \
  --local-address 127.0.0.1 --local-port "$rig_udp" --remote "127.0.0.1:$daemon_udp" \
  --force-scale 1.1 | sed 's/^/   /'
sleep 0.3  # the last datagrams reach the daemon

echo "== live mode, as the daemon followed it (then stopped: the as-ground record is stored)"
"$cli" live stop | sed 's/^/   /'
wait "$watch_pid" 2>/dev/null || true
job=$("$cli" jobs | awk '$1 ~ /^j-/ {print $1; exit}')
echo "== the job's own prediction (at the planned force), for comparison"
"$cli" result "$job" | grep -E "verdict|removed" | sed 's/^/   /'
echo "== the release, in the audit log"
"$cli" release --audit | sed 's/^/   /'
