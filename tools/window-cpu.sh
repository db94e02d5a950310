#!/usr/bin/env bash
# Window cost: how much of one core the release workbench uses under Xvfb, per scenario.
#
#   tools/window-cpu.sh [idle|protocol|fit]...     (default: all three)
#
# Each scenario starts its own Xvfb on a free display and the release binary
# (${MAGCAL_BIN:-${CARGO_TARGET_DIR:-target}/release/magcal}) with a fresh HOME, so no saved
# window state or last session is used; waits WARMUP_S (default 5) for the window to settle,
# then samples utime + stime from /proc/PID/stat over MEASURE_S (default 20) seconds and
# prints the percentage of one core. Scenarios:
#   idle      no session, no source: the Start screen
#   protocol  a simulated session open on the Protocol screen, the simulator streaming at
#             100 frames/s
#   fit       the same session on the Fit screen while a 5000-iteration paper fit runs; also
#             prints the window's own frame rate during the fit (its log line "the UI drew …")
# Everything it starts (Xvfb, the app) is killed when it exits, also on Ctrl+C or an error.
set -euo pipefail

BIN=${MAGCAL_BIN:-${CARGO_TARGET_DIR:-target}/release/magcal}
WARMUP_S=${WARMUP_S:-5}
MEASURE_S=${MEASURE_S:-20}
FIT_TIMEOUT_S=${FIT_TIMEOUT_S:-600}
SCENARIOS=("$@")
[[ ${#SCENARIOS[@]} -gt 0 ]] || SCENARIOS=(idle protocol fit)

if [[ ! -x $BIN ]]; then
    echo "no release binary at $BIN: build it with cargo build --release" >&2
    exit 2
fi
command -v Xvfb >/dev/null || { echo "Xvfb is not installed (apt-get install xvfb)" >&2; exit 2; }

WORK=$(mktemp -d)
PIDS=()
cleanup() {
    for pid in "${PIDS[@]}"; do
        kill "$pid" 2>/dev/null || true
    done
    for pid in "${PIDS[@]}"; do
        wait "$pid" 2>/dev/null || true
    done
    rm -rf "$WORK"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# utime + stime of a process, in clock ticks (fields 14 and 15, counted after the ")" that
# ends the command name, which may hold spaces).
cpu_ticks() {
    local stat
    stat=$(cat "/proc/$1/stat") || return 1
    stat=${stat##*) }
    # shellcheck disable=SC2086
    set -- $stat
    echo $((${12} + ${13}))
}

start_xvfb() {
    local n
    for n in $(seq 90 199); do
        if [[ ! -e /tmp/.X$n-lock && ! -e /tmp/.X11-unix/X$n ]]; then
            Xvfb ":$n" -screen 0 1280x800x24 -nolisten tcp >"$WORK/xvfb-$n.log" 2>&1 &
            XVFB_PID=$!
            PIDS+=("$XVFB_PID")
            for _ in $(seq 100); do
                [[ -e /tmp/.X11-unix/X$n ]] && { DISPLAY_NUM=$n; return 0; }
                sleep 0.1
            done
            echo "Xvfb :$n did not start: $(cat "$WORK/xvfb-$n.log")" >&2
            return 1
        fi
    done
    echo "no free X display in :90 … :199" >&2
    return 1
}

session=""
make_session() {
    if [[ -z $session ]]; then
        session="$WORK/session"
        "$BIN" simulate --out "$session" --seed 1 >/dev/null
    fi
}

run_scenario() {
    local name=$1 args=()
    case $name in
        idle) ;;
        protocol) make_session; args=("$session" --view protocol --simulate 100) ;;
        fit) make_session; args=("$session" --view fit --fit paper --iterations 5000) ;;
        *) echo "unknown scenario $name (idle, protocol, fit)" >&2; return 2 ;;
    esac
    start_xvfb
    local home="$WORK/home-$name" log="$WORK/$name.log"
    mkdir -p "$home"
    HOME=$home XDG_DATA_HOME=$home/.local/share XDG_CONFIG_HOME=$home/.config \
        DISPLAY=":$DISPLAY_NUM" "$BIN" gui "${args[@]}" 2>"$log" >/dev/null &
    local app=$!
    PIDS+=("$app")
    sleep "$WARMUP_S"
    kill -0 "$app" 2>/dev/null || { echo "$name: the app exited: $(tail -5 "$log")" >&2; return 1; }
    local hz t0 t1
    hz=$(getconf CLK_TCK)
    t0=$(cpu_ticks "$app")
    sleep "$MEASURE_S"
    t1=$(cpu_ticks "$app")
    awk -v d=$((t1 - t0)) -v hz="$hz" -v s="$MEASURE_S" -v n="$name" \
        'BEGIN { printf "%-9s %6.1f %% of a core over %d s\n", n, 100 * d / hz / s, s }'
    if [[ $name == fit ]]; then
        local waited=0
        until grep -q "fit done\|fit failed" "$log" || ((waited >= FIT_TIMEOUT_S)); do
            sleep 1
            waited=$((waited + 1))
        done
        grep -o "fit done.*\|fit failed.*" "$log" | sed 's/^/          /' || echo "          the fit did not end within ${FIT_TIMEOUT_S} s"
    fi
    kill "$app" 2>/dev/null || true
    wait "$app" 2>/dev/null || true
    kill "$XVFB_PID" 2>/dev/null || true
    wait "$XVFB_PID" 2>/dev/null || true
}

echo "load before: $(uptime)"
for s in "${SCENARIOS[@]}"; do
    run_scenario "$s"
done
echo "load after:  $(uptime)"
