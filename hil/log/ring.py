"""A single-producer, single-consumer ring of fixed-size records in shared memory.

The control cycle (producer) claims the next slot, fills it in place and publishes it by
advancing the write counter; the logger process (consumer) copies out every published slot and
advances the read counter. Neither waits on the other: a full ring drops the record and counts
it (``dropped``), so the cycle never blocks on the logger.

Layout: a header of four uint64 (written, read, dropped, closed), then ``capacity`` slots of the
record dtype. Why publishing by counter is safe: docs/log-ring-publication-order.md.
"""

from __future__ import annotations

from multiprocessing import resource_tracker, shared_memory

import numpy as np

#: Indexes of the header's counters (:attr:`Ring.counters`).
WRITTEN, READ, DROPPED, CLOSED = range(4)
_HEADER = 4 * 8


class Ring:
    """The ring over one shared-memory block; ``create`` on the producer side, ``attach``
    by name in the consumer."""

    def __init__(self, shm: shared_memory.SharedMemory, dtype: np.dtype, capacity: int,
                 owner: bool) -> None:
        self._shm = shm
        self.dtype = np.dtype(dtype)
        self.capacity = capacity
        self._owner = owner
        buf = shm.buf
        assert buf is not None
        # the counters through a memoryview: ~20x cheaper per access than numpy scalars
        self._head = buf[:_HEADER].cast("Q")
        self.slots = np.ndarray((capacity,), self.dtype, buf, _HEADER)
        # the same slots as bytes: a copy through them keeps every byte, the alignment gaps of
        # the record included (numpy copies a structured record field by field)
        self._raw = np.ndarray((capacity, self.dtype.itemsize), np.uint8, buf, _HEADER)
        self._size = self.dtype.itemsize

    @classmethod
    def create(cls, dtype: np.dtype, capacity: int) -> Ring:
        if capacity < 2:
            raise ValueError("a ring needs at least 2 slots")
        size = _HEADER + capacity * np.dtype(dtype).itemsize
        ring = cls(shared_memory.SharedMemory(create=True, size=size), dtype, capacity, True)
        for i in range(4):
            ring._head[i] = 0
        # every page written now, not on the cycle that first reaches it (a page fault there)
        ring._raw[:] = 0
        return ring

    @classmethod
    def attach(cls, name: str, dtype: np.dtype, capacity: int) -> Ring:
        shm = shared_memory.SharedMemory(name=name)
        # Python < 3.13 registers an attached block with the resource tracker as if it had made
        # it, and unlinks it when this process ends: the producer owns it, so undo that
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
        return cls(shm, dtype, capacity, False)

    @property
    def name(self) -> str:
        return self._shm.name

    # -- producer ------------------------------------------------------------------------------
    def claim(self) -> np.ndarray | None:
        """The next free slot (a 0-d view to fill), or None when full (counted as dropped)."""
        k = self.claim_index()
        return None if k is None else self.slots[k:k + 1].reshape(())

    def claim_offset(self) -> int | None:
        """Like :meth:`claim`, the byte offset of the slot in :attr:`buffer` (to pack into)."""
        index = self.claim_index()
        return None if index is None else self.slot_offset(index)

    def claim_index(self) -> int | None:
        """Like :meth:`claim`, the slot's index (see :meth:`slot_offset`)."""
        head = self._head
        written = head[WRITTEN]
        if written - head[READ] >= self.capacity:
            head[DROPPED] += 1
            return None
        return written % self.capacity

    @property
    def counters(self) -> memoryview:
        """The header's counters (uint64, by :data:`WRITTEN`, :data:`READ`, :data:`DROPPED`,
        :data:`CLOSED`), for a producer that claims and publishes in line, as
        :meth:`claim_index` and :meth:`publish` do (the cycle's recorder: a method call is one
        more cold start on the cycle)."""
        return self._head

    def slot_offset(self, index: int) -> int:
        """Byte offset of slot ``index`` in :attr:`buffer`."""
        return _HEADER + index * self._size

    @property
    def buffer(self) -> memoryview:
        """The shared block (header and slots)."""
        buf = self._shm.buf
        assert buf is not None
        return buf

    def publish(self) -> None:
        """Make the claimed slot visible to the consumer."""
        self._head[WRITTEN] += 1

    def close(self) -> None:
        """No more records (the consumer drains what is left and stops)."""
        self._head[CLOSED] = 1

    @property
    def dropped(self) -> int:
        return self._head[DROPPED]

    @property
    def backlog(self) -> int:
        """Records published and not yet taken."""
        return self._head[WRITTEN] - self._head[READ]

    @property
    def closed(self) -> bool:
        return bool(self._head[CLOSED])

    # -- consumer ------------------------------------------------------------------------------
    def take(self, limit: int | None = None) -> np.ndarray:
        """Copies of the published records not yet taken (oldest first), at most ``limit``."""
        read, written = self._head[READ], self._head[WRITTEN]
        n = written - read if limit is None else min(written - read, limit)
        if n <= 0:
            return np.zeros(0, self.dtype)
        idx = (read + np.arange(n)) % self.capacity
        out = self._raw[idx].view(self.dtype).reshape(n)  # fancy indexing copies
        self._head[READ] = read + n
        return out

    def release(self) -> None:
        """Detach; the producer also frees the block."""
        self._head.release()
        del self._head, self.slots, self._raw
        self._shm.close()
        if self._owner:
            self._shm.unlink()
