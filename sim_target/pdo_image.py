"""The virtual drive's PDOs: mappings compiled from the object store, RPDOs latched until SYNC,
TPDOs sent on SYNC (CiA 301 §7.2.2)."""

from __future__ import annotations

import logging
import operator
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import can

from drivers.canopen import cob, nmt
from drivers.canopen.bus import frame
from drivers.canopen.objects import (
    CONTROLWORD,
    TARGET_POSITION,
    TARGET_TORQUE,
    TARGET_VELOCITY,
    TORQUE_OFFSET,
    VELOCITY_OFFSET,
    ObjectKey,
)
from drivers.canopen.pdo import FrameCodec, PdoMap, compile_frame
from drivers.canopen.sdo_codec import SdoAbort, describe_abort
from drivers.errors import ConfigError
from sim_target.drive_frame import DriveFrame
from sim_target.emcy_producer import EMCY_PDO_LENGTH, EMCY_PDO_TOO_LONG, EmcyProducer
from sim_target.nmt_slave import NmtSlave
from sim_target.object_store import ObjectStore

log = logging.getLogger(__name__)

#: Objects an RPDO may write straight into the store's dictionary: setpoints, no parameter of
#: :class:`~sim_target.drive_parameters.Parameters`. An RPDO mapping anything else writes
#: through the store.
SETPOINTS = frozenset({CONTROLWORD, TARGET_POSITION, TARGET_VELOCITY, TARGET_TORQUE,
                       VELOCITY_OFFSET, TORQUE_OFFSET})


@dataclass
class Rpdo:
    codec: FrameCodec
    keys: tuple[ObjectKey, ...]
    synchronous: bool
    setpoints_only: bool  # all of keys in SETPOINTS
    latched: tuple[int, ...] | None = None


@dataclass
class Tpdo:
    codec: FrameCodec
    read: Callable[[Mapping[ObjectKey, object]], tuple[int, ...]]  # the mapped values, in order
    every: int  # send on every n-th SYNC


