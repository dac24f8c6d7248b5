#!/bin/bash
# Start N processes of a script on this machine, joined through a coordinator on 127.0.0.1
# (the explicit-coordinator path of nlosjax.distributed.initialize; also how the tests run).
#
#   nlosjax/distributed/launch/local.sh N DEVICES_PER_PROCESS my_run.py [args...]
#
# On CPU each process gets DEVICES_PER_PROCESS host devices; on GPUs set
# NLOSJAX_LOCAL_DEVICE_IDS per process instead.
set -euo pipefail
n=$1; per=$2; shift 2
port=$(python -c "import socket; s=socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")
pids=()
for ((i = 0; i < n; i++)); do
  NLOSJAX_COORDINATOR="127.0.0.1:${port}" NLOSJAX_NUM_PROCESSES="$n" NLOSJAX_PROCESS_ID="$i" \
  XLA_FLAGS="--xla_force_host_platform_device_count=${per}" python "$@" &
  pids+=($!)
done
rc=0
for p in "${pids[@]}"; do wait "$p" || rc=$?; done
exit $rc
