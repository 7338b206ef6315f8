"""Cycle assembly and input gating: decoded frames -> one Sample per 10 ms cycle, by bus time.

When a cycle closes (bus time only, so a replay reproduces the live run frame for frame):

1. **Complete**: as soon as every *expected* input frame of the cycle has arrived. Expected are the input frames
   whose DBC period is about one cycle and that are not stale. This is the normal case and gives the lowest
   latency: the last frame of a cycle closes it and the estimate goes out at once.
2. **Next cycle**: a frame that belongs to a later cycle closes the open one (incomplete). A frame's cycle is
   predicted from its own message's last frame: ``k = k_last + round((t - t_last) / P)``, so sensors with
   arbitrary phases on a real bus are grouped correctly. A second frame of a message sent once per cycle (or
   slower) always belongs to a later cycle: a burst after a stall, whose receive timestamps are microseconds
   apart, keeps each of its cycles. Whole cycles without any frame in between are emitted
   as filler cycles (held values, stale mask aged), so a gap in a log gives the cycles the live timer gives.
3. **Timer** (live only, ``close_due``): the daemon maps the wall clock onto bus time and closes a cycle no frame
   closed (the same filler cycles), so STALE_INPUT still goes out on a silent bus. After a burst the grid runs
   ahead of the frames' clock; the timer counts from the grid.

Cycle k has the bus time ``t = anchor + k * CYCLE_S``, the anchor being the first frame's timestamp (the
simulator's t0, so the times match its truth CSV).

Gating like a production ECU: an input silent for more than ``stale_periods`` of its DBC periods (it missed that
many frames: with 3 and 10 ms, the third missed cycle is stale) sets its Input bit in the Sample's stale mask; its
last value is held. A frame is rejected if its value is NaN or out of the DBC range, its DLC is wrong, it is a CAN
FD frame (the contract is classic CAN), it is a duplicate (its message's last bytes again within a quarter period,
while that frame is still in the cycle being assembled: a gateway or a log that repeats a frame), or its rolling
counter repeats (a frozen sender). A rejected frame is counted by cause, logged once then rate-limited, and
otherwise ignored: it neither refreshes the input nor opens or closes a cycle, so junk between good frames
changes nothing. A counter that skips (lost frames) is counted but the value is used. Unknown IDs, error and
remote frames are counted.

Bus time: a frame stamped more than ``REORDER_S`` behind the bus clock or ``CONFIRM_GAP_S`` ahead of it is held
until the next frame. Stamped near it, that one confirms the step: a clock jump, re-based and counted when beyond
``REORDER_S`` back or ``max_gap_s`` forward (live: the ``max_forward_s`` the daemon gives from the wall clock), or
else a silence, filled with cycles. Otherwise the held frame was stamped wrongly on its own, and is counted and
dropped. A smaller step back is a reordering: the bus clock holds, and the frame is placed by its own timestamp
among its message's frames, so one late frame does not shift the others.
"""

from __future__ import annotations

import logging
import math

import can
import numpy as np

from trfcd.estimation.types import CYCLE_S, Input, Sample
from trfcd.io.codec import SIGNAL_NAMES, DecodeError, InputDecoder, sample_from_values
from trfcd.io.health import Health, RateLimitedLog

log = logging.getLogger("trfcd.cycles")

_NEVER = -(1 << 60)  # cycle index of a message never received
REORDER_S = 0.1  # a bus timestamp up to this much behind the last frame's is a reordering, not a clock jump
CONFIRM_GAP_S = 0.5  # a frame this far ahead of the bus clock (or REORDER_S behind) waits for the next frame
CONFIRM_S = 0.1  # which confirms the new clock if it is stamped within this of the frame held
DUPLICATE_PERIODS = 0.25  # the same bytes again within this share of the message's period: a duplicate


