#!/usr/bin/env bash
# Property-based tests of the HTTP API against api/openapi.yaml with schemathesis.
#
#   pip install -r tools/schemathesis/requirements.txt
#   cargo build && tools/schemathesis/run.sh [path/to/facefit]
#
# Starts a throwaway server (temp data dir, a fresh API key, a random port), runs
# schemathesis, stops the server, and exits non-zero if schemathesis found failures.
# Environment: SCHEMATHESIS_MAX_EXAMPLES (default 100), SCHEMATHESIS_SEED (optional),
# SCHEMATHESIS_ARGS (extra arguments, e.g. `--phases examples,coverage`).
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
bin="${1:-target/debug/facefit}"
[[ "$bin" == /* ]] || bin="$PWD/$bin"
[[ -x "$bin" ]] || { echo "run.sh: no executable $bin (cargo build first)" >&2; exit 2; }
command -v schemathesis >/dev/null || {
    echo "run.sh: schemathesis not found; pip install -r tools/schemathesis/requirements.txt" >&2
    exit 2
}

data="$(mktemp -d)"
server_pid=""
cleanup() {
    if [[ -n "$server_pid" ]] && kill -0 "$server_pid" 2>/dev/null; then
        kill "$server_pid" 2>/dev/null || true
        wait "$server_pid" 2>/dev/null || true
    fi
    rm -rf "$data"
}
trap cleanup EXIT

key="$("$bin" keys create --data "$data" --tenant schemathesis)"
[[ -n "$key" ]] || { echo "run.sh: keys create printed no key" >&2; exit 1; }

"$bin" serve --data "$data" --listen 127.0.0.1:0 >"$data/server.out" 2>"$data/server.err" &
server_pid=$!

url=""
for _ in $(seq 1 300); do
    if ! kill -0 "$server_pid" 2>/dev/null; then
        echo "run.sh: the server exited:" >&2
        cat "$data/server.out" "$data/server.err" >&2
        exit 1
    fi
    url="$(sed -n 's|^facefit: listening on \(http://[^ ]*\).*$|\1|p' "$data/server.out" | head -n 1)"
    [[ -n "$url" ]] && break
    sleep 0.1
done
[[ -n "$url" ]] || { echo "run.sh: the server did not say where it listens" >&2; exit 1; }

for _ in $(seq 1 100); do
    curl -fsS "$url/healthz" >/dev/null 2>&1 && break
    sleep 0.1
done
curl -fsS "$url/healthz" >/dev/null || { echo "run.sh: $url/healthz does not answer" >&2; exit 1; }
echo "run.sh: facefit at $url (log: server.err in $data while running)"

# Seed two real jobs from the generated sample subject, so the job endpoints are tested
# on something other than 404s: one to read (its results too), one to cancel and delete.
auth="Authorization: Bearer $key"
"$bin" sample-subject --out "$data/sample" >/dev/null 2>&1
python3 - "$data/sample/request.json" "$data/request.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
r["options"] = {"texture_size": 512}
json.dump(r, open(sys.argv[2], "w"))
PY
submit() {
    local parts=(-F "request=@$data/request.json;type=application/json") v
    for v in front left_45 right_45 left_profile right_profile; do
        parts+=(-F "$v.jpg=@$data/sample/$v.jpg;type=image/jpeg")
    done
    curl -fsS -H "$auth" "${parts[@]}" "$url/v1/fits" |
        python3 -c 'import json, sys; print(json.load(sys.stdin)["id"])'
}
job="$(submit)"
doomed="$(submit)"
for _ in $(seq 1 600); do
    job_status="$(curl -fsS -H "$auth" "$url/v1/fits/$job" |
        python3 -c 'import json, sys; print(json.load(sys.stdin)["status"])')"
    [[ "$job_status" == succeeded || "$job_status" == failed || "$job_status" == canceled ]] && break
    sleep 0.2
done
[[ "$job_status" == succeeded ]] || { echo "run.sh: the seed job $job is $job_status" >&2; exit 1; }
echo "run.sh: seed jobs $job (succeeded) and $doomed"
cat >"$data/schemathesis.toml" <<TOML
[parameters]
"path.id" = "$job"

[[operations]]
include-path = "/v1/fits/{id}/previews/{name}"
parameters = { "path.name" = "render-front.jpg" }

[[operations]]
include-method = "DELETE"
parameters = { "path.id" = "$doomed" }

[[operations]]
include-path = "/v1/fits/{id}/cancel"
parameters = { "path.id" = "$doomed" }
TOML

status=0
# GET /v1/fits/{id}/events is a Server-Sent Events stream that stays open while a job
# runs; it is tested here only on the finished seed job (whose stream ends at once) and
# on unknown ids, and --request-timeout bounds it otherwise.
schemathesis --config-file "$data/schemathesis.toml" run "$root/api/openapi.yaml" \
    --url "$url" \
    --header "Authorization: Bearer $key" \
    --checks not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance,response_headers_conformance \
    --max-examples "${SCHEMATHESIS_MAX_EXAMPLES:-100}" \
    ${SCHEMATHESIS_SEED:+--seed "$SCHEMATHESIS_SEED"} \
    --workers 1 \
    --request-timeout 20 \
    --no-color \
    ${SCHEMATHESIS_ARGS:-} || status=$?

if [[ $status -ne 0 ]]; then
    echo "run.sh: schemathesis failed (exit $status); server log tail:" >&2
    tail -n 20 "$data/server.err" >&2 || true
fi
exit "$status"
