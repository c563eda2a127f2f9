"""Lock-free shared memory between a simulator process and the control process.

One :class:`multiprocessing.shared_memory.SharedMemory` segment holds, at fixed offsets
(:class:`Layout`), everything the two processes exchange at run time:

* :class:`SeqBlock`: float64 values behind sequence counters (a *seqlock*): the one writer
  makes a counter odd, writes, makes it even; a reader copies the values and retries when
  the counter was odd or changed meanwhile. There are two copies written in turn, so a
  writer preempted (or dead) mid-write leaves the previous values readable: neither side
  ever waits for the other, and a crashed child cannot leave a lock held.
* :class:`FrameSlots`: two stereo slots, each a seqlock over its header and both images.
  The writer fills the slot not last published, then publishes it, so a reader copying the
  newest pair (a third of a millisecond for 2 x 640x480x3) almost never has to retry.
* a message area: the child's last error, as UTF-8 text.

Memory order: the counter and the data are separate numpy stores. x86-64 keeps stores in
program order and loads in program order, which is all a seqlock needs; a weakly ordered
CPU (ARM) would need fences that numpy cannot express, and could rarely hand out a torn
read.
"""

from __future__ import annotations

from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from multiprocessing.shared_memory import SharedMemory

import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray
from ..exceptions import WorldError

#: Attempts of a seqlock read before it gives up (a writer died mid-write, or never pauses).
READ_ATTEMPTS = 10_000
#: Bytes of the error message area.
MESSAGE_BYTES = 4096


def _align(n: int) -> int:
    return (n + 63) // 64 * 64  # whole cache lines: blocks never share one


class SeqBlock:
    """``n`` float64 values behind sequence counters, at ``offset`` of ``buf``.

    Two copies, written in turn, and the index of the last one completed: while the writer
    fills one (and it may be preempted mid-write for a whole scheduler slice on a loaded
    machine, or die there), the other holds the previous values, consistent, so a reader
    never has to spin waiting for the writer.
    """

    def __init__(self, buf: memoryview, offset: int, n: int) -> None:
        self._latest = np.ndarray((1,), np.int64, buf, offset)  # copy last completed
        copy = _align(8 + 8 * n)
        self._copies = [
            (
                np.ndarray((1,), np.int64, buf, offset + 64 + k * copy),
                np.ndarray((n,), np.float64, buf, offset + 64 + k * copy + 8),
            )
            for k in (0, 1)
        ]

    @staticmethod
    def nbytes(n: int) -> int:
        """Bytes a block of ``n`` values takes."""
        return 64 + 2 * _align(8 + 8 * n)

    @property
    def version(self) -> int:
        """Writes completed so far (0: never written)."""
        return sum(int(seq[0]) for seq, _ in self._copies) // 2

    def write(self, values: FloatArray) -> None:
        """Replace the values (one writer only)."""
        k = 1 - int(self._latest[0])
        seq, data = self._copies[k]
        seq[0] += 1  # odd: a write in progress
        data[:] = values
        seq[0] += 1  # even: consistent again
        self._latest[0] = k

    def read(self) -> FloatArray:
        """A consistent copy of the newest values (the previous ones while a write runs).

        Raises:
            WorldError: When no consistent copy could be taken (cannot happen unless the
                writer completes writes faster than one copy of the values takes).
        """
        for _ in range(READ_ATTEMPTS):
            k = int(self._latest[0])
            for j in (k, 1 - k):
                seq, data = self._copies[j]
                s0 = int(seq[0])
                if s0 % 2 == 0:
                    out = data.copy()
                    if int(seq[0]) == s0:
                        return out
        raise WorldError("no consistent copy of the shared state: its writer never pauses")


@dataclass(frozen=True)
class Layout:
    """Offsets [bytes] of a simulator segment's blocks, from the sizes of the world."""

    nq: int
    """Joint positions."""
    nv: int
    """Joint velocities."""
    m: int
    """Control points."""
    sizes: tuple[tuple[int, int], tuple[int, int]]
    """((width, height) left, right) of the images [px]."""

    @property
    def state_n(self) -> int:
        """State values: clock time of the state [s], simulated time [s], q, points (m, 3)."""
        return 2 + self.nq + 3 * self.m

    @property
    def stats_n(self) -> int:
        """Statistics: max lag [s], missed captures, physics and render CPU [s]."""
        return 4

    def _offsets(self) -> list[int]:
        sizes = [
            SeqBlock.nbytes(self.state_n),
            SeqBlock.nbytes(self.nv),
            SeqBlock.nbytes(self.stats_n),
            _align(8 + MESSAGE_BYTES),
            FrameSlots.nbytes(self.sizes),
        ]
        return [int(v) for v in np.concatenate([[0], np.cumsum(sizes)])]

    @property
    def nbytes(self) -> int:
        """Size of the segment [bytes]."""
        return self._offsets()[-1]

    def blocks(self, buf: memoryview) -> tuple[SeqBlock, SeqBlock, SeqBlock, Message, FrameSlots]:
        """(state, command, stats, error message, frames) views of ``buf``."""
        o = self._offsets()
        return (
            SeqBlock(buf, o[0], self.state_n),
            SeqBlock(buf, o[1], self.nv),
            SeqBlock(buf, o[2], self.stats_n),
            Message(buf, o[3]),
            FrameSlots(buf, o[4], self.sizes),
        )


