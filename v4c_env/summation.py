"""numpy's summation order as a compiled function, so that a numba kernel's sums and means equal
numpy's bit for bit (`np.add.reduce` / `np.sum` / `np.mean` of a contiguous float64 vector, or along
the contiguous last axis of an array). Imports nothing of the project.
"""

from __future__ import annotations

import numba
import numpy as np

_PAIRWISE_BLOCK = 128  # numpy's PW_BLOCKSIZE


@numba.njit(cache=True)
def pairwise_sum(a, start, n):
    """numpy's sum of the contiguous float64 a[start:start + n] (`np.add.reduce`, so `np.mean` is
    this / n), bit for bit but for the sign of a zero sum: 8 accumulators per block of at most 128
    values, a longer run the sum of its two halves (the first a multiple of 8 long)."""
    if n <= _PAIRWISE_BLOCK:
        return _block_sum(a, start, n)
    # numpy's recursion, walked with explicit stacks (a cached numba function must not recurse):
    # a task is a run to sum, or (length -1) the sum of the last two values.
    task_start = np.empty(128, dtype=np.int64)
    task_n = np.empty(128, dtype=np.int64)
    values = np.empty(64)
    tasks, count = 1, 0
    task_start[0], task_n[0] = start, n
    while tasks:
        tasks -= 1
        first, length = task_start[tasks], task_n[tasks]
        if length < 0:
            count -= 1
            values[count - 1] = values[count - 1] + values[count]
        elif length <= _PAIRWISE_BLOCK:
            values[count] = _block_sum(a, first, length)
            count += 1
        else:
            half = length // 2
            half -= half % 8
            task_n[tasks] = -1  # combine, after the right half, after the left half
            task_start[tasks + 1], task_n[tasks + 1] = first + half, length - half
            task_start[tasks + 2], task_n[tasks + 2] = first, half
            tasks += 3
    return values[0]


@numba.njit(cache=True)
def _block_sum(a, start, n):
    """numpy's pairwise sum of a run of at most 128 values."""
    if n < 8:
        res = 0.0
        for i in range(start, start + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[start], a[start + 1], a[start + 2], a[start + 3]
    r4, r5, r6, r7 = a[start + 4], a[start + 5], a[start + 6], a[start + 7]
    i = 8
    while i < n - (n % 8):
        b = start + i
        r0 += a[b]
        r1 += a[b + 1]
        r2 += a[b + 2]
        r3 += a[b + 3]
        r4 += a[b + 4]
        r5 += a[b + 5]
        r6 += a[b + 6]
        r7 += a[b + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[start + i]
        i += 1
    return res
