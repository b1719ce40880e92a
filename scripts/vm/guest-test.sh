#!/bin/bash
# The checks of vcan-vm-test, run inside the VM, chrooted into the host's root
# (read-only 9p) with vcan0 and vcan1 up. Every output goes to $RIG_OUT (a
# writable share the host keeps), one line per check to $RIG_OUT/checks.txt, and
# the verdict to $RIG_OUT/result ("PASS ..." or "FAIL <failed checks>").
#
# Each Python start costs seconds under emulation, so the processes run in waves:
#   1. candump -l, rig log, rig tcu, rig observe on vcan0 (plus the python-can
#      probe on vcan1 and `rig --help`), then rig excite once the daemons listen;
#   2. rig identify and rig observe --log on the candump file, rig replay of the
#      candump file onto vcan0, canplayer of the rig log onto vcan1, each
#      recorded by candump;
#   3. comparisons in awk, no Python.
set -uo pipefail
export PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 MPLBACKEND=Agg
export MPLCONFIGDIR=$TMPDIR/mpl NUMBA_CACHE_DIR=$TMPDIR/numba
mkdir -p "$HOME" "$MPLCONFIGDIR" "$NUMBA_CACHE_DIR"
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
PRESET=(mpc-slow --duration 3)              # rig excite: a short preset
TCU_ARGS=(--clock lockstep)
EXCITE_ARGS=(--clock lockstep)
IDENTIFY_ARGS=()
REQUIRED="tcu log excite observe identify replay"
READY_TIMEOUT=150                           # s for a daemon to open its CAN socket
STEP_TIMEOUT=150                            # s for any one rig command

uptime_s() { cut -d' ' -f1 /proc/uptime; }
log() { echo "guest [$(uptime_s) s]: $*"; }
pass() { echo "ok   $1${2:+: $2}" >>"$CHECKS"; log "ok   $1${2:+: $2}"; }
failed() { echo "FAIL $1: $2" >>"$CHECKS"; log "FAIL $1: $2"; }
now() { date +%s.%N; }
since() { awk -v a="$1" -v b="$(now)" 'BEGIN {printf "%.1f", b - a}'; }
# Last line of a command's output, for a one-line reason.
tail1() { tail -n "${2:-1}" "$1" 2>/dev/null | tr '\n' ' ' | cut -c1-300; }

