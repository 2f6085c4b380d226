#!/usr/bin/env bash
# Submit `sqs run PIPELINE.toml ...` to a running Ray cluster as a Ray job, shipping this checkout as the
# job's working directory (so the cluster runs exactly the code you have here).
#
#   cluster/submit.sh [--address URL] [--k8s-secret NAME] [--cluster-file FILE] [--no-check] [--no-wait] [--dry-run]
#                     PIPELINE.toml [sqs run options]
#   cluster/submit.sh pipelines/smoke.toml --root /mnt/shared/runs --set ingest.shard_size=16
#
# Address: --address, else $RAY_API_SERVER_ADDRESS, else $RAY_ADDRESS, else http://127.0.0.1:8265 (the
# dashboard port: `ray dashboard cluster/aws.yaml` or `kubectl port-forward svc/sqs-head-svc 8265:8265`).
#
# Auth: Ray 2.61 clusters use token auth by default. `ray job submit` sends the token from $RAY_AUTH_TOKEN,
# else the file $RAY_AUTH_TOKEN_PATH, else ~/.ray/auth_token. A cluster started with `ray up` has this machine's
# ~/.ray/auth_token (the launcher ships it), so nothing more is needed. For KubeRay, --k8s-secret NAME reads the
# token from the cluster's secret (key auth_token). A cluster started with RAY_AUTH_MODE=disabled needs
# RAY_AUTH_MODE=disabled here too. A cluster that refuses the token is reported as
#   submit.sh: the cluster at URL refused the auth token; run 'ray get-auth-token' on its head ...
# with exit status 3, before anything is submitted.
#
# Resources: before submitting, `sqs capacity` checks what the pipeline asks (with these sqs run options: stage
# tasks, Ray Train workers) against the cluster's live nodes, or with --cluster-file FILE (cluster/aws.yaml,
# cluster/raycluster.yaml) against the most an autoscaling cluster can start; it names every ask that does not
# fit and exits 4 without submitting. --no-check skips it.
#
# A head that has just started (or is busy) answers "No available agent to submit job, please try again later"
# until its job agent is up: that answer, and only it, is retried with back-off (1, 2, 4 ... 30 s) for at most
# $SQS_SUBMIT_RETRY_S seconds (120). A retry reuses the submission id, so the job is never submitted twice.
#
# Needs `ray[default]` on this machine (the job client) and the project's dependencies (pip install -e .) for
# the check. Exit status: ray job submit's; 2 on bad usage, 3 token refused, 4 resources missing.
set -euo pipefail

usage() { awk 'NR == 1 { next } /^#/ { sub(/^# ?/, ""); print; next } { exit }' "$0"; }
die() { echo "submit.sh: $*" >&2; exit 2; }

address="${RAY_API_SERVER_ADDRESS:-${RAY_ADDRESS:-http://127.0.0.1:8265}}"
secret="" wait_flag="" dry_run=0 check=1 cluster_file=""
while [[ $# -gt 0 ]]; do
  case "$1" in
    --address) [[ $# -ge 2 ]] || die "--address needs a URL"; address="$2"; shift 2 ;;
    --k8s-secret) [[ $# -ge 2 ]] || die "--k8s-secret needs a secret name"; secret="$2"; shift 2 ;;
    --cluster-file) [[ $# -ge 2 ]] || die "--cluster-file needs a file"; cluster_file="$(cd "$(dirname "$2")" && pwd -P)/$(basename "$2")"; shift 2 ;;
    --no-check) check=0; shift ;;
    --no-wait) wait_flag="--no-wait"; shift ;;
    --dry-run) dry_run=1; shift ;;
    -h|--help) usage; exit 0 ;;
    --) shift; break ;;
    -*) die "unknown option $1 (see --help)" ;;
    *) break ;;
  esac
