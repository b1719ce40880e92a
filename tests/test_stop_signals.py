"""Stop signals (:func:`rig.campaign.handle_signals`): a burst never deadlocks the receiver.

A dying supervisor's child gets one ``SIGTERM`` per exiting supervisor thread. A handler
that set a :class:`threading.Event` itself hung a ``rig log`` for good when a second signal
landed inside the first handler, or while the main thread held the event's lock.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

# The main thread takes the event's lock all the time (wait, clear), as a reconnect backoff
# does, while the parent sends a burst; it runs on for a while after the first signal.
RECEIVER = textwrap.dedent(
    """
    import signal, sys, threading, time
    from rig.campaign import handle_signals
    event = threading.Event()
    received = []
    with handle_signals(lambda signum: (received.append(signum), event.set()), signal.SIGTERM):
        print("ready", flush=True)
        while not received:
            time.sleep(0.001)
        until = time.monotonic() + 2.0
        while time.monotonic() < until:
            if event.wait(1e-5):
                event.clear()
    print(len(received), flush=True)
    """
)


def test_a_burst_of_stop_signals_is_handled_and_the_process_ends():
    child = subprocess.Popen(
        [sys.executable, "-c", RECEIVER], stdout=subprocess.PIPE, text=True, env=os.environ
    )
    try:
        assert child.stdout is not None and child.stdout.readline() == "ready\n"
        sent = 0
        until = time.monotonic() + 1.0
        while time.monotonic() < until:
            os.kill(child.pid, signal.SIGTERM)
            sent += 1
        out, _ = child.communicate(timeout=30)
    finally:
        child.kill()
    assert child.returncode == 0
    assert 1 <= int(out) <= sent


def test_handlers_are_restored_after_the_block():
    from rig.campaign import handle_signals

    before = signal.getsignal(signal.SIGTERM)
    with handle_signals(lambda _: None, signal.SIGTERM):
        assert signal.getsignal(signal.SIGTERM) is not before
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_signal_received_in_the_block_is_acted_on_before_it_ends():
    from rig.campaign import handle_signals

    seen: list[int] = []
    with handle_signals(seen.append, signal.SIGUSR1):
        os.kill(os.getpid(), signal.SIGUSR1)
    assert seen == [signal.SIGUSR1]


def test_an_action_that_fails_leaves_the_next_signals_handled(caplog):
    from rig.campaign import handle_signals

    seen: list[int] = []

    def action(signum: int) -> None:
        seen.append(signum)
        if len(seen) == 1:
            raise RuntimeError("first")

    with handle_signals(action, signal.SIGUSR1):
        os.kill(os.getpid(), signal.SIGUSR1)
        deadline = time.monotonic() + 10
        while not seen and time.monotonic() < deadline:
            time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGUSR1)
    assert seen == [signal.SIGUSR1, signal.SIGUSR1]
    assert "acting on signal" in caplog.text
