#!/usr/bin/env bash
# Load benchmark of `facefit serve` (release build), from a second process:
#
#  1. single-job time: one fit of the sample subject alone (submit → succeeded);
#  2. status reads under load: while fits keep both workers busy, wrk hammers
#     GET /v1/fits/{id} (requests/s, latency percentiles);
#  3. burst throughput: 20 submissions at once, jobs/s until all succeeded, against
#     cores ÷ single-job time, with the single job timed on one core and on all.
#
#   cargo build --release && benches/serve_load.sh [target/release/facefit]
#
# Needs curl, python3 and wrk (Debian: apt-get install wrk).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bin="${1:-$root/target/release/facefit}"
duration="${WRK_DURATION:-10s}"
connections="${WRK_CONNECTIONS:-32}"
command -v wrk >/dev/null || { echo "serve_load.sh: wrk not found (apt-get install wrk)" >&2; exit 2; }

data="$(mktemp -d)"
pids=()
trap 'for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null; rm -rf "$data"' EXIT
# Starts a server on data dir $1 under the command prefix in the remaining arguments;
# sets url and key (a new key of tenant bench).
start() {
    local dir="$1"; shift
    key="$("$bin" keys create --data "$dir" --tenant bench)"
    FACEFIT_LOG=warn FACEFIT_LIMITS__TENANT_SUBMIT_BURST=100 \
        "$@" "$bin" serve --data "$dir" --listen 127.0.0.1:0 >"$dir.out" 2>"$dir.err" &
    pids+=($!)
    url=""
    for _ in $(seq 100); do
        url="$(sed -n 's|^facefit: listening on \(http://[^ ]*\)$|\1|p' "$dir.out")"
        [[ -n "$url" ]] && break
        sleep 0.1
    done
}
sample="$root/api/examples/sample-subject"
submit() {
    local parts=(-F "request=@$sample/request.json;type=application/json") v
    for v in front left_45 right_45 left_profile right_profile; do
        parts+=(-F "$v.jpg=@$sample/$v.jpg;type=image/jpeg")
    done
    curl -fsS -H "Authorization: Bearer $key" "${parts[@]}" "$url/v1/fits" | python3 -c 'import json,sys; print(json.load(sys.stdin)["id"])'
}
# Waits until every job given has succeeded: one Python process polling every 50 ms
# (a process per poll would itself eat a good part of a core).
wait_all() {
    python3 - "$url" "$key" "$@" <<'PY'
import json, sys, time, urllib.request
url, key, ids = sys.argv[1], sys.argv[2], sys.argv[3:]
pending = set(ids)
while pending:
    for i in list(pending):
        req = urllib.request.Request(f"{url}/v1/fits/{i}", headers={"Authorization": f"Bearer {key}"})
        status = json.load(urllib.request.urlopen(req))["status"]
        if status == "succeeded":
            pending.discard(i)
        elif status in ("failed", "canceled"):
            sys.exit(f"job {i} {status}")
    time.sleep(0.05)
PY
}
now() { python3 -c 'import time; print(time.time())'; }

cores="$(nproc)"
echo "== facefit serve load benchmark: $cores cores, $("$bin" --version)"

# 1. One job alone (the first warms the template cache; the second is measured): on a
#    server pinned to one core with one worker, then on the server under test (every
#    core). A job that spreads over both cores finishes alone in less than its CPU
#    time, and cores ÷ that time is more than the machine can do; the one-core time is
#    the formula's fair reading, and both are reported.
# This machine's speed drifts by a fifth between runs: every time below is the median
# of $runs runs.
runs="${RUNS:-3}"
median() { python3 -c 'import statistics,sys; print(f"{statistics.median(map(float, sys.argv[1:])):.3f}")' "$@"; }
single_time() {
    wait_all "$(submit)"
    local t0 t1 times=()
    for _ in $(seq "$runs"); do
        t0="$(now)"; wait_all "$(submit)"; t1="$(now)"
        times+=("$(python3 -c "print($t1 - $t0)")")
    done
    median "${times[@]}"
}
start "$data/one" taskset -c 0 env FACEFIT_WORKERS=1
single_one="$(single_time)"
echo "single job on one core: ${single_one} s (submit → succeeded, default options)"
kill "${pids[0]}"; wait "${pids[0]}" 2>/dev/null || true
start "$data/main" env
single="$(single_time)"
echo "single job on $cores cores: ${single} s"

# 2. Status reads while fits run on every worker.
probe="$(submit)"
wait_all "$probe"
busy=()
for _ in $(seq 8); do busy+=("$(submit)"); done
sleep 0.5
echo "status reads: wrk -t2 -c$connections -d$duration GET /v1/fits/{id} with ${#busy[@]} fits queued/running"
wrk -t2 -c"$connections" -d"$duration" --latency -H "Authorization: Bearer $key" "$url/v1/fits/$probe" | tee "$data/wrk"
running="$(curl -fsS -H "Authorization: Bearer $key" "$url/v1/fits?status=running" | python3 -c 'import json,sys; print(len(json.load(sys.stdin)["items"]))')"
echo "fits running when wrk finished: $running"
wait_all "${busy[@]}"

# 3. Bursts of 20 submissions.
bursts=()
for _ in $(seq "$runs"); do
    t0="$(now)"
    burst=()
    for _ in $(seq 20); do burst+=("$(submit)"); done
    wait_all "${burst[@]}"
    t1="$(now)"
    bursts+=("$(python3 -c "print($t1 - $t0)")")
    echo "burst of 20: $(python3 -c "print(f'{$t1 - $t0:.2f}')") s"
done
python3 - "$(median "${bursts[@]}")" "$single" "$single_one" "$cores" <<'PY'
import sys
burst, single, single_one, cores = map(float, sys.argv[1:])
rate = 20 / burst
print(f"burst of 20, median: {burst:.2f} s, {rate:.3f} jobs/s")
for label, t in (("one-core", single_one), (f"{cores:.0f}-core", single)):
    ideal = cores / t
    print(f"  cores/single-job ({label} single job {t:.3f} s) = {ideal:.3f} jobs/s; ratio {rate / ideal:.0%}")
PY
