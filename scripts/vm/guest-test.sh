#!/bin/bash
# The checks of vcan-vm-test, run inside the VM, chrooted into the host's root
# (read-only 9p) with vcan0 and vcan1 up. Every output goes to $RIG_OUT (a
# writable share the host keeps), one line per check to $RIG_OUT/checks.txt, and
# the verdict to $RIG_OUT/result ("PASS ..." or "FAIL <failed checks>").
#
# Each Python start costs seconds under emulation, so the processes run in waves:
#   1. candump -l, rig log, rig tcu, rig observe on vcan0 (plus the python-can
#      probe on vcan1 and `rig --help`), then two short rig excite experiments
#      (MPC, APC), each recorded by its own candump -l as well;
#   2. rig replay of the MPC candump file onto vcan0 and canplayer of the rig log
#      onto vcan1, each recorded by candump;
# and the comparisons are awk, no Python. rig identify and rig observe --log read
# the candump files on the host afterwards (scripts/vcan-vm-test). Everything ends by $RIG_DEADLINE
# (seconds of guest uptime), so a slow step is a FAIL with a reason, not a kill.
set -uo pipefail
export PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 MPLBACKEND=Agg
export MPLCONFIGDIR=$TMPDIR/mpl NUMBA_CACHE_DIR=$TMPDIR/numba NUMBA_CPU_NAME=generic
mkdir -p "$HOME" "$MPLCONFIGDIR" "$NUMBA_CACHE_DIR"
# The host compiled the plant kernel into .vm/numba for a generic x86-64 (as
# NUMBA_CPU_NAME here) and built matplotlib's font cache into .vm/mpl; both need
# their directory writable, hence the copies.
[ -d "$RIG_ROOT/.vm/numba" ] && cp -a "$RIG_ROOT/.vm/numba/." "$NUMBA_CACHE_DIR/"
[ -d "$RIG_ROOT/.vm/mpl" ] && cp -a "$RIG_ROOT/.vm/mpl/." "$MPLCONFIGDIR/"
# python-can imports asammdf (and with it pandas and sympy) on every `import can`
# when it is installed: ~50 s per process under emulation. MF4 is not exercised
# here, so hide that optional package from the guest's Python processes.
SHIM=$TMPDIR/no-asammdf
mkdir -p "$SHIM"
echo 'raise ImportError("asammdf is hidden in the vcan VM test (import cost under emulation)")' >"$SHIM/asammdf.py"
export PYTHONPATH=$SHIM
PY=$RIG_VENV/bin/python
RIG=$RIG_VENV/bin/rig
CANUTILS=$RIG_ROOT/.vm/root/usr/bin
O=$RIG_OUT
CHECKS=$O/checks.txt
: >"$CHECKS"

# --- what the rig steps run (one place to change flags) -----------------------
BUS=(-i socketcan -c vcan0)
# Two short experiments: rig identify needs an MPC log (SOL at 100 %) and an APC
# log (PCSV at 10 %), each recorded by its own `candump -l`.
MPC_PRESET=(mpc-slow --duration 3)
APC_PRESET=(apc-slow --duration 3)
TCU_ARGS=(--clock lockstep)
EXCITE_ARGS=(--clock lockstep --timeout 10 --no-progress)  # answers are slow under emulation
REQUIRED="tcu log excite observe identify replay"

uptime_s() { cut -d' ' -f1 /proc/uptime; }
log() { echo "guest [$(uptime_s) s]: $*"; }
pass() { echo "ok   $1${2:+: $2}" >>"$CHECKS"; log "ok   $1${2:+: $2}"; }
failed() { echo "FAIL $1: $2" >>"$CHECKS"; log "FAIL $1: $2"; }
now() { date +%s.%N; }
since() { awk -v a="$1" -v b="$(now)" 'BEGIN {printf "%.1f", b - a}'; }
# Whole seconds left before the deadline (at least 1, so `timeout` still runs).
left() { local up; up=$(uptime_s); up=${up%.*}; echo $((RIG_DEADLINE - up > 1 ? RIG_DEADLINE - up : 1)); }
# The last lines of an output file, joined, for a one-line reason.
tail1() { tail -n "${2:-1}" "$1" 2>/dev/null | tr '\n' ' ' | cut -c1-400; }
# Why a command ended with exit status $1 (124 is timeout's).
why() { if [ "$1" = 124 ]; then echo "still running at the deadline (killed)"; else echo "exit $1"; fi; }

