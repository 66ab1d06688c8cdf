"""The virtual drive's supervision: following error and software limits after every step, the
heartbeat consumer, life guarding and the SYNC watchdog on the clock. A tripped check faults the
drive."""

from __future__ import annotations

from drivers.canopen import cia402
from drivers.canopen.cia402 import Mode
from drivers.canopen.objects import FOLLOWING_ERROR_ACTUAL
from sim_target.device_control import DeviceControl
from sim_target.drive_parameters import Parameters
from sim_target.emcy_producer import (
    EMCY_FOLLOWING_ERROR,
    EMCY_HEARTBEAT,
    EMCY_SOFTWARE_LIMIT,
    EMCY_SYNC,
)
from sim_target.object_store import ObjectStore
from sim_target.plant import AxisState

_CSP = Mode.CSP  # an enum member lookup costs a function call; once per step
#: A life guarding event is reported as a heartbeat loss is: 0x8130, "life guard error or
#: heartbeat error" (CiA 301).
EMCY_LIFE_GUARD = EMCY_HEARTBEAT


class Supervision:
    """The checks of one drive over its ``store`` and the motor's ``actual`` state (shared
    with the drive); a tripped check faults its device ``control``. Times in ns of the
    drive's clock.

    SYNC watchdog: ``sync_timeout_cycles`` (None: no watchdog; set by a wall-clock cabinet)
    periods of 0x1006 is how long a powered drive goes without SYNC before it faults; only
    while 0x1006 ≠ 0 (CiA 301: 0 is "not used"). ``last_sync_ns`` and ``consumer_last_ns``
    (the last heartbeat of the consumed node) are what the clock checks compare with.

    Life guarding (CiA 301 §7.2.8.3.2.1): from the first node-guarding request on
    (``guard_last_ns``, the last one's time), a drive whose node life time (0x100C × 0x100D) is
    not 0 faults when no request comes within it, as on a lost heartbeat
    (docs/node-guarding-fallback.md).
    """

    def __init__(self, store: ObjectStore, actual: AxisState, control: DeviceControl) -> None:
        self.sync_timeout_cycles: int | None = None
        self.last_sync_ns: int | None = None
        self.consumer_last_ns: int | None = None
        self.guard_last_ns: int | None = None
        self._values = store.values
        self._actual = actual
        self._control = control
        self._following_since_ns: int | None = None

    def restart_sync_watchdog(self, now_ns: int) -> None:
        """0x1006 was written: the watchdog counts from now (a master that sets the period
        while SYNC pauses is given the whole timeout), if a SYNC has been seen."""
        if self.last_sync_ns is not None:
            self.last_sync_ns = now_ns

    def guarded(self, now_ns: int) -> None:
        """A node-guarding request came (it starts life guarding, or continues it)."""
        self.guard_last_ns = now_ns

    def after_step(self, p: Parameters, now_ns: int) -> None:
        """Following error (CSP: 0x6065 for 0x6066) and software limits (0x607D), in the
        drive's position units."""
        control = self._control
        if not cia402.follows_setpoint(control.state):
            self._following_since_ns, control.following_error = None, False
            return
        cpr = p.position_per_rad
        actual = self._actual.position * cpr
        if p.mode == _CSP and (target := control.last_target) is not None:
            error = target * cpr - actual
            self._values[FOLLOWING_ERROR_ACTUAL] = round(error)
            window = p.following_window
            if abs(error) > window:
                since = self._following_since_ns
                if since is None:
                    since = self._following_since_ns = now_ns
                    control.following_error = True
                if now_ns - since >= p.following_timeout_ns:
                    control.raise_fault(EMCY_FOLLOWING_ERROR,
                                        f"following error {error:.0f} units > window {window}")
            else:
                self._following_since_ns, control.following_error = None, False
        lo, hi = p.position_min, p.position_max
        if not lo <= actual <= hi:
            control.raise_fault(EMCY_SOFTWARE_LIMIT, f"position {actual:.0f} units outside "
                                f"software limits [{lo}, {hi}]")

    def tick(self, p: Parameters, now_ns: int) -> None:
        """Heartbeat consumer (0x1016), life guarding (0x100C × 0x100D) and SYNC watchdog
        (``sync_timeout_cycles`` × 0x1006)."""
        timeout_ns = p.consumer_timeout_ns
        if timeout_ns and self.consumer_last_ns is not None \
                and now_ns - self.consumer_last_ns > timeout_ns:
            self.consumer_last_ns = None
            self._control.raise_fault(EMCY_HEARTBEAT,
                                      f"heartbeat of node {p.consumed_node} lost")
        life_ns = p.life_time_ns
        if life_ns and self.guard_last_ns is not None and now_ns - self.guard_last_ns > life_ns:
            self.guard_last_ns = None  # guarding starts again with the next request
            self._control.raise_fault(EMCY_LIFE_GUARD, "life guarding: no node-guarding "
                                      f"request within {life_ns // 1_000_000} ms")
        cycles = self.sync_timeout_cycles
        if cycles is not None and p.sync_period_ns and self.last_sync_ns is not None \
                and cia402.produces_torque(self._control.state) \
                and now_ns - self.last_sync_ns > cycles * p.sync_period_ns:
            self.last_sync_ns = None
            self._control.raise_fault(EMCY_SYNC, "SYNC lost")