finish() {
    local fails total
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

# Wait until process $1 holds a socket (python-can binds its CAN socket in the
# bus constructor). Prints "ready", "exited" or "timeout".
wait_socket() {
    local pid=$1 deadline=$(($(date +%s) + READY_TIMEOUT))
    while [ "$(date +%s)" -lt "$deadline" ]; do
        kill -0 "$pid" 2>/dev/null || { echo exited; return; }
        ls -l "/proc/$pid/fd" 2>/dev/null | grep -q 'socket:' && { echo ready; return; }
        sleep 0.2
    done
    echo timeout
}

# Stop a daemon with SIGTERM; its exit status goes to $rc.
stop() {
    kill -TERM "$1" 2>/dev/null
    wait "$1"
    rc=$?
}

# "ID#DATA" of every frame of a candump-format log, in order.
frames_of() { awk '{print $3}' "$1"; }
# Frames of one CAN id (hex, as candump prints it) in a candump-format log.
count_id() { awk -v id="$2" '{split($3, f, "#"); if (f[1] == id) n++} END {print n + 0}' "$1"; }

# Frame id of a DBC message, in candump's spelling (3 hex digits).
dbc_id() {
    local dbc
    dbc=$(ls "$RIG_ROOT"/dbc/*.dbc 2>/dev/null | head -n1)
    [ -n "$dbc" ] || return 1
    awk -v name="$1:" '$1 == "BO_" && $3 == name {printf "%03X\n", $2; found = 1} END {exit !found}' "$dbc"
}

have() { case " $SUBCOMMANDS " in *" $1 "*) return 0 ;; esac; return 1; }
# Record a FAIL for a step whose subcommand is missing; returns 1 then.
need() {
    local step=$1 cmd
    shift
    for cmd in "$@"; do
        have "$cmd" || { failed "$step" "not run: rig has no '$cmd' subcommand"; return 1; }
    done
}

log "chroot into the host root, venv $RIG_VENV"

# --- wave 1: interpreter, python-can probe, rig --help, the bus daemons ----------
t=$(now)
if "$PY" -c pass; then pass python-start "bare interpreter $(since "$t") s"; else failed python-start "$PY does not run"; finish; fi

t_wave1=$(now)
"$PY" - >"$O/python-can-probe.txt" 2>&1 <<'EOF' &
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
"$RIG" --help >"$O/rig-help.txt" 2>&1 &
help=$!

mkdir -p "$O/candump"
(cd "$O/candump" && exec "$CANUTILS/candump" -l vcan0) >"$O/candump.out" 2>&1 &
dump=$!
"$RIG" log "${BUS[@]}" "$O/rig.log" >"$O/rig-log.out" 2>&1 &
logger=$!
"$RIG" tcu "${BUS[@]}" "${TCU_ARGS[@]}" >"$O/rig-tcu.out" 2>&1 &
tcu=$!
"$RIG" observe "${BUS[@]}" >"$O/rig-observe.out" 2>&1 &
observer=$!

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

if wait "$help"; then
    # argparse lists the subcommands as indented "name  help" lines.
    SUBCOMMANDS=$(awk '/^subcommands:/ {on = 1; next} on && /^    [a-z]/ {print $1}' "$O/rig-help.txt" | paste -sd ' ' -)
    pass rig-help "subcommands: $SUBCOMMANDS (rig --help $(since "$t_wave1") s)"
else
    SUBCOMMANDS=""
    failed rig-help "rig --help failed: $(tail1 "$O/rig-help.txt" 3)"
fi
for cmd in $REQUIRED; do
    have "$cmd" || failed "rig-$cmd" "rig has no '$cmd' subcommand yet"
done

if wait "$probe"; then
    pass python-can-socketcan "$(tail1 "$O/python-can-probe.txt"), process $(since "$t_wave1") s"
else
    failed python-can-socketcan "$(tail1 "$O/python-can-probe.txt")"
fi

daemons_up=1
running=""
for name in log tcu observe; do
    case $name in log) pid=$logger ;; tcu) pid=$tcu ;; observe) pid=$observer ;; esac
    have "$name" || { daemons_up=0; continue; }
    case $(wait_socket "$pid") in
    ready) log "rig $name listening on vcan0 after $(since "$t_wave1") s"; running+=" $name" ;;
    exited) wait "$pid"; failed "rig-$name" "exited with $? before opening vcan0: $(tail1 "$O/rig-$name.out" 2)"; daemons_up=0 ;;
    timeout) failed "rig-$name" "did not open vcan0 within ${READY_TIMEOUT} s: $(tail1 "$O/rig-$name.out" 2)"; daemons_up=0; running+=" $name" ;;
    esac
done

if need excite excite tcu log observe && [ "$daemons_up" = 1 ]; then
    t=$(now)
    if timeout "$STEP_TIMEOUT" "$RIG" excite "${BUS[@]}" "${PRESET[@]}" "${EXCITE_ARGS[@]}" >"$O/rig-excite.out" 2>&1; then
        pass excite "rig excite ${PRESET[*]} ${EXCITE_ARGS[*]} in $(since "$t") s: $(tail1 "$O/rig-excite.out")"
    else
        failed excite "rig excite failed: $(tail1 "$O/rig-excite.out" 2)"
    fi
    sleep 0.5    # the last answers and observer outputs
fi

for name in $running; do
    case $name in log) pid=$logger ;; tcu) pid=$tcu ;; observe) pid=$observer ;; esac
    if ! kill -0 "$pid" 2>/dev/null; then
        wait "$pid"
        failed "rig-$name" "exited early with $?: $(tail1 "$O/rig-$name.out" 2)"
        continue
    fi
    stop "$pid"
    if { [ "$rc" = 0 ] || [ "$rc" = 143 ]; } && ! grep -q Traceback "$O/rig-$name.out"; then
        pass "rig-$name" "stopped by SIGTERM (exit $rc): $(tail1 "$O/rig-$name.out")"
    else
        failed "rig-$name" "exit $rc on SIGTERM: $(tail1 "$O/rig-$name.out" 2)"
    fi
done
kill -TERM "$dump" 2>/dev/null
wait "$dump"
dumpfile=$(ls "$O"/candump/candump-*.log 2>/dev/null | head -n1)
log "wave 1 done after $(since "$t_wave1") s"

if [ -z "$dumpfile" ] || [ ! -s "$dumpfile" ] || [ ! -s "$O/rig.log" ]; then
    failed logs "no frames recorded (candump: ${dumpfile:-no file}, rig log: $O/rig.log)"
    finish
fi

# --- the two recordings of the same bus: frames and timestamps ---------------
n_dump=$(wc -l <"$dumpfile")
n_rig=$(grep -c '^(' "$O/rig.log")
if cmp -s <(frames_of "$dumpfile") <(frames_of "$O/rig.log"); then
    pass logs-frames "candump -l and rig log recorded the same $n_dump frames in the same order"
else
    failed logs-frames "candump -l has $n_dump frames, rig log $n_rig; first difference: $(diff <(frames_of "$dumpfile") <(frames_of "$O/rig.log") | head -n3 | tr '\n' ' ')"
fi
# Both take the kernel's receive timestamp (SO_TIMESTAMP / SO_TIMESTAMPNS), in µs.
dt=$(paste -d' ' <(awk '{print substr($1, 2, length($1) - 2)}' "$dumpfile") \
                 <(grep '^(' "$O/rig.log" | awk '{print substr($1, 2, length($1) - 2)}') \
     | awk 'NF == 2 {d = $1 - $2; if (d < 0) d = -d; if (d > m) m = d; n++} END {printf "%d %.1f", n, m * 1e6}')
if [ "${dt% *}" = "$n_dump" ] && awk -v us="${dt#* }" 'BEGIN {exit !(us <= 1.0)}'; then
    pass logs-timestamps "max |t_candump - t_rig| = ${dt#* } µs over ${dt% *} frames"
else
    failed logs-timestamps "max |t_candump - t_rig| = ${dt#* } µs over ${dt% *} paired frames (candump $n_dump, rig $n_rig)"
fi

if id_cmd=$(dbc_id HIL_DutyCmd) && id_p=$(dbc_id TCU_Pressure) && id_obs=$(dbc_id OBS_Pressure); then
    n_cmd=$(count_id "$dumpfile" "$id_cmd")
    n_p=$(count_id "$dumpfile" "$id_p")
    n_obs=$(count_id "$dumpfile" "$id_obs")
    if [ "$n_cmd" -gt 0 ] && [ "$n_p" = "$n_cmd" ]; then
        pass lockstep "$n_cmd HIL_DutyCmd answered by $n_p TCU_Pressure"
    else
        failed lockstep "$n_cmd HIL_DutyCmd but $n_p TCU_Pressure"
    fi
    if [ "$n_p" -gt 0 ] && [ "$n_obs" = "$n_p" ]; then
        pass observer-live "one OBS_Pressure per TCU_Pressure ($n_obs)"
    else
        failed observer-live "$n_p TCU_Pressure but $n_obs OBS_Pressure"
    fi
else
    failed dbc "no dbc/*.dbc naming HIL_DutyCmd, TCU_Pressure and OBS_Pressure"
fi

# --- wave 2: the candump file into rig, the rig log into canplayer -------------
t_wave2=$(now)
pids=()
if need identify identify; then
    timeout "$STEP_TIMEOUT" "$RIG" identify "$dumpfile" -o "$O/models" "${IDENTIFY_ARGS[@]}" >"$O/rig-identify.out" 2>&1 &
    identify=$!
fi
if need observe-log observe; then
    timeout "$STEP_TIMEOUT" "$RIG" observe --log "$dumpfile" --report "$O/observe-report" >"$O/rig-observe-log.out" 2>&1 &
    observe_log=$!
fi
if need replay replay; then
    "$CANUTILS/candump" -L vcan0 >"$O/replayed.log" &
    replay_dump=$!
    timeout "$STEP_TIMEOUT" "$RIG" replay "$dumpfile" "${BUS[@]}" >"$O/rig-replay.out" 2>&1 &
    replay=$!
fi
"$CANUTILS/candump" -L vcan1 >"$O/canplayer.log" &
player_dump=$!
sleep 0.3
t=$(now)
if "$CANUTILS/canplayer" -I "$O/rig.log" vcan1=vcan0 >"$O/canplayer.out" 2>&1; then
    sleep 0.2
    kill -TERM "$player_dump"; wait "$player_dump"
    if cmp -s <(frames_of "$O/rig.log") <(frames_of "$O/canplayer.log"); then
        pass canplayer "canplayer played the rig log ($n_rig frames) in $(since "$t") s; candump saw them all"
    else
        failed canplayer "canplayer sent $(wc -l <"$O/canplayer.log") of $n_rig frames of the rig log: $(tail1 "$O/canplayer.out")"
    fi
else
    kill -TERM "$player_dump"; wait "$player_dump"
    failed canplayer "canplayer rejected the rig log: $(tail1 "$O/canplayer.out" 2)"
fi

if [ -n "${replay:-}" ]; then
    if wait "$replay"; then
        sleep 0.2
        kill -TERM "$replay_dump"; wait "$replay_dump"
        if cmp -s <(frames_of "$dumpfile") <(frames_of "$O/replayed.log"); then
            pass replay "rig replay of the candump file put all $n_dump frames on vcan0: $(tail1 "$O/rig-replay.out")"
        else
            failed replay "rig replay sent $(wc -l <"$O/replayed.log") of $n_dump frames: $(tail1 "$O/rig-replay.out" 2)"
        fi
    else
        kill -TERM "$replay_dump"; wait "$replay_dump"
        failed replay "rig replay of the candump file failed: $(tail1 "$O/rig-replay.out" 2)"
    fi
fi
if [ -n "${observe_log:-}" ]; then
    if wait "$observe_log" && [ -s "$O/observe-report/metrics.json" ]; then
        pass observe-log "rig observe --log on the candump file wrote metrics.json: $(tail1 "$O/rig-observe-log.out")"
    else
        failed observe-log "rig observe --log on the candump file: $(tail1 "$O/rig-observe-log.out" 2)"
    fi
fi
if [ -n "${identify:-}" ]; then
    if wait "$identify" && [ -n "$(ls -A "$O/models" 2>/dev/null)" ]; then
        pass identify "rig identify on the candump file wrote $(ls "$O/models" | paste -sd ' ' -): $(tail1 "$O/rig-identify.out")"
    else
        failed identify "rig identify on the candump file: $(tail1 "$O/rig-identify.out" 2)"
    fi
fi
log "wave 2 done after $(since "$t_wave2") s"
finish