class Message:
    """A text slot written once (the child's fatal error), read by polling its length."""

    def __init__(self, buf: memoryview, offset: int) -> None:
        self._len = np.ndarray((1,), np.int64, buf, offset)
        self._data = np.ndarray((MESSAGE_BYTES,), np.uint8, buf, offset + 8)

    def write(self, text: str) -> None:
        """Store ``text`` (cut to the area's size), then its length: readers see all or none."""
        data = text.encode("utf-8", "replace")[:MESSAGE_BYTES]
        self._data[: len(data)] = np.frombuffer(data, np.uint8)
        self._len[0] = max(len(data), 1)

    def read(self) -> str | None:
        """The message, or None when none was written."""
        n = int(self._len[0])
        if n <= 0:
            return None
        return bytes(self._data[:n]).decode("utf-8", "replace")


class _Header:
    """A frame slot's header: a sequence counter and its values."""

    def __init__(self, buf: memoryview, offset: int, n: int) -> None:
        self._seq = np.ndarray((1,), np.int64, buf, offset)
        self._values = np.ndarray((n,), np.float64, buf, offset + 8)


class FrameSlots:
    """Two stereo slots (header: seq, t_left, t_right; left and right RGB images) and which
    one was published last. A zeroed segment has none published."""

    HEADER = 3

    def __init__(
        self, buf: memoryview, offset: int, sizes: tuple[tuple[int, int], tuple[int, int]]
    ) -> None:
        self._latest = np.ndarray((1,), np.int64, buf, offset)  # slot + 1 (0: none yet)
        offset += 64
        self._slots = []
        for _ in range(2):
            header = _Header(buf, offset, self.HEADER)
            offset += _align(8 + 8 * self.HEADER)
            images = []
            for w, h in sizes:
                images.append(np.ndarray((h, w, 3), np.uint8, buf, offset))
                offset += _align(h * w * 3)
            self._slots.append((header, images[0], images[1]))

    @staticmethod
    def nbytes(sizes: tuple[tuple[int, int], tuple[int, int]]) -> int:
        """Bytes of the two slots and the index."""
        one = _align(8 + 8 * FrameSlots.HEADER) + sum(_align(h * w * 3) for w, h in sizes)
        return 64 + 2 * one

    def publish(
        self,
        seq: int,
        t_left: float,
        t_right: float,
        left: NDArray[np.uint8],
        right: NDArray[np.uint8],
    ) -> None:
        """Write a pair into the slot not last published, then publish it (one writer)."""
        k = 0 if int(self._latest[0]) == 2 else 1
        header, img_l, img_r = self._slots[k]
        header._seq[0] += 1  # odd for the whole slot: header and images
        header._values[:] = (seq, t_left, t_right)
        img_l[...] = left
        img_r[...] = right
        header._seq[0] += 1
        self._latest[0] = k + 1

    def newest_seq(self) -> int:
        """Sequence number of the newest published pair (0: none yet)."""
        k = int(self._latest[0]) - 1
        if k < 0:
            return 0
        header = self._slots[k][0]
        return int(header._values[0])  # a single aligned 8-byte load: never torn

    def read(self) -> tuple[int, float, float, NDArray[np.uint8], NDArray[np.uint8]] | None:
        """A consistent copy of the newest pair (seq, t_left, t_right, left, right), or None.

        Raises:
            WorldError: When no consistent copy could be taken.
        """
        for _ in range(READ_ATTEMPTS):
            k = int(self._latest[0]) - 1
            if k < 0:
                return None
            header, img_l, img_r = self._slots[k]
            s0 = int(header._seq[0])
            if s0 % 2:
                continue
            values = header._values.copy()
            left, right = img_l.copy(), img_r.copy()
            if int(header._seq[0]) == s0:
                return int(values[0]), float(values[1]), float(values[2]), left, right
        raise WorldError("the shared frame stayed mid-write: its writer died or never pauses")


