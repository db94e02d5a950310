#!/usr/bin/env bash
# Builds one fuzz target with sanitizer coverage on stable Rust and fuzzes it.
#   ./run.sh TARGET SECONDS [extra libFuzzer flags…]
# TARGET: decoder, text_decoder, captures_csv, rig, protocol, bundle, exclusions.
# The corpus grows in corpus/TARGET (only the seed files there are in git), crashes land in
# artifacts/TARGET/. One process, one job: the machines have two cores.
# Environment: CARGO_TARGET_DIR (default: fuzz/target), MAX_LEN (default per target),
# RSS_LIMIT_MB (default 2048), TIMEOUT (seconds per input, default 10).
# To reproduce an input:  ./run.sh TARGET 0 artifacts/TARGET/crash-…
# To minimise one:        ./run.sh TARGET 60 -minimize_crash=1 artifacts/TARGET/crash-…
set -euo pipefail

if [[ $# -lt 2 ]]; then
    echo "usage: $0 TARGET SECONDS [libFuzzer flags or inputs…]" >&2
    exit 2
fi
target=$1
seconds=$2
shift 2

here=$(cd "$(dirname "$0")" && pwd)
cd "$here"
[[ -f fuzz_targets/$target.rs ]] || { echo "no target fuzz_targets/$target.rs" >&2; exit 2; }

triple=$(rustc -vV | sed -n 's/^host: //p')
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$here/target}
export RUSTFLAGS="-Cpasses=sancov-module \
 -Cllvm-args=-sanitizer-coverage-level=4 \
 -Cllvm-args=-sanitizer-coverage-inline-8bit-counters \
 -Cllvm-args=-sanitizer-coverage-pc-table \
 -Cllvm-args=-sanitizer-coverage-trace-compares \
 --cfg fuzzing -Cdebug-assertions -Coverflow-checks -Cdebuginfo=1"
# --target: RUSTFLAGS then apply to the target's crates only, not to build scripts.
cargo build --release --target "$triple" --bin "$target"
bin=$CARGO_TARGET_DIR/$triple/release/$target

case $target in
    decoder | text_decoder | captures_csv | rig | protocol | bundle) default_len=8192 ;;
    *) default_len=4096 ;;
esac
max_len=${MAX_LEN:-$default_len}

mkdir -p "corpus/$target" "artifacts/$target"
dict=()
[[ -f dict/$target.dict ]] && dict=(-dict="dict/$target.dict")

# Given inputs (files) run them once instead of fuzzing.
inputs=()
flags=()
for a in "$@"; do
    if [[ $a == -* ]]; then flags+=("$a"); else inputs+=("$a"); fi
done
if [[ ${#inputs[@]} -gt 0 ]]; then
    exec "$bin" -max_total_time="$seconds" -artifact_prefix="artifacts/$target/" \
        "${dict[@]}" "${flags[@]}" "${inputs[@]}"
fi

exec "$bin" "corpus/$target" \
    -max_total_time="$seconds" \
    -max_len="$max_len" \
    -rss_limit_mb="${RSS_LIMIT_MB:-2048}" \
    -timeout="${TIMEOUT:-10}" \
    -artifact_prefix="artifacts/$target/" \
    -print_final_stats=1 \
    "${dict[@]}" "${flags[@]}"
