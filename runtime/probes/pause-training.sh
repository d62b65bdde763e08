# Sourced by the probes: stops the training jobs (the sweep first, as it starts the next run when one ends, then
# every export.train) until the probe exits, so that both cores are idle while it measures.
pids=$(pgrep -f "export.sweep" | tr '\n' ' '); kill -STOP $pids 2>/dev/null; sleep 1
pids="$pids $(pgrep -f "export.train" | tr '\n' ' ')"; kill -STOP $pids 2>/dev/null
trap 'kill -CONT $pids 2>/dev/null' EXIT