def end_child(
    proc: BaseProcess, shm: SharedMemory, conn: Connection, goodbye: bool = False
) -> None:
    """End a child process (asked, then terminated, then killed) and free its segment.

    Args:
        proc: The child (not started: only the segment is freed).
        shm: Its shared segment, unlinked here.
        conn: Its pipe, closed here (a child blocked in ``recv()`` then leaves by itself).
        goodbye: Send ``None`` first, for a child that waits for messages between tasks.
    """
    if goodbye:
        try:
            conn.send(None)
        except (OSError, ValueError):
            pass
    conn.close()
    if proc.pid is not None:
        proc.join(timeout=5.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=2.0)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=2.0)
    try:
        shm.close()
    except BufferError:  # views still alive (at interpreter exit): unlinking is what counts
        pass
    try:
        shm.unlink()
    except FileNotFoundError:
        pass


class FrameRing:
    """``n`` stereo slots for one producer and one consumer in different processes (the
    control process hands pairs to a log writer process): each slot a state word (0 free,
    1 filled) and two image areas of ``capacity`` bytes. The producer takes a free slot,
    copies both images in and marks it filled (:meth:`put`); the consumer copies them out
    and frees it (:meth:`take`). No slot free: :meth:`put` refuses (the caller counts a
    drop) instead of waiting, so the producer never waits for the consumer. The slot index
    and the images' shapes travel beside, in the producer's message.

    Memory order: as for the seqlocks above (x86-64 keeps the image stores before the state
    store, and the consumer's loads in order).
    """

    def __init__(self, buf: memoryview, offset: int, n: int, capacity: int) -> None:
        self.n, self.capacity = int(n), int(capacity)
        self._state = np.ndarray((self.n,), np.int64, buf, offset)
        offset += _align(8 * self.n)
        self._data = [
            (
                np.ndarray((self.capacity,), np.uint8, buf, offset + 2 * k * _align(capacity)),
                np.ndarray(
                    (self.capacity,), np.uint8, buf, offset + (2 * k + 1) * _align(capacity)
                ),
            )
            for k in range(self.n)
        ]
        self._next = 0

    @staticmethod
    def nbytes(n: int, capacity: int) -> int:
        """Bytes of a ring of ``n`` slots of two images of ``capacity`` bytes."""
        return _align(8 * n) + 2 * n * _align(capacity)

    def put(self, left: NDArray[np.uint8], right: NDArray[np.uint8]) -> int | None:
        """Copy a pair into a free slot (producer); its index, or None when no slot is free
        or an image is larger than a slot (nothing copied)."""
        if left.nbytes > self.capacity or right.nbytes > self.capacity:
            return None
        for j in range(self.n):
            k = (self._next + j) % self.n
            if self._state[k] == 0:
                break
        else:
            return None
        a, b = self._data[k]
        a[: left.nbytes] = np.ascontiguousarray(left).reshape(-1).view(np.uint8)
        b[: right.nbytes] = np.ascontiguousarray(right).reshape(-1).view(np.uint8)
        self._state[k] = 1
        self._next = (k + 1) % self.n
        return k

    def take(
        self, k: int, shape_left: tuple[int, ...], shape_right: tuple[int, ...]
    ) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        """Copies of slot ``k``'s images with their shapes (consumer); the slot is free again.

        Raises:
            WorldError: The slot was not filled, or a shape larger than the slot.
        """
        if not 0 <= k < self.n or self._state[k] != 1:
            raise WorldError(f"frame slot {k} of {self.n} was not filled by the producer")
        sizes = [int(np.prod(s)) for s in (shape_left, shape_right)]
        if max(sizes) > self.capacity:
            raise WorldError(f"images of shapes {shape_left}, {shape_right} exceed a slot")
        a, b = self._data[k]
        left = a[: sizes[0]].reshape(shape_left).copy()
        right = b[: sizes[1]].reshape(shape_right).copy()
        self._state[k] = 0
        return left, right

    @property
    def free(self) -> int:
        """Slots free now."""
        return int(np.count_nonzero(self._state == 0))

    def touch(self) -> None:
        """Write every slot once (producer, before use): the pages of a new segment are
        mapped at their first write, which would otherwise fall on a pair's copy."""
        for a, b in self._data:
            a[:] = 0
            b[:] = 0

    def release(self, k: int) -> None:
        """Free slot ``k`` again without its consumer (producer: a pair it filled but could
        not announce)."""
        self._state[k] = 0