class PdoImage:
    """The PDOs of one node over its ``store``, allowed while ``nmt`` says so.

    The mappings (0x1400.. / 0x1600.., 0x1800.. / 0x1A00..) are compiled again after
    :meth:`invalidate` (a write to a PDO's parameters, a reset), before they are next used. A
    PDO enabled by its EDS defaults with a mapping the drive cannot send (an object it has not
    got, too long for the frame) stays silent, logged once.
    Counts: ``syncs`` seen, RPDOs ``ignored`` outside OPERATIONAL, RPDOs of the
    ``wrong_length`` (each answered with its EMCY), RPDO values ``refused`` (a parameter the
    drive refuses as it would refuse the SDO write: it keeps what it had).
    """

    def __init__(self, store: ObjectStore, nmt_slave: NmtSlave, emcy: EmcyProducer,
                 send: Callable[[can.Message], None], *, fd: bool) -> None:
        self.syncs = 0
        self.ignored = 0
        self.wrong_length = 0
        self.refused = 0
        self._store = store
        self._values = store.values
        self._nmt = nmt_slave
        self._emcy = emcy
        self._send = send
        self._fd = fd
        self._rpdos: dict[int, Rpdo] = {}
        self._tpdos: list[Tpdo] = []
        self._dirty = True
        self._refused: set[tuple[int, tuple[object, ...]]] = set()  # (comm index, mapping)

    def invalidate(self) -> None:
        """The PDO parameters changed: compile the mappings again before their next use."""
        self._dirty = True

    def rpdos(self) -> dict[int, Rpdo]:
        """The RPDOs by COB-ID."""
        if self._dirty:
            self._compile()
        return self._rpdos

    def receive(self, can_id: int, data: bytearray) -> bool:
        """An RPDO (``can_id`` one of :meth:`rpdos`): latched until SYNC if synchronous, else
        applied at once. True: an event-driven RPDO has just written the controlword."""
        if not nmt.pdo_allowed(self._nmt.state):
            self.ignored += 1
            return False
        rpdo = self._rpdos[can_id]
        try:
            values = rpdo.codec.unpack(data)
        except ValueError:
            self.wrong_length += 1
            self._emcy.send(EMCY_PDO_TOO_LONG if len(data) > rpdo.codec.wire_len
                            else EMCY_PDO_LENGTH)
            return False
        if rpdo.synchronous:
            rpdo.latched = values
            return False
        self._apply(rpdo, values)  # event-driven RPDO: takes effect at once
        return CONTROLWORD in rpdo.keys

    def on_sync(self) -> None:
        """SYNC: the RPDOs latched since the last one take effect (CiA 301 §7.2.5)."""
        self.syncs += 1
        if self._dirty:
            self._compile()
        for rpdo in self._rpdos.values():
            if rpdo.latched is not None:
                self._apply(rpdo, rpdo.latched)
                rpdo.latched = None

    def send_tpdos(self) -> None:
        """The TPDOs due at this SYNC, with the store's values (in OPERATIONAL only)."""
        if nmt.pdo_allowed(self._nmt.state):
            syncs, values, fd = self.syncs, self._values, self._fd
            for tpdo in self._tpdos:
                if syncs % tpdo.every == 0:
                    data = tpdo.codec.pack(tpdo.read(values))
                    self._send(frame(tpdo.codec.cob_id, data, fd, kind=DriveFrame))

    def _apply(self, rpdo: Rpdo, values: tuple[int, ...]) -> None:
        if rpdo.setpoints_only:
            store = self._values
            for key, value in zip(rpdo.keys, values, strict=True):
                store[key] = value
            return
        counted = self._store  # a parameter: through the store, checked as an SDO write is
        for key, value in zip(rpdo.keys, values, strict=True):
            try:
                counted.before_write(key, value)
            except SdoAbort:
                self.refused += 1  # the drive keeps what it had (a mode it does not run, ...)
                continue
            counted[key] = value

    def _compile(self) -> None:
        store = self._store
        self._rpdos, self._tpdos = {}, []
        for n in range(4):
            for is_rx in (True, False):
                comm = (0x1400 if is_rx else 0x1800) + n
                if (comm, 1) not in store.values or not store.pdo_enabled(comm):
                    continue
                cob_id = store.get_int((comm, 1)) & cob.COB_ID_MASK
                ttype = store.values.get((comm, 2), 255)  # an EDS without it: event-driven
                assert isinstance(ttype, int)
                try:
                    entries = tuple(store.mapping(comm + 0x200))
                    if not entries:
                        continue
                    codec = compile_frame([(0, PdoMap(n + 1, is_rx, cob_id, entries, self._fd,
                                                      ttype))])
                except (SdoAbort, ConfigError) as exc:
                    self._refuse(comm, exc)
                    continue
                keys = tuple(f.key for f in codec.fields)
                if is_rx:
                    self._rpdos[cob_id] = Rpdo(codec, keys, ttype <= 240,
                                               SETPOINTS.issuperset(keys))
                else:
                    self._tpdos.append(Tpdo(codec, _reader(keys),
                                            max(1, ttype) if ttype <= 240 else 1))
        self._dirty = False

    def _refuse(self, comm: int, exc: SdoAbort | ConfigError) -> None:
        """A PDO the drive cannot send or take: silent, logged once per mapping."""
        mapping = tuple(self._values.get((comm + 0x200, sub)) for sub in range(65))
        if (comm, mapping) in self._refused:
            return
        self._refused.add((comm, mapping))
        why = describe_abort(exc.code) if isinstance(exc, SdoAbort) else str(exc)
        log.warning("%s 0x%04X (COB-ID 0x%03X) is enabled but its mapping cannot be used "
                    "(%s): the PDO is left out", "RPDO" if comm < 0x1800 else "TPDO", comm,
                    self._store.get_int((comm, 1)) & cob.COB_ID_MASK, why)


def _reader(keys: tuple[ObjectKey, ...]) -> Callable[[Mapping[ObjectKey, object]],
                                                      tuple[int, ...]]:
    """A function of the store's values: the values of ``keys``, as a tuple."""
    if len(keys) == 1:
        key = keys[0]
        return lambda values: (values[key],)  # type: ignore[return-value]
    return operator.itemgetter(*keys)
