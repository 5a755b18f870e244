#!/usr/bin/env bash
# A Ray cluster on this machine for `cdreamer sweep`:
#   deploy/local-cluster.sh start [NUM_CPUS]   start a Ray head here (default: every CPU)
#   deploy/local-cluster.sh sweep FLAGS...     run `cdreamer sweep --ray-address HEAD FLAGS...`
#   deploy/local-cluster.sh stop               `ray stop`: every Ray process on this machine
# More machines join the head with `ray start --address HEAD` (same Python, Ray and install).
# Env: CDREAMER_RAY_PORT (default 6379); RAY_ADDRESS makes `sweep` use that cluster instead.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
port="${CDREAMER_RAY_PORT:-6379}"
# Where `ray start` records the address of the head it started (Ray's default temp dir).
address_file="${RAY_TMPDIR:-${TMPDIR:-/tmp}}/ray/ray_current_cluster"

usage() {
  sed -n '2,7s/^# \{0,1\}//p' "$0" >&2
  exit 2
}

# The repo's venv binary when there is one, else the one on PATH.
bin() {
  if [[ -x "$root/.venv/bin/$1" ]]; then
    echo "$root/.venv/bin/$1"
  else
    command -v "$1" || { echo "local-cluster.sh: no $1 (install the repo first)" >&2; exit 1; }
  fi
}

head_address() {
  if [[ -n "${RAY_ADDRESS:-}" ]]; then
    echo "$RAY_ADDRESS"
  elif [[ -s "$address_file" ]]; then
    cat "$address_file"
  else
    echo "local-cluster.sh: no Ray head found; run 'deploy/local-cluster.sh start' first" >&2
    exit 1
  fi
}

cmd="${1:-}"
[[ $# -gt 0 ]] && shift
case "$cmd" in
  start)
    cpus=()
    if [[ $# -gt 0 ]]; then
      [[ $# -eq 1 && "$1" =~ ^[1-9][0-9]*$ ]] || usage
      cpus=(--num-cpus "$1")
    fi
    ray="$(bin ray)"
    "$ray" start --head --port "$port" --disable-usage-stats "${cpus[@]}"
    address="$(cat "$address_file")"
    echo "Ray head: $address"
    echo "join from another machine: ray start --address $address"
    echo "sweep on it: deploy/local-cluster.sh sweep FLAGS (those of cdreamer sweep)"
    ;;
  sweep)
    address="$(head_address)"
    cdreamer="$(bin cdreamer)"
    exec "$cdreamer" sweep --ray-address "$address" "$@"
    ;;
  stop)
    [[ $# -eq 0 ]] || usage
    ray="$(bin ray)"
    exec "$ray" stop
    ;;
  *)
    usage
    ;;
esac
