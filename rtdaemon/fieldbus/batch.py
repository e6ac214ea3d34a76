"""The frame collector with a batch path: a cycle's source frames checked and booked together.

:class:`BatchCollector` is a :class:`rtdaemon.fieldbus.collect.FrameCollector` (the reference,
frame by frame) whose source frames (encoders, torque) are not decoded as they are read:
:meth:`BatchCollector.gather` copies each one's payload into its row of a preallocated buffer
(:class:`drivers.batch_codec.SourceBatch`) and :meth:`BatchCollector.flush` then checks and books
all of them in numpy calls over the sources: the CRC of every row, the alive counters through
the E2E receivers' transition table (:class:`drivers.e2e_batch.E2EP01Batch`), the values of each
layout group, the plausibility of every encoder and torque, and the booking of what passed.

The results are the reference's, frame for frame (``tests/rtdaemon/test_batch_collector.py``
feeds random valid and corrupted cycles to both and compares values, every rejection with its
reason, counters, freshness and the receivers' state). What makes that hold:

* a flush holds at most one frame per source, in arrival order: a second frame of a source
  flushes the first before it is taken, and so does every frame that is not a source's
  (heartbeat, PAYLOAD, SYNC echo, error frame, unknown id) or that the reference rejects
  before decoding (wrong length, not bytes), which then goes through the reference's
  ``accept`` itself. So the only order within a flush is between different sources, and the
  state that depends on it (the first implausible value, the last rejection, the order the
  rejection counter first saw its reasons) is booked by a loop over the rejected rows in
  arrival order, which the reference's own helpers do;
* everything rare (a rejection, a duplicate in the cycle, a superseding frame) leaves the
  vectorized path for that loop; a clean cycle is a fixed number of numpy calls whatever the
  joint count.

The drain (:func:`rtdaemon.fieldbus.drain.drain`) calls :meth:`flush` whenever the queue is
empty, so "every source answered" is judged on checked frames as before, and at its end.

The compiled kernel (:mod:`rtdaemon.fieldbus._flush_kernel`, ``kernels``: see
:mod:`rtdaemon.kernels`) does the clean case of both halves in C, on the objects above: its
``gather`` copies the common frame (a source's, of its length, its row not pending and not yet
delivered this cycle) and hands every other one to the Python :meth:`gather`; its ``flush``
checks every pending row (CRC, counter, E2E transition, values, plausibility) and, when all of
them pass, books them as the numpy path books them. When any does not (or a pending row was
delivered before this cycle: the duplicate test), it changes nothing and the numpy path runs,
so every rejection keeps the one implementation above. :attr:`BatchCollector.kernel_path` says
which ran; ``tests/rtdaemon/test_batch_collector.py`` compares the reference, the batch with the
kernel and the batch without it.
"""

from __future__ import annotations

import math
import types
from typing import Any

import numpy as np

from drivers import FrameCodec, FrameStatus
from drivers.batch_codec import SourceBatch
from drivers.crc8 import TABLE
from drivers.e2e import delta_counter
from drivers.e2e_batch import (
    CODE_REPEATED,
    CODE_WRONG_SEQUENCE,
    IN_BAD_COUNTER,
    IN_NO_NEW_DATA,
    IN_NONE,
    IN_WRONG_CRC,
    E2EP01Batch,
)
from drivers.errors import FrameSetError
from rtdaemon.core.plausibility import PlausibilityBounds
from rtdaemon.fieldbus.collect import FrameCollector, Rejection
from rtdaemon.kernels import describe, load_kernel

__all__ = ["FLUSH_KERNEL", "BatchCollector"]

#: the compiled kernel's module (rtdaemon.kernels.load_kernel)
FLUSH_KERNEL = "rtdaemon.fieldbus._flush_kernel"

#: payload types the batch copies; anything else goes to the reference (which says NOT_BYTES
#: for what struct cannot unpack)
_BYTES = (bytearray, bytes)
_OK = FrameStatus.OK