# Lowest MemAvailable (MiB) seen, sampled every 2 s with builtins only, so that
# a run slowed by page-cache eviction (re-reads over 9p) shows in the log.
sample_memory() {
    local key value unit low=999999
    while :; do
        while read -r key value unit; do
            [ "$key" = MemAvailable: ] && { [ $((value / 1024)) -lt "$low" ] && low=$((value / 1024)); break; }
        done </proc/meminfo
        echo "$low" >"$TMPDIR/mem-low"
        sleep 2
    done
}
sample_memory &
sampler=$!

finish() {
    local fails total
    kill "$sampler" 2>/dev/null
    log "memory: lowest MemAvailable $(cat "$TMPDIR/mem-low" 2>/dev/null) MiB of $(awk '/^MemTotal/ {print int($2 / 1024)}' /proc/meminfo) MiB; $(awk '/^(pgsteal_kswapd|pgsteal_direct|pgmajfault) / {printf "%s %s ", $1, $2}' /proc/vmstat)"
    fails=$(grep -c '^FAIL' "$CHECKS")
    total=$(wc -l <"$CHECKS")
    if [ "$fails" = 0 ]; then
        echo "PASS all $total checks" >"$O/result"
    else
        echo "FAIL $fails of $total checks: $(grep '^FAIL' "$CHECKS" | sed 's/^FAIL //' | cut -d: -f1 | paste -sd ' ' -)" >"$O/result"
    fi
    log "checks:"
    cat "$CHECKS"
    exit 0
}

# One experiment: `candump -l` into $O/candump-$1/ while `rig excite` sends the
# preset given after the name; sets $dumpfile. Returns non-zero if excite failed.
experiment() {
    local name=$1 t pid excite_rc
    shift
    mkdir -p "$O/candump-$name"
    (cd "$O/candump-$name" && exec "$CANUTILS/candump" -l vcan0) >"$O/candump-$name.out" 2>&1 &
    pid=$!
    sleep 0.3
    t=$(now)
    timeout "$(left)" "$RIG" excite "${BUS[@]}" "$@" "${EXCITE_ARGS[@]}" >"$O/rig-excite-$name.out" 2>&1
    excite_rc=$?
    sleep 0.5    # the last answers and observer outputs
    stop "$pid"
    dumpfile=$(ls "$O/candump-$name"/candump-*.log 2>/dev/null | head -n1)
    if [ "$excite_rc" = 0 ]; then
        pass "excite-$name" "rig excite $* ${EXCITE_ARGS[*]} in $(since "$t") s: $(tail1 "$O/rig-excite-$name.out")"
    else
        failed "excite-$name" "rig excite $*: $(why $excite_rc): $(tail1 "$O/rig-excite-$name.out" 2)"
        return 1
    fi
}

# Wait until process $1 holds a socket (python-can binds its CAN socket in the
# bus constructor). Prints "ready", "exited" or "timeout" (the deadline).
wait_socket() {
    local pid=$1
    while [ "$(left)" -gt 1 ]; do
        kill -0 "$pid" 2>/dev/null || { echo exited; return; }
        ls -l "/proc/$pid/fd" 2>/dev/null | grep -q 'socket:' && { echo ready; return; }
        sleep 0.2
    done
    echo timeout
}

# Stop a background process with SIGTERM and reap it; its exit status goes to $rc.
stop() {
    kill -TERM "$1" 2>/dev/null
    wait "$1"
    rc=$?
}