class CycleAssembler:
    """Turns input frames into Samples (see the module docstring for when a cycle closes)."""

    def __init__(
        self,
        decoder: InputDecoder,
        health: Health | None = None,
        *,
        stale_periods: float = 3.0,
        check_counters: bool = True,
        cycle_s: float = CYCLE_S,
        max_gap_s: float = 10.0,
        rate_limit_s: float = 10.0,
    ) -> None:
        self.decoder = decoder
        self.health = health if health is not None else Health()
        # inputs the car has no sensor for: stale in every Sample, but no fault (not counted, not in input_faults)
        self._absent = int(getattr(decoder, "absent", 0))
        self.cycle_s = cycle_s
        self.check_counters = check_counters
        self.max_gap_s = max_gap_s
        self.rate_log = RateLimitedLog(log, rate_limit_s)
        self._keys = list(decoder.frames)
        self._index = {key: i for i, key in enumerate(self._keys)}
        srcs = [decoder.frames[k] for k in self._keys]
        self._names = [s.name for s in srcs]
        self._bits = [int(s.inputs) for s in srcs]
        self._periods = [s.period_s for s in srcs]
        # stale once (k - k_last) * cycle > (stale_periods - 0.5) * period  (the N-th missed frame)
        self._stale_after = [(stale_periods - 0.5) * p / cycle_s for p in self._periods]
        # messages expected once per cycle (they make a cycle complete); faster ones never start a new cycle
        self._per_cycle = [0.5 * cycle_s <= p <= 1.5 * cycle_s for p in self._periods]
        self._slow_or_cycle = [p >= 0.75 * cycle_s for p in self._periods]
        n = len(srcs)
        self._last_k = [_NEVER] * n  # cycle index of the last accepted (fresh) frame
        # for expecting a frame, a message never received counts as last seen in the cycle before the first
        self._exp_k = [-1] * n
        self._pred_k = [_NEVER] * n  # cycle index / bus time of the last frame of the id (accepted or not)
        self._pred_t = [-math.inf] * n
        self._last_counter: list[int | None] = [None] * n
        self._last_data: list[bytes] = [b""] * n  # bytes and raw timestamp of the last frame of the id
        self._last_raw_ts = [-math.inf] * n
        self._values = np.zeros(len(SIGNAL_NAMES))
        self._anchor: float | None = None
        self._offset = 0.0  # raw timestamp - bus time, changed by re-basing on a clock jump
        self._last_ts: float | None = None  # last frame's bus time (offset applied)
        self._k_closed: int | None = None  # last closed cycle
        self._open_k: int | None = None
        self._open_ts = 0.0
        self._got = 0  # bit i: message i seen in the open cycle
        self._expected = 0  # bit i: message i expected in the open cycle
        self._stale_mask = 0
        # a frame off the bus clock, held until the next frame says whether the clock moved (i, values, raw
        # timestamp, max_forward_s)
        self._held: tuple[int, dict[int, float], float, float | None] | None = None
        # the next frame confirms a step if stamped this near the frame held (the slowest message's period more, so
        # that a bus left with only slow messages is not taken for a run of outliers)
        self._confirm_s = CONFIRM_S + max(self._periods, default=0.0)

    # ------------------------------------------------------------------ public

    @property
    def last_ts(self) -> float | None:
        """Bus time of the last frame (re-based), None before the first."""
        return self._last_ts

    def feed(self, msg: can.Message, max_forward_s: float | None = None) -> list[Sample]:
        """One received frame; returns the Samples it closed (usually none or one; more after a gap).

        max_forward_s: how far the frame's bus time may lie ahead of the last frame's before it counts as a clock
        jump (live: the wall time between their receptions plus a margin; default ``max_gap_s``, as in a log)."""
        health = self.health
        health.frames_in += 1
        if msg.is_error_frame:
            self._bad("error_frame", "CAN error frame 0x%X", msg.arbitration_id)
            return []
        key = msg.arbitration_id | 0x8000_0000 if msg.is_extended_id else msg.arbitration_id
        i = self._index.get(key)
        if i is None:
            self._bad("unknown_id", "frame 0x%X is not an input", msg.arbitration_id)
            return []
        if msg.is_remote_frame:
            self._bad("remote_frame", "remote frame on input %s", self._names[i])
            return []
        if msg.is_fd:
            self._bad("fd_frame", "CAN FD frame on input %s (the inputs are classic CAN)", self._names[i])
            return []
        raw_ts = float(msg.timestamp)
        if not math.isfinite(raw_ts):
            self._bad("timestamp", "non-finite timestamp on %s", self._names[i])
            return []
        # an unusable frame is counted and then ignored: it neither opens nor closes a cycle, nor moves the clock
        try:
            _, values, counter = self.decoder.decode(msg)
        except DecodeError as exc:
            self._bad(exc.cause, "%s", exc)
            return []
        data = bytes(msg.data)
        # a duplicate: the same bytes again, soon, and its message's last frame is in the cycle being assembled (or
        # the one just closed). In a burst of cycles after a stall the next frame is a cycle later than that.
        current = self._open_k if self._open_k is not None else self._k_closed
        if (
            data == self._last_data[i]
            and 0.0 <= raw_ts - self._last_raw_ts[i] < DUPLICATE_PERIODS * self._periods[i]
            and self._pred_k[i] == current
        ):
            self._bad(
                "duplicate",
                "%s: the same frame again %.1f ms later",
                self._names[i],
                1e3 * (raw_ts - self._last_raw_ts[i]),
            )
            return []
        self._last_data[i] = data
        self._last_raw_ts[i] = raw_ts
        if counter is not None and self.check_counters:
            prev = self._last_counter[i]
            self._last_counter[i] = counter
            if prev is not None:
                mod = self.decoder.frames[key].counter_modulo
                if counter == prev:
                    self._bad("counter", "%s: rolling counter repeated (%d): frame not fresh", self._names[i], counter)
                    return []
                if counter != (prev + 1) % mod:
                    self._bad("counter", "%s: rolling counter skipped %d -> %d", self._names[i], prev, counter)

        out: list[Sample] = []
        if self._last_ts is not None:
            dt = raw_ts - self._offset - self._last_ts
            held = self._held
            if dt < -REORDER_S or dt > min(self._ahead(max_forward_s), CONFIRM_GAP_S):
                # a jump of the clock, or the end of a silence, or one frame stamped wrongly: the next frame tells
                if held is None or abs(raw_ts - held[2]) > self._confirm_s:
                    if held is not None:
                        self._outlier(held)
                    self._held = (i, values, raw_ts, max_forward_s)
                    return out
                self._held = None  # confirmed: the frame held is placed first, then this one
                self._place(held[0], held[1], held[2], held[3], out)
            elif held is not None:  # the clock stayed: the frame held was stamped alone
                self._held = None
                self._outlier(held)
        self._place(i, values, raw_ts, max_forward_s, out)
        return out

    def _ahead(self, max_forward_s: float | None) -> float:
        """How far ahead of the bus clock a frame may be stamped before it is a clock jump, s."""
        return self.max_gap_s if max_forward_s is None else min(self.max_gap_s, max_forward_s)

    def _outlier(self, held: tuple[int, dict[int, float], float, float | None]) -> None:
        i, _, raw_ts, _ = held
        self._bad(
            "timestamp",
            "%s: a frame stamped %+.3f s off the bus clock, alone: dropped",
            self._names[i],
            raw_ts - self._offset - (self._last_ts or 0.0),
        )

    def _place(
        self, i: int, values: dict[int, float], raw_ts: float, max_forward_s: float | None, out: list[Sample]
    ) -> None:
        """Put an accepted frame into its cycle (re-basing a clock jump), closing the cycles it completes."""
        health = self.health
        ts = raw_ts - self._offset
        frame_ts = ts  # the frame's own time, for its place among its message's frames
        late = False
        if self._last_ts is not None:
            dt = ts - self._last_ts
            if dt < -REORDER_S or dt > self._ahead(max_forward_s):
                direction = "backward" if dt < 0 else "forward"
                health.time_jumps[direction] += 1
                self.rate_log(f"time_{direction}", "bus time jumped %+.3f s; re-based", dt)
                if self._open_k is not None:
                    out.append(self._close())
                # continue the grid: the frame arrives one period after its message's last one
                target = self._pred_t[i] + self._periods[i] if self._pred_t[i] > -math.inf else self._last_ts
                target = max(target, self._last_ts)
                self._offset += ts - target
                ts = frame_ts = target
            elif dt < 0:
                ts = self._last_ts  # a reordering: keep bus time monotonic
                late = True
        self._last_ts = ts
        if self._anchor is None:
            self._anchor = ts

        # which cycle does the frame belong to?
        k_frame = self._predict(i, frame_ts)
        if self._open_k is not None and k_frame > self._open_k:
            out.append(self._close())
        if self._open_k is None:
            k_new = self._k_closed + 1 if self._k_closed is not None else 0
            k_new = max(k_new, k_frame)
            out.extend(self._fill_until(k_new))
            self._open(k_new, ts)
        assert self._open_k is not None
        # A frame re-syncs its message to the cycle it joined. A late one (stamped before the last frame) of an
        # older cycle joins the open cycle too, its value being the freshest, but it does not complete that
        # cycle, and its message's next frame is predicted from the late frame's own cycle and time: else that
        # frame would close the open cycle early, and the message would run a cycle ahead from then on.
        behind = late and k_frame < self._open_k
        if not behind:
            self._got |= 1 << i
        self._pred_k[i] = k_frame if behind else self._open_k
        self._pred_t[i] = frame_ts
        vals = self._values
        for index, value in values.items():
            vals[index] = value
        self._last_k[i] = self._open_k
        self._exp_k[i] = self._open_k
        if self._got & self._expected == self._expected and self._expected:
            out.append(self._close())

    def close_due(self, bus_now: float, grace_cycles: float = 0.5) -> list[Sample]:
        """Live timer: close the open cycle and emit filler cycles whose end (+ grace) is before `bus_now`."""
        out: list[Sample] = []
        if self._anchor is None:
            return out
        # bus_now is on the frames' clock; after a burst the grid runs ahead of it: by how much the last frame's
        # cycle (the latest of any message's) is later than that frame, beyond a cycle's phase
        lead = max(0.0, self._t(max(self._pred_k)) - (self._last_ts or 0.0) - self.cycle_s)
        limit = bus_now + lead - (1.0 + grace_cycles) * self.cycle_s
        if self._open_k is not None:
            if self._t(self._open_k) <= limit:
                out.append(self._close())
            else:
                return out
        k = (self._k_closed if self._k_closed is not None else -1) + 1
        while self._t(k) <= limit and len(out) < 1000:
            out.extend(self._fill_until(k + 1))
            k += 1
        self.health.timer_cycles += len(out)
        return out

    def flush(self) -> list[Sample]:
        """End of input (a log): close the open cycle."""
        if self._held is not None:  # the log's last frame jumped, and nothing came after it to confirm it
            self._outlier(self._held)
            self._held = None
        return [self._close()] if self._open_k is not None else []

    # ----------------------------------------------------------------- private

    def _t(self, k: int) -> float:
        return (self._anchor or 0.0) + k * self.cycle_s

    def _bad(self, cause: str, message: str, *args: object) -> None:
        self.health.bad_frames[cause] += 1
        self.rate_log(cause, message, *args)

    def _predict(self, i: int, ts: float) -> int:
        """Cycle index of a frame of message i at bus time ts, from that message's own last frame."""
        if self._pred_k[i] == _NEVER or not self._slow_or_cycle[i]:
            if self._open_k is not None:
                return self._open_k
            if self._k_closed is None:
                return 0
            return self._k_closed + max(1, round((ts - self._open_ts) / self.cycle_s))
        steps = round((ts - self._pred_t[i]) / self.cycle_s)
        # at least the next cycle: a message sent once per cycle (or slower) has one frame per cycle, whatever
        # the timestamps say (after a stall, live receive timestamps collapse a burst of cycles into microseconds)
        return self._pred_k[i] + max(1, steps)

    def _stale_at(self, k: int, last_k: list[int] | None = None) -> int:
        """Indices bitmask of messages stale at cycle k."""
        mask = 0
        for i, last in enumerate(self._last_k if last_k is None else last_k):
            if last == _NEVER or (k - last) > self._stale_after[i]:
                mask |= 1 << i
        return mask

    def _open(self, k: int, ts: float) -> None:
        self._open_k = k
        self._open_ts = ts
        self._got = 0
        stale = self._stale_at(k, self._exp_k)
        self._expected = sum(1 << i for i, per in enumerate(self._per_cycle) if per and not stale & (1 << i))

    def _fill_until(self, k_stop: int) -> list[Sample]:
        """Filler cycles from the next unclosed one up to (not including) k_stop: held values, aged stale mask."""
        out: list[Sample] = []
        k = self._k_closed + 1 if self._k_closed is not None else k_stop
        while k < k_stop:
            out.append(self._make_sample(k))
            self._k_closed = k
            k += 1
        return out

    def _close(self) -> Sample:
        k = self._open_k
        assert k is not None
        sample = self._make_sample(k)
        self._k_closed = k
        self._open_k = None
        self._got = 0
        self._expected = 0
        return sample

    def _make_sample(self, k: int) -> Sample:
        stale_idx = self._stale_at(k)
        mask = 0
        for i, bits in enumerate(self._bits):
            if stale_idx & (1 << i):
                mask |= bits
        new = mask & ~self._stale_mask
        if new:
            self.health.stale_inputs += bin(new).count("1")
            self.rate_log(f"stale_{Input(new).name}", "input stale: %s", Input(new).name)
        recovered = self._stale_mask & ~mask
        if recovered and self.health.cycles > 0:
            name = Input(recovered).name
            self.rate_log(f"recovered_{name}", "input recovered: %s", name, level=logging.INFO)
        self._stale_mask = mask
        self.health.input_faults = mask
        self.health.cycles += 1
        if mask:
            self.health.stale_cycles += 1
        return sample_from_values(self._t(k), self._values, mask | self._absent)