class BatchCollector(FrameCollector):
    """:class:`FrameCollector` with the batch path (see the module docstring).

    ``kernels``: ``auto``, ``compiled`` or ``python`` (:func:`rtdaemon.kernels.load_kernel`):
    whether the clean case runs in the compiled kernel; :attr:`kernel_path` says which runs.

    :raises FrameSetError: a frame set the batch cannot view (the caller keeps the reference).
    :raises rtdaemon.kernels.KernelError: ``compiled`` and the kernel is not built.
    """

    def __init__(
        self,
        codec: FrameCodec,
        n_joints: int,
        *,
        fd: bool,
        motor_position_rad: np.ndarray | None = None,
        motor_velocity_rad_s: np.ndarray | None = None,
        torque_nm: np.ndarray | None = None,
        plausibility: PlausibilityBounds | None = None,
        kernels: str = "auto",
    ) -> None:
        super().__init__(
            codec,
            n_joints,
            fd=fd,
            motor_position_rad=motor_position_rad,
            motor_velocity_rad_s=motor_velocity_rad_s,
            torque_nm=torque_nm,
            plausibility=plausibility,
        )
        n, s = n_joints, self.n_sources
        rows = SourceBatch.group_rows(codec, self.source_ids)
        if rows[0] != range(n):
            raise FrameSetError("the encoder frames do not share one layout; no batch view")
        # D: what plausibility squares and bounds, in one vector: the position steps (n), the
        # velocity disagreements (n), the torques in joint order (the torque frames carry the
        # joints in order); the torque groups decode straight into their part of it
        n_torques = 0
        for g in rows[1:]:
            for r in g:
                layout = codec.layout_of(self.source_ids[r])
                assert layout is not None  # a torque source has its layout
                n_torques += len(layout.values)
        self._d = np.zeros(2 * n + n_torques)
        self._enc_values = np.zeros((2, n))  # position, velocity (rows of one array)
        outs: list[np.ndarray | None] = [self._enc_values.T]
        at = 2 * n
        for g in rows[1:]:
            k = len(codec.layout_of(self.source_ids[g.start]).values)  # type: ignore[union-attr]
            outs.append(self._d[at : at + k * len(g)].reshape(len(g), k))
            at += k * len(g)
        self.batch = batch = SourceBatch(codec, self.source_ids, outs)
        self._enc = batch.groups[0]
        if not self._enc.encoder:
            raise FrameSetError("the first sources are not encoder frames; no batch view")
        self._torque_groups = batch.groups[1:]
        self._e2e = E2EP01Batch(s)
        self._row_of_id = batch.row_of_id
        self._length = batch.length
        self._start = batch.start
        self._buf = batch.buf
        # the batch in progress: pending rows in arrival order, their receive times
        self._pending = [False] * s
        self._order: list[int] = []
        self._t_pending = [math.nan] * s
        #: a pending row already delivered this cycle (a duplicate or a backlog's next frame)
        self._again = False
        self._all_true = [True] * s
        # reused arrays
        self._inputs = np.full(s, IN_NONE, dtype=np.intp)
        self._pending_arr = np.zeros(s, dtype=bool)
        self._idle_arr = np.zeros(s, dtype=bool)
        self._acc = np.zeros(s, dtype=bool)
        self._nibble = np.zeros(s, dtype=np.uint8)
        self._alarm = np.zeros(s, dtype=bool)
        self._prev = np.full(n, math.nan)
        self._pos = self._enc_values[0]
        self._vel = self._enc_values[1]
        self._step = self._d[:n]
        self._off = self._d[n : 2 * n]
        self._torques = self._d[2 * n :]
        # squared bounds of D (reference: step², off², τ² against the squared bound)
        bound_sq = list(self._jump_sq) + list(self._vtol_sq)
        for r in range(n, s):
            bound_sq += [float(b) * float(b) for b in self._trange[r - n]]
        self._bound_sq = np.array(bound_sq, dtype=float)
        self._d_sq = np.zeros_like(self._d)
        self._over = np.zeros(len(self._d), dtype=bool)
        # per source: any element of D over its bound (encoder j: its step or its velocity;
        # a torque frame: any of its torques); views of _over per torque group
        self._violations = np.zeros(s, dtype=bool)
        self._over_step = self._over[:n]
        self._over_off = self._over[n : 2 * n]
        self._over_torque: list[tuple[np.ndarray, np.ndarray]] = []
        at = 2 * n
        for g in rows[1:]:
            k = len(codec.layout_of(self.source_ids[g.start]).values)  # type: ignore[union-attr]
            self._over_torque.append(
                (
                    self._over[at : at + k * len(g)].reshape(len(g), k),
                    self._violations[g.start : g.stop],
                )
            )
            at += k * len(g)
        #: trailer byte -> alive counter input, -> status nibble
        self._alive_of = np.arange(256, dtype=np.intp) & 0x0F
        self._nibble_of = (np.arange(256) >> 4).astype(np.uint8)
        self._acc_enc = self._acc[:n]
        self._acc_tq = self._acc[n:]
        self._nibble_enc = self._nibble[:n]
        self._nibble_tq = self._nibble[n:]
        self._one_torque_block = n_torques == n
        # --- the compiled clean case (the module docstring), built once on the objects above
        module = load_kernel(FLUSH_KERNEL, kernels)
        #: "compiled": the kernel does the clean case; "python": the numpy path does all
        self.kernel_path = describe(module)
        self._kernel: Any = None
        #: the kernel's gather of a whole drain batch (rtdaemon.fieldbus.drain), None without it
        self.gather_many: Any = None
        if module is not None:
            self._kernel = self._build_kernel(module, batch, rows, n)
            # the drain calls gather per frame: the kernel's own, which hands what it does not
            # take to the Python one below
            self.gather = self._kernel.gather  # type: ignore[method-assign]
            self.gather_many = self._kernel.gather_many

    def _build_kernel(self, module: Any, batch: SourceBatch, rows: list[range], n: int) -> Any:
        """The kernel object: views of this collector's buffers, its lists, and the plan (per
        row: start, length, CRC seed; per value: where its raw integer is, its scale and
        offset, its place in D, where it is booked)."""
        fields = []
        at = 2 * n
        for g, group_rows in zip(batch.groups, rows, strict=True):
            k = g.n_values
            for i, row in enumerate(group_rows):
                first = batch.start[row]
                for v, (dtype, offset) in enumerate(g.fields):
                    dt = np.dtype(dtype)
                    if g.encoder:
                        dest, book = (row, -1) if v == 0 else (n + row, -1)
                    else:
                        dest, book = at + i * k + v, g.first[i] + v
                    fields.append(
                        (
                            row,
                            first + offset,
                            dt.itemsize,
                            int(dt.kind == "i"),
                            g.scales[v],
                            g.offsets[v],
                            int(g.has_offsets),
                            dest,
                            book,
                        )
                    )
            if not g.encoder:
                at += k * len(group_rows)
        next_index, codes = self._e2e.tables()
        return module.FlushKernel(
            buf=batch.buf,
            crc_table=bytes(TABLE),
            e2e_state=self._e2e.state,
            e2e_next=next_index,
            e2e_code=codes,
            motor_position_rad=self.motor_position_rad,
            motor_velocity_rad_s=self.motor_velocity_rad_s,
            previous_position=self._prev,
            torque_nm=self.torque_nm,
            drive_status=self.drive_status,
            daq_status=self.daq_status,
            pending=self._pending,
            t_pending=self._t_pending,
            t_rx=self._t_rx,
            got=self._got,
            order=self._order,
            row_of_id=self._row_of_id,
            rows=tuple(
                (batch.start[r], batch.length[r], batch.crc_seed[r]) for r in range(self.n_sources)
            ),
            fields=fields,
            bound_sq=[float(b) for b in self._bound_sq],
            inv_period=float(self._inv_period),
            n_joints=n,
            slow_gather=types.MethodType(BatchCollector.gather, self),
        )

    # ------------------------------------------------------------------ per frame

    def gather(self, can_id: int, data: Any, t_rx_s: float) -> bool:
        """Take one received frame into the batch (a source's), or through the reference
        (anything else, after flushing what is pending). True when a flush this caused
        brought fresh values."""
        row = self._row_of_id.get(can_id)
        if row is not None and data.__class__ in _BYTES and len(data) == self._length[row]:
            fresh = self.flush() if self._pending[row] else False
            start = self._start[row]
            self._buf[start : start + len(data)] = data
            self._pending[row] = True
            self._order.append(row)
            self._t_pending[row] = t_rx_s
            if self._got[row]:
                self._again = True
            return fresh
        if row is not None and data.__class__ not in _BYTES:
            # a buffer the reference decodes (a memoryview): its bytes are the frame
            status = self._decode(can_id, data).status
            if status is _OK or status is FrameStatus.BAD_CRC or status is FrameStatus.BAD_COUNTER:
                return self.gather(can_id, bytes(data), t_rx_s)
        fresh = self.flush() if self._order else False
        # not a source frame, or one the reference rejects before its counter (length, not
        # bytes): the reference books it (never fresh, never a receiver's business)
        FrameCollector.accept(self, can_id, data, t_rx_s)
        return fresh

    def accept(self, can_id: int, data: bytes | bytearray, t_rx_s: float) -> bool:
        """One frame, checked and booked at once (the reference's contract, on the batch's
        state): True when it brought fresh values for a source."""
        fresh = self.gather(can_id, data, t_rx_s)
        return self.flush() or fresh

    def accept_error_frame(self, can_id: int, data: bytes | bytearray = b"") -> Any:
        if self._order:
            self.flush()
        return super().accept_error_frame(can_id, data)

    def accept_own_frame(self, can_id: int) -> None:
        if self._order:
            self.flush()
        super().accept_own_frame(can_id)

    # ------------------------------------------------------------------ per batch

    def flush(self) -> bool:
        """Check and book every pending source frame; True when one brought fresh values."""
        order = self._order
        if not order:
            return False
        if self._kernel is not None and not self._again:
            # 2 * rows booked + alarm, the batch done (order emptied); -1: nothing done
            booked = self._kernel.flush()
            if booked >= 0:
                n_acc = booked >> 1
                if booked & 1:
                    self.status_alarm = True
                self.n_got += n_acc
                self.accepted += n_acc
                if not self.all_ever_got:
                    # the rows fresh this cycle: this flush's and earlier ones' (already ever)
                    ever = self.ever_got
                    for row, got in enumerate(self._got):
                        if got:
                            ever[row] = True
                    self.all_ever_got = bool(ever.all())
                return True
        batch = self.batch
        trailer = batch.trailer
        crc_bad = batch.crc_bad()
        inputs = self._alive_of.take(trailer, out=self._inputs, mode="clip")
        np.putmask(inputs, crc_bad, IN_WRONG_CRC)
        pending = self._pending
        full = len(order) == self.n_sources
        if not full:
            np.copyto(self._pending_arr, pending)
            np.logical_not(self._pending_arr, out=self._idle_arr)
            np.putmask(inputs, self._idle_arr, IN_NONE)
        duplicates: list[int] | None = None
        if self._again:
            duplicates = self._take_again(order, inputs)
        codes = self._e2e.step(inputs)
        fresh = self._e2e.fresh
        # --- values, and their plausibility in one vector (see __init__)
        self._enc.decode()
        for g in self._torque_groups:
            g.decode()
        step = np.subtract(self._pos, self._prev, out=self._step)
        np.multiply(step, self._inv_period, out=self._off)
        np.subtract(self._vel, self._off, out=self._off)
        np.multiply(self._d, self._d, out=self._d_sq)
        np.greater(self._d_sq, self._bound_sq, out=self._over)
        violations = self._violations
        np.logical_or(self._over_step, self._over_off, out=violations[: self.n])
        for over, violated in self._over_torque:
            np.logical_or.reduce(over, axis=1, out=violated)
        acc = np.greater(fresh, violations, out=self._acc)  # fresh, nothing over
        n_acc = int(np.count_nonzero(acc))
        # --- booking what passed
        if n_acc:
            self._book(acc, n_acc, full and n_acc == len(order))
        if n_acc != len(order):
            self._reject_rows(order, inputs, codes, acc, duplicates)
        # --- the batch is done
        for row in order:
            pending[row] = False
        order.clear()
        self._again = False
        return n_acc > 0

    def _take_again(self, order: list[int], inputs: np.ndarray) -> list[int]:
        """Rows delivered earlier this cycle: the reference's duplicate test, before E2E. The
        source's next frame supersedes the earlier one; anything else is a duplicate (kept
        out of the receiver: no input)."""
        duplicates = []
        got = self._got
        for row in order:
            if not got[row]:
                continue
            alive = int(inputs[row])
            if alive > 14:  # a CRC or counter failure: rejected before the duplicate test
                continue
            if delta_counter(self._e2e.last_valid_counter(row), alive) != 1:
                inputs[row] = IN_NONE
                duplicates.append(row)
                continue
            self.superseded += 1
            self.n_got -= 1
            got[row] = False
        return duplicates

    def _book(self, acc: np.ndarray, n_acc: int, all_of_them: bool) -> None:
        pos = self._pos
        nibble = self._nibble_of.take(self.batch.trailer, out=self._nibble, mode="clip")
        if all_of_them:
            self.motor_position_rad[:] = pos
            self.motor_velocity_rad_s[:] = self._vel
            self._prev[:] = pos
            self.drive_status[:] = self._nibble_enc
            self.daq_status[:] = self._nibble_tq
            if self._one_torque_block:
                self.torque_nm[:] = self._torques
            else:
                self._book_torques(acc)
            if np.count_nonzero(nibble):
                self.status_alarm = True
            self._t_rx[:] = self._t_pending
            self._got[:] = self._all_true
        else:
            acc_enc = self._acc_enc
            np.copyto(self.motor_position_rad, pos, where=acc_enc)
            np.copyto(self.motor_velocity_rad_s, self._vel, where=acc_enc)
            np.copyto(self._prev, pos, where=acc_enc)
            np.copyto(self.drive_status, self._nibble_enc, where=acc_enc)
            np.copyto(self.daq_status, self._nibble_tq, where=self._acc_tq)
            self._book_torques(acc)
            if np.count_nonzero(np.logical_and(nibble, acc, out=self._alarm)):
                self.status_alarm = True
            t_rx, got, t_pending = self._t_rx, self._got, self._t_pending
            for row in self._order:
                if acc[row]:
                    t_rx[row] = t_pending[row]
                    got[row] = True
        self.n_got += n_acc
        self.accepted += n_acc
        if not self.all_ever_got:
            ever = self.ever_got
            for row in self._order:
                if acc[row]:
                    ever[row] = True
            self.all_ever_got = bool(ever.all())

    def _book_torques(self, acc: np.ndarray) -> None:
        torque_nm = self.torque_nm
        for g in self._torque_groups:
            values = g.values
            k = g.n_values
            for i, first in enumerate(g.first):
                if acc[g.rows.start + i]:
                    torque_nm[first : first + k] = values[i]

    def _reject_rows(
        self,
        order: list[int],
        inputs: np.ndarray,
        codes: np.ndarray,
        acc: np.ndarray,
        duplicates: list[int] | None,
    ) -> None:
        """The rejected rows, in arrival order, through the reference's bookkeeping."""
        n = self.n
        ids = self.source_ids
        for row in order:
            if acc[row]:
                continue
            can_id = ids[row]
            inp = int(inputs[row])
            code = int(codes[row])
            if duplicates and row in duplicates:
                self._reject(Rejection.DUPLICATE, can_id, row)
            elif inp == IN_WRONG_CRC:
                self._reject(Rejection.BAD_CRC, can_id, row)
            elif inp == IN_BAD_COUNTER:
                self._reject(Rejection.BAD_COUNTER, can_id, row)
            elif code == CODE_REPEATED:
                self._reject(Rejection.REPEATED, can_id, row)
            elif code == CODE_WRONG_SEQUENCE:
                self._reject(Rejection.WRONG_SEQUENCE, can_id, row)
            elif row < n:
                self._encoder_implausible(
                    can_id, row, float(self._step[row]), float(self._off[row])
                )
            else:
                for g in self._torque_groups:
                    if row in g.rows:
                        i = row - g.rows.start
                        self._torque_implausible(
                            can_id, row, g.first[i], tuple(g.values[i].tolist())
                        )

    # ------------------------------------------------------------------ per cycle

    def end_cycle(self) -> None:
        """Book what is pending, then tell the receivers of silent sources (one step)."""
        if self._order:
            self.flush()
        if self.n_got != self.n_sources:
            inputs = self._inputs
            inputs.fill(IN_NONE)
            n = self.n
            for s, got in enumerate(self._got):
                if not got:
                    inputs[s] = IN_NO_NEW_DATA
                    if s < n:
                        # the next position is two cycles from the last: no rate check
                        self._prev[s] = math.nan
            self._e2e.step(inputs)

    def forget_previous(self) -> None:
        self._prev.fill(math.nan)

    # ------------------------------------------------------------------ inspection

    def receiver(self, source: int) -> Any:
        """Source ``source``'s E2E receiver state as a reference receiver (tests)."""
        return self._e2e.receiver(source)

    def previous_position(self, joint: int) -> float:
        """The last accepted motor position of ``joint`` (NaN: none to compare with)."""
        return float(self._prev[joint])