done
[[ $# -ge 1 ]] || { usage >&2; die "missing PIPELINE.toml"; }
[[ -f "$1" ]] || die "no pipeline file $1"
repo="$(cd "$(dirname "$0")/.." && pwd -P)"
pipeline="$(cd "$(dirname "$1")" && pwd -P)/$(basename "$1")"
[[ "$pipeline" == "$repo"/* ]] || die "$1 is outside $repo, the working dir the job ships"
pipeline="${pipeline#"$repo"/}"  # relative to the working dir, where the job runs
shift
cd "$repo"
[[ "$address" == *://* ]] || address="http://$address"  # RAY_ADDRESS may be host:port

if [[ -n "$secret" ]]; then
  if [[ $dry_run -eq 1 ]]; then
    echo "# would read the auth token from: kubectl get secret $secret -o jsonpath='{.data.auth_token}' | base64 -d"
  else
    RAY_AUTH_TOKEN="$(kubectl get secret "$secret" -o jsonpath='{.data.auth_token}' | base64 -d)"
    [[ -n "$RAY_AUTH_TOKEN" ]] || die "secret $secret has no auth_token"
    export RAY_AUTH_TOKEN
  fi
fi
if [[ "${RAY_AUTH_MODE:-token}" != "disabled" ]]; then
  export RAY_AUTH_MODE=token
  if [[ -z "${RAY_AUTH_TOKEN:-}" && -z "$secret" && ! -s "${RAY_AUTH_TOKEN_PATH:-$HOME/.ray/auth_token}" ]]; then
    echo "submit.sh: warning: no auth token (RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH, ~/.ray/auth_token);" \
         "a cluster with token auth will refuse the job (run 'ray get-auth-token' on its head)" >&2
  fi
fi

if [[ " $* " != *" --root "* ]]; then
  echo "submit.sh: warning: no --root; a relative root in $pipeline lands in the job's temporary working dir" \
       "on the head: pass --root /mnt/shared/runs (a shared volume) or s3://BUCKET/runs" >&2
fi

stem="$(basename "$pipeline" .toml)"
submission_id="sqs-${stem}-$(date +%Y%m%d-%H%M%S)"
# .gitignore'd paths (.venv, runs, *.zarr) are left out by Ray itself; these are the rest worth skipping.
runtime_env='{"excludes": [".git", ".venv*", "runs", "out", "*.zarr", "__pycache__"]}'
# `python -m sqs.cli` (not the `sqs` script) runs the shipped code on the head, as the stage tasks do.
cmd=(ray job submit --address "$address" --working-dir . --submission-id "$submission_id"
     --entrypoint-num-cpus 0 --runtime-env-json "$runtime_env")
[[ -n "$wait_flag" ]] && cmd+=("$wait_flag")
cmd+=(-- python -m sqs.cli run "$pipeline" "$@")

check_cmd=("${PYTHON:-python}" -m sqs.cli capacity --address "$address" "$pipeline" "$@")
[[ -n "$cluster_file" ]] && check_cmd+=(--cluster-file "$cluster_file")

if [[ $dry_run -eq 1 ]]; then
  [[ $check -eq 1 ]] && { printf '# check: '; printf '%q ' "${check_cmd[@]}"; echo; }
  printf '%q ' "${cmd[@]}"; echo
  exit 0
fi
if [[ $check -eq 1 ]]; then
  set +e
  "${check_cmd[@]}"
  rc=$?
  set -e
  case $rc in
    0) ;;
    3) echo "submit.sh: the cluster at $address refused the auth token; run 'ray get-auth-token' on its head and" \
            "put the token in RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH or ~/.ray/auth_token (KubeRay: --k8s-secret NAME)" >&2
       exit 3 ;;
    4) echo "submit.sh: not submitted: the cluster lacks what the pipeline asks (above); --cluster-file FILE checks" \
            "an autoscaling cluster against the most it can start, --no-check submits anyway" >&2
       exit 4 ;;
    *) echo "submit.sh: could not check the cluster's resources (above); --no-check submits without the check" >&2
       exit 1 ;;
  esac
fi
echo "submit.sh: job $submission_id to $address; follow: ray job logs -f --address $address $submission_id" >&2
retry_s="${SQS_SUBMIT_RETRY_S:-120}"
[[ "$retry_s" =~ ^[0-9]+$ ]] || die "SQS_SUBMIT_RETRY_S must be a whole number of seconds, not '$retry_s'"
errors="$(mktemp)"
trap 'rm -f "$errors"' EXIT
deadline=$((SECONDS + retry_s)) delay=1
while :; do
  set +e
  # stderr through tee (to the terminal and to $errors), stdout straight on; the pipeline waits for the tee
  { "${cmd[@]}" 2>&1 1>&3 3>&- | tee "$errors" >&2; } 3>&1
  rc=${PIPESTATUS[0]}
  set -e
  if [[ $rc -eq 0 ]] || ! grep -q "No available agent to submit job" "$errors"; then
    exit $rc
  fi
  if (( SECONDS + delay > deadline )); then
    echo "submit.sh: the cluster at $address still had no job agent after ${retry_s} s (SQS_SUBMIT_RETRY_S);" \
         "is its dashboard agent running? ('ray status' on the head)" >&2
    exit $rc
  fi
  echo "submit.sh: the cluster at $address has no job agent up yet; retrying in ${delay} s" >&2
  sleep "$delay"
  delay=$((delay * 2 > 30 ? 30 : delay * 2))
done
