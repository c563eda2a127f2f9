"""Shared memory: a seqlock block's readers never see a torn write."""

from __future__ import annotations

import numpy as np


def test_a_writer_stopped_mid_write_leaves_the_previous_values_readable():
    from constrained_servo.runtime.shm import SeqBlock

    buf = memoryview(bytearray(SeqBlock.nbytes(3)))
    block = SeqBlock(buf, 0, 3)
    assert block.version == 0 and not block.read().any()
    block.write(np.array([1.0, 2.0, 3.0]))
    block.write(np.array([4.0, 5.0, 6.0]))
    assert block.version == 2
    # the writer starts the next write and stops there (preempted, or dead)
    k = 1 - int(block._latest[0])
    block._copies[k][0][0] += 1
    block._copies[k][1][:] = np.nan
    np.testing.assert_array_equal(block.read(), [4.0, 5.0, 6.0])
    assert block.version == 2  # the unfinished write does not count
