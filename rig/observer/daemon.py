"""The live observer on the bus: ``OBS_Pressure`` (and, with a detector calibration,
``OBS_Fault``) per ``TCU_Pressure``, ``OBS_Status`` every second.

One thread receives and processes inline: the bus filters on the two input ids,
so other traffic never reaches Python-level decoding, and one step of the
observer costs well under a millisecond. Latency is measured from ``recv``
returning the ``TCU_Pressure`` to ``send`` of its ``OBS_Pressure`` returning.
An exception while handling a frame is caught, counted and logged; it never
ends the loop. Bus loss reconnects with back-off (:func:`rig.bus.recovery.supervise`).
SIGHUP reloads the models and the calibration on a helper thread and swaps them in
together between two frames, or keeps the old ones if a new file is bad or the swap fails.
Without a calibration (no ``diagnosis.npz`` in the models directory) the daemon says so
once on stderr and publishes no ``OBS_Fault``.

Under a supervisor (``$RIG_STATUS_FILE``, :mod:`rig.status`) the daemon reports
``ready`` (``models``, ``bus``, ``diagnosis``: whether it publishes ``OBS_Fault``) once it
is receiving, and ``result`` (``stats``: :meth:`ObserverStats.as_dict` plus the reload
counts and the ``alarms`` raised) when it stops.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can

from rig import status
from rig.codec import Codec
from rig.errors import RigError
from rig.observer.answers import Answers
from rig.observer.core import Observer
from rig.observer.models import CALIBRATION_FILE, ObserverModels
from rig.vocab import OBS_STATUS

log = logging.getLogger("rig.observer")

#: Seconds between two ``OBS_Status`` frames.
STATUS_PERIOD = 1.0
#: ``OBS_Status`` latency percentiles are over this many recent frames (10 s at 100 Hz).
STATUS_WINDOW = 1000
#: Handler errors logged with a traceback; later ones only every ``ERROR_LOG_EVERY``.
ERROR_LOG_FIRST = 5
ERROR_LOG_EVERY = 1000


def sd_notify(state: str) -> None:
    """Tell systemd (``Type=notify``) about ``state``; a no-op outside systemd."""
    address = os.environ.get("NOTIFY_SOCKET")
    if not address:
        return
    if address.startswith("@"):
        address = "\0" + address[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.connect(address)
            sock.sendall(state.encode())
    except OSError as exc:
        log.debug("sd_notify(%s): %s", state, exc)


class ObserverDaemon:
    """Runs an :class:`Observer` on a bus until :meth:`stop` is called.

    :param open_bus: opens the bus (called again after a bus loss).
    :param load: loads the model and its calibration
        (:func:`rig.observer.models.load_observer`); raises :class:`RigError` on a bad file.
    :param models_dir: passed to ``load``.
    """

    def __init__(
        self,
        open_bus: Callable[[], can.BusABC],
        load: Callable[[Path], ObserverModels],
        models_dir: Path,
        codec: Codec | None = None,
        status_period: float = STATUS_PERIOD,
    ) -> None:
        self.codec = codec or Codec()
        self.open_bus = open_bus
        self.load = load
        self.models_dir = models_dir
        self.status_period = status_period
        loaded = load(models_dir)
        self.observer = Observer(loaded.model, self.codec, calibration=loaded.calibration)
        self.answers = Answers(self.codec)
        self._say_diagnosis(True, loaded)
        self.stats = self.observer.stats
        self.reloads = 0
        self.failed_reloads = 0
        self._stop = threading.Event()
        self._reload_requested = threading.Event()
        self._reload_thread: threading.Thread | None = None
        self.failed_swaps = 0
        self._loaded: list[ObserverModels] = []  # freshly loaded, waiting to be swapped in
        self._reported_ready = False

    # -- control, safe from signal handlers and other threads ---------------------

    def stop(self) -> None:
        self._stop.set()

    def request_reload(self) -> None:
        self._reload_requested.set()

    # -- running ------------------------------------------------------------------

    def run(self) -> None:
        """Serve until stopped, reconnecting after bus loss."""
        from rig.bus import supervise

        sd_notify("READY=1\nSTATUS=observing")
        try:
            supervise(self.open_bus, self._session, reconnect=True, stop=self._stop, logger=log)
        finally:
            sd_notify("STOPPING=1")
            if self._reload_thread is not None:
                self._reload_thread.join()
        log.info("stopped: %s", self.stats.summary())
        status.report_result(stats=self.result())

    def result(self) -> dict[str, object]:
        """What the daemon reports when it stops: the observer's counts, the reloads, and the
        alarms the diagnosis raised (``None`` without a calibration)."""
        detector = self.observer.detector
        return {
            **self.stats.as_dict(),
            "reloads": self.reloads,
            "failed_reloads": self.failed_reloads,
            "failed_swaps": self.failed_swaps,
            "alarms": None if detector is None else len(detector.alarms),
        }

    @property
    def diagnosing(self) -> bool:
        """Whether the daemon runs the detector and publishes ``OBS_Fault``."""
        return self.observer.detector is not None

    def _say_diagnosis(self, diagnosed_before: bool, loaded: ObserverModels) -> None:
        """Say on stderr that diagnosis is off: at start, or when a reload turned it off."""
        if loaded.calibration is None and diagnosed_before:
            log.warning(
                "no detector calibration (%s): running without diagnosis, no OBS_Fault",
                self.models_dir / CALIBRATION_FILE,
            )

    def _session(self, bus: can.BusABC) -> None:
        from rig.bus import describe_bus

        observer = self.observer
        bus.set_filters(
            [
                {"can_id": i, "can_mask": 0x7FF, "extended": False}
                for i in sorted(observer.input_ids)
            ]
        )
        described = describe_bus(bus)
        log.info("observing on %s", described)
        if not self._reported_ready:
            status.report_ready(
                models=str(self.models_dir), bus=described, diagnosis=self.diagnosing
            )
            self._reported_ready = True
        clock = time.perf_counter
        record = self.stats.latency.record
        answers = self.answers
        next_status = clock() + self.status_period
        while not self._stop.is_set():
            msg = bus.recv(timeout=max(0.0, min(next_status - clock(), 0.1)))
            if msg is not None:
                arrived = clock()
                try:
                    estimate = observer.feed(msg)
                    if estimate is not None:
                        bus.send(answers.pressure(estimate))
                        record(clock() - arrived)
                        if observer.detector is not None:  # after: the latency is OBS_Pressure's
                            bus.send(answers.fault(estimate))
                except can.CanError:
                    raise
                except Exception:  # a bug must not end the observer: count, log, go on
                    self._count_error(msg)
            if self._loaded:
                self._swap(self._loaded.pop())
            if self._reload_requested.is_set():
                self._start_reload()
            now = clock()
            if now >= next_status:
                self._send_status(bus)
                next_status += self.status_period
                if next_status <= now:  # fell behind (suspended): no burst of late statuses
                    next_status = now + self.status_period

    def _swap(self, loaded: ObserverModels) -> None:
        diagnosed_before = self.diagnosing
        try:
            self.observer.swap_model(loaded.model, loaded.calibration)
            self._say_diagnosis(diagnosed_before, loaded)
        except Exception as exc:  # a model that cannot run must not end the observer
            self.failed_swaps += 1
            log.error(
                "swapping in the reloaded models failed, keeping the current ones: %s: %s",
                type(exc).__name__,
                exc,
            )

    def _send_status(self, bus: can.BusABC) -> None:
        s = self.stats
        p50, p99 = s.latency.percentiles(STATUS_WINDOW)
        bus.send(
            self.codec.encode(
                OBS_STATUS,
                {
                    # The DBC wraps the counts and saturates the latencies (Overflow attribute).
                    "Frames_Processed": s.processed,
                    "Frames_Rejected": s.rejected_total,
                    "Gaps": s.out_of_order,
                    "Latency_P50": p50 * 1e3,
                    "Latency_P99": p99 * 1e3,
                },
            )
        )

    def _count_error(self, msg: can.Message) -> None:
        self.stats.errors += 1
        n = self.stats.errors
        if n <= ERROR_LOG_FIRST or n % ERROR_LOG_EVERY == 0:
            log.exception("error handling frame 0x%X (%d so far)", msg.arbitration_id, n)

    # -- reload -------------------------------------------------------------------

    def _start_reload(self) -> None:
        if self._reload_thread is not None and self._reload_thread.is_alive():
            return  # the running reload picks up the newest files anyway
        self._reload_requested.clear()
        self._reload_thread = threading.Thread(
            target=self._reload, name="model-reload", daemon=True
        )
        self._reload_thread.start()

    def _reload(self) -> None:
        sd_notify("RELOADING=1")
        try:
            loaded = self.load(self.models_dir)
        except RigError as exc:
            self.failed_reloads += 1
            log.error("reload failed, keeping the current models: %s", exc)
        except Exception:
            self.failed_reloads += 1
            log.exception("reload failed, keeping the current models")
        else:
            self._loaded.append(loaded)
            self.reloads += 1
            log.info(
                "reloaded the models from %s (%s)",
                self.models_dir,
                "with diagnosis" if loaded.calibration is not None else "no diagnosis",
            )
        sd_notify("READY=1")