# "ID#DATA" of every frame of a candump-format log, in order.
frames_of() { awk '$1 ~ /^\(/ {print $3}' "$1"; }
# Frames (ID#DATA) of a candump-format log, sorted: the multiset to compare.
sorted_frames() { frames_of "$1" | LC_ALL=C sort; }
# "ID#DATA µs" per frame, sorted by frame then time; timestamps as integer µs
# (exact in awk's doubles).
keyed() { awk '$1 ~ /^\(/ {t = substr($1, 2, length($1) - 2); sub(/\./, "", t); print $3, t}' "$1" | LC_ALL=C sort -k1,1 -k2,2n; }
# Frames of one CAN id (hex, as candump prints it) in a candump-format log.
count_id() { awk -v id="$2" '{split($3, f, "#"); if (f[1] == id) n++} END {print n + 0}' "$1"; }
# Frame id of a DBC message, in candump's spelling (3 hex digits).
dbc_id() {
    local dbc
    dbc=$(ls "$RIG_ROOT"/dbc/*.dbc 2>/dev/null | head -n1)
    [ -n "$dbc" ] || return 1
    awk -v name="$1:" '$1 == "BO_" && $3 == name {printf "%03X\n", $2; found = 1} END {exit !found}' "$dbc"
}

SUBCOMMANDS=""
have() { case " $SUBCOMMANDS " in *" $1 "*) return 0 ;; esac; return 1; }
# Record a FAIL for a step whose subcommand is missing; returns 1 then.
need() {
    local step=$1 cmd
    shift
    for cmd in "$@"; do
        have "$cmd" || { failed "$step" "not run: rig has no '$cmd' subcommand"; return 1; }
    done
}

log "chroot into the host root, venv $RIG_VENV, deadline at ${RIG_DEADLINE} s"

# --- wave 1: interpreter, python-can probe, rig --help, the bus daemons ----------
t=$(now)
if "$PY" -c pass; then pass python-start "bare interpreter $(since "$t") s"; else failed python-start "$PY does not run"; finish; fi

t_wave1=$(now)
# The probe and `rig --help` are off the critical path: niced, so that the
# daemons (the observer above all) get the CPU first.
nice -n 10 "$PY" - >"$O/python-can-probe.txt" 2>&1 <<'EOF' &
import time
t0 = time.perf_counter()
import can
t1 = time.perf_counter()
with can.Bus(interface="socketcan", channel="vcan1") as tx, \
        can.Bus(interface="socketcan", channel="vcan1") as rx:
    sent = can.Message(arbitration_id=0x123, data=bytes.fromhex("0011223344556677"), is_extended_id=False)
    tx.send(sent)
    got = rx.recv(timeout=2.0)
    assert got is not None, "no frame received on vcan1"
    assert (got.arbitration_id, bytes(got.data)) == (0x123, bytes(sent.data)), f"got {got}"
print(f"python-can {can.__version__} socketcan: sent and received 123#0011223344556677 "
      f"(import can {t1 - t0:.1f} s, roundtrip {time.perf_counter() - t1:.2f} s)")
EOF
probe=$!
timeout "$(left)" nice -n 10 "$RIG" --help >"$O/rig-help.txt" 2>&1 &
help=$!

# The whole session, for the comparison with rig log.
mkdir -p "$O/candump"
(cd "$O/candump" && exec "$CANUTILS/candump" -l vcan0) >"$O/candump.out" 2>&1 &
dump=$!
"$RIG" log "${BUS[@]}" -o "$O/rig.log" >"$O/rig-log.out" 2>&1 &
pid_log=$!
"$RIG" tcu "${BUS[@]}" "${TCU_ARGS[@]}" >"$O/rig-tcu.out" 2>&1 &
pid_tcu=$!
"$RIG" observe "${BUS[@]}" >"$O/rig-observe.out" 2>&1 &
pid_observe=$!

"$CANUTILS/candump" -n 1 -L vcan1 >"$O/candump-probe.log" 2>&1 &
probe_dump=$!
sleep 0.3
"$CANUTILS/cansend" vcan1 321#CAFEBABE
wait "$probe_dump"
if grep -q ' vcan1 321#CAFEBABE$' "$O/candump-probe.log"; then
    pass can-utils "cansend -> candump: $(cat "$O/candump-probe.log")"
else
    failed can-utils "candump did not see cansend's frame: $(tail1 "$O/candump-probe.log")"
fi

wait "$help"
rc=$?
if [ "$rc" = 0 ]; then
    # argparse lists the subcommands as indented "name  help" lines.
    SUBCOMMANDS=$(awk '/^subcommands:/ {on = 1; next} on && /^    [a-z]/ {print $1}' "$O/rig-help.txt" | paste -sd ' ' -)
    pass rig-help "subcommands: $SUBCOMMANDS (rig --help $(since "$t_wave1") s)"
else
    failed rig-help "rig --help: $(why $rc): $(tail1 "$O/rig-help.txt" 3)"
fi
for cmd in $REQUIRED; do
    have "$cmd" || failed "rig-$cmd" "rig has no '$cmd' subcommand"
done

wait "$probe"
rc=$?
if [ "$rc" = 0 ]; then
    pass python-can-socketcan "$(tail1 "$O/python-can-probe.txt"), process $(since "$t_wave1") s"
else
    failed python-can-socketcan "$(why $rc): $(tail1 "$O/python-can-probe.txt")"
fi

running=""
declare -A ready=([log]=0 [tcu]=0 [observe]=0) awaited=()
# Wait for daemon $1 to open vcan0; records a FAIL if it exits or misses the deadline.
await_daemon() {
    local name=$1 pid_var=pid_$1 pid
    pid=${!pid_var}
    have "$name" && [ -z "${awaited[$name]:-}" ] || return 1
    awaited[$name]=1
    case $(wait_socket "$pid") in
    ready)
        log "rig $name listening on vcan0 after $(since "$t_wave1") s"
        ready[$name]=1
        running+=" $name" ;;
    exited)
        wait "$pid"
        failed "rig-$name" "exited ($?) before opening vcan0: $(tail1 "$O/rig-$name.out" 2)"
        return 1 ;;
    timeout)
        failed "rig-$name" "had not opened vcan0 by the deadline: $(tail1 "$O/rig-$name.out" 2)"
        running+=" $name"
        return 1 ;;
    esac
}

# The MPC experiment starts as soon as the TCU and the logger listen; the
# observer (the slowest to start) must listen through the whole APC experiment.
excited=0
await_daemon log
await_daemon tcu
if need excite excite tcu log && [ "${ready[tcu]}" = 1 ] && [ "${ready[log]}" = 1 ]; then
    if experiment mpc "${MPC_PRESET[@]}"; then
        mpc_log=$dumpfile
        await_daemon observe
        if experiment apc "${APC_PRESET[@]}"; then
            apc_log=$dumpfile
            excited=1
        fi
    fi
else
    have excite && failed excite "not run: rig tcu and rig log are not both listening on vcan0"
fi
await_daemon observe    # reported even when no experiment ran

# Producers first, the logger last, so that it records every frame candump sees.
for name in observe tcu log; do
    case " $running " in *" $name "*) ;; *) continue ;; esac
    pid_var=pid_$name
    pid=${!pid_var}
    if ! kill -0 "$pid" 2>/dev/null; then
        wait "$pid"
        failed "rig-$name" "exited ($?) before it was stopped: $(tail1 "$O/rig-$name.out" 2)"
        continue
    fi
    stop "$pid"
    if { [ "$rc" = 0 ] || [ "$rc" = 143 ]; } && ! grep -q Traceback "$O/rig-$name.out"; then
        pass "rig-$name" "stopped by SIGTERM (exit $rc): $(tail1 "$O/rig-$name.out")"
    else
        failed "rig-$name" "exit $rc on SIGTERM: $(tail1 "$O/rig-$name.out" 2)"
    fi
done
stop "$dump"
session_log=$(ls "$O"/candump/candump-*.log 2>/dev/null | head -n1)
log "wave 1 done after $(since "$t_wave1") s"

if [ "$excited" = 0 ] || [ ! -s "$session_log" ] || [ ! -s "$O/rig.log" ]; then
    failed logs "no experiments recorded (rig excite did not run through), so nothing to compare, identify, observe or replay"
    finish
fi

# --- wave 2: the MPC candump file into rig replay, the rig log into canplayer --
# (rig identify and rig observe --log, which touch no bus, read the candump files
# on the host afterwards.) The comparisons of wave 1's recordings run meanwhile.
t_wave2=$(now)
if need replay replay; then
    "$CANUTILS/candump" -L vcan0 >"$O/replayed.log" &
    replay_dump=$!
    timeout "$(left)" "$RIG" replay "$mpc_log" "${BUS[@]}" >"$O/rig-replay.out" 2>&1 &
    pid_replay=$!
fi
"$CANUTILS/candump" -L vcan1 >"$O/canplayer.log" &
player_dump=$!
sleep 0.3
t_player=$(now)
# Original timing, idle gaps cut to 1 s. (Faster, with -t -g 1, candump on the
# emulated CPU falls behind and its socket drops frames.)
"$CANUTILS/canplayer" -I "$O/rig.log" -s 1 vcan1=vcan0 >"$O/canplayer.out" 2>&1 &
pid_player=$!

# While those start, compare what wave 1 recorded.
# Both record the kernel's receive timestamp of each frame (SO_TIMESTAMP /
# SO_TIMESTAMPNS), so every frame must appear in both with the same timestamp, to
# the 1 µs of the candump format. Frames sent from the two vCPUs at nearly the
# same time can reach two sockets in a different order, so frames are paired by
# content (ID#DATA, E2E counter included) and then time, not by line.
n_dump=$(frames_of "$session_log" | wc -l)
n_rig=$(frames_of "$O/rig.log" | wc -l)
only_dump=$(LC_ALL=C comm -23 <(sorted_frames "$session_log") <(sorted_frames "$O/rig.log") | wc -l)
only_rig=$(LC_ALL=C comm -13 <(sorted_frames "$session_log") <(sorted_frames "$O/rig.log") | wc -l)
reordered=$(diff <(frames_of "$session_log") <(frames_of "$O/rig.log") | grep -c '^<')
if [ "$only_dump" = 0 ] && [ "$only_rig" = 0 ]; then
    pass logs-frames "candump -l and rig log recorded the same $n_dump frames ($reordered reached the two sockets in another order)"
    read -r n_paired max_dt < <(paste -d' ' <(keyed "$session_log") <(keyed "$O/rig.log") \
        | awk '{d = $2 - $4; if (d < 0) d = -d; if (d > m) m = d; n++} END {printf "%d %d\n", n, m}')
    if [ "$max_dt" -le 1 ]; then
        pass logs-timestamps "same timestamps: max |t_candump - t_rig| = $max_dt µs over $n_paired frames"
    else
        failed logs-timestamps "max |t_candump - t_rig| = $max_dt µs over $n_paired frames"
    fi
else
    failed logs-frames "candump -l has $n_dump frames, rig log $n_rig: $only_dump only in candump (first $(LC_ALL=C comm -23 <(sorted_frames "$session_log") <(sorted_frames "$O/rig.log") | head -n1)), $only_rig only in rig log"
    failed logs-timestamps "not compared: the frames differ"
fi
n_reported=$(sed -n 's/^rig log: \([0-9]*\) frames recorded.*/\1/p' "$O/rig-log.out" | tail -n1)
if [ "$n_reported" = "$n_rig" ]; then
    pass logs-count "rig log reported ${n_reported} frames, its file holds ${n_rig}"
else
    failed logs-count "rig log reported '${n_reported}' frames, its file holds ${n_rig}"
fi

if id_cmd=$(dbc_id HIL_DutyCmd) && id_p=$(dbc_id TCU_Pressure) && id_obs=$(dbc_id OBS_Pressure); then
    n_cmd=$(count_id "$session_log" "$id_cmd")
    n_p=$(count_id "$session_log" "$id_p")
    n_obs=$(count_id "$session_log" "$id_obs")
    if [ "$n_cmd" -gt 0 ] && [ "$n_p" = "$n_cmd" ]; then
        pass lockstep "$n_cmd HIL_DutyCmd answered by $n_p TCU_Pressure"
    else
        failed lockstep "$n_cmd HIL_DutyCmd but $n_p TCU_Pressure"
    fi
    # The observer listened through the whole APC experiment.
    n_p_apc=$(count_id "$apc_log" "$id_p")
    n_obs_apc=$(count_id "$apc_log" "$id_obs")
    if [ "${ready[observe]}" = 1 ] && [ "$n_p_apc" -gt 0 ] && [ "$n_obs_apc" = "$n_p_apc" ]; then
        pass observer-live "one OBS_Pressure per TCU_Pressure in the APC experiment ($n_obs_apc; $n_obs in the session)"
    else
        failed observer-live "$n_p_apc TCU_Pressure but $n_obs_apc OBS_Pressure in the APC experiment"
    fi
else
    failed dbc "no dbc/*.dbc naming HIL_DutyCmd, TCU_Pressure and OBS_Pressure"
fi

wait "$pid_player"
rc=$?
t_player=$(since "$t_player")
sleep 0.2
stop "$player_dump"
if [ "$rc" != 0 ]; then
    failed canplayer "canplayer rejected the rig log (exit $rc): $(tail1 "$O/canplayer.out" 2)"
elif cmp -s <(frames_of "$O/rig.log") <(frames_of "$O/canplayer.log"); then
    pass canplayer "canplayer -I rig.log -s 1 put all $n_rig frames on vcan1 in $t_player s (recorded by candump)"
else
    failed canplayer "canplayer sent $(frames_of "$O/canplayer.log" | wc -l) of the $n_rig frames of the rig log"
fi

if [ -n "${pid_replay:-}" ]; then
    wait "$pid_replay"
    rc=$?
    sleep 0.2
    stop "$replay_dump"
    if [ "$rc" != 0 ]; then
        failed replay "rig replay of the MPC candump file: $(why $rc): $(tail1 "$O/rig-replay.out" 2)"
    elif cmp -s <(sorted_frames "$mpc_log") <(sorted_frames "$O/replayed.log"); then
        pass replay "rig replay of the MPC candump file put all $(frames_of "$mpc_log" | wc -l) frames on vcan0: $(tail1 "$O/rig-replay.out")"
    else
        failed replay "rig replay sent $(frames_of "$O/replayed.log" | wc -l) of the $(frames_of "$mpc_log" | wc -l) frames of the MPC candump file: $(tail1 "$O/rig-replay.out" 2)"
    fi
fi
log "wave 2 done after $(since "$t_wave2") s"
finish
