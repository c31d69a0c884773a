#!/usr/bin/env bash
# Peak and final disk use, and wall time, of building .venv on a fresh clone: the figures in the README's set-up note.
#   git clone <repo> /tmp/clone && cd /tmp/clone && docs/examples/install_footprint.sh
# Peak = the most the file system's used space rose above its start, sampled every 0.5 s; other writers on the same
# disk inflate it, so run it on an otherwise idle machine.
set -euo pipefail
cd "$(dirname "$0")/../.."
if [ -e .venv ]; then echo "install_footprint.sh: .venv exists; run it on a fresh clone" >&2; exit 2; fi
used_mb() { df --output=used -m . | tail -1; }
start_mb=$(used_mb)
peak_file=$(mktemp)
echo 0 >"$peak_file"
(
  peak=0
  while true; do
    rise=$(($(used_mb) - start_mb))
    if [ "$rise" -gt "$peak" ]; then peak=$rise; echo "$peak" >"$peak_file"; fi
    sleep 0.5
  done
) &
sampler=$!
trap 'kill $sampler 2>/dev/null || true; rm -f "$peak_file"' EXIT
start_s=$(date +%s)
make .venv/.installed
elapsed_s=$(($(date +%s) - start_s))
sleep 1
echo "install: ${elapsed_s} s, peak disk rise $(cat "$peak_file") MB, final $(($(used_mb) - start_mb)) MB"
