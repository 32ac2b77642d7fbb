"""Bus budget (DESIGN 3.3): bits per frame with worst-case stuffing, load per cycle, and
the refuse/warn rule that ``hil run``, the daemon and ``hil jitter`` apply.

Worst-case bits of a classic base-format frame with n data bytes, interframe space
included: 8n + 47 + floor((33 + 8n) / 4). The nominal (no stuffing) figure is 8n + 47.
Per cycle = SYNC + every PDO actually sent, averaged over the cycles (a PDO sent every
4th SYNC counts a quarter); the busiest single cycle is reported beside it.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Iterable

from drivers.protocol.constants import BITRATE_BPS

WARN_FRACTION = 0.70
REFUSE_FRACTION = 1.00


def frame_bits(n_bytes: int, stuffing: bool = True) -> int:
    """Bits on the wire of one classic 11-bit frame with ``n_bytes`` of data (IFS included)."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"classic CAN frames carry 0..8 data bytes, got {n_bytes}")
    bits = 8 * n_bytes + 47
    if stuffing:
        bits += (33 + 8 * n_bytes) // 4
    return bits


def load_fraction(bits: float, duration_ns: float, bitrate_bps: float) -> float:
    """Fraction of ``duration_ns`` that ``bits`` occupy the bus at ``bitrate_bps`` (the bus load)."""
    return bits * 1e9 / (bitrate_bps * duration_ns)


def bits_for_counts(counts_by_length: Iterable[int], stuffing: bool = True) -> int:
    """Bits on the wire of frames counted by data length (index 0..8 = bytes of data)."""
    return sum(int(n) * frame_bits(k, stuffing) for k, n in enumerate(counts_by_length))


class BudgetLevel(enum.Enum):
    OK = "ok"
    WARN = "warn"
    REFUSE = "refuse"


@dataclass(frozen=True)
class PeriodicFrame:
    """A frame sent every ``every``-th cycle (1 = every cycle) with ``n_bytes`` of data."""

    n_bytes: int
    every: int = 1
    name: str = ""


@dataclass(frozen=True)
class CycleBudget:
    """Load of the cyclic traffic at a given rate and bit rate.

    The load is the average over cycles of the frames actually sent (a frame sent every
    4th SYNC counts a quarter); ``bits_worst_cycle`` is the busiest single cycle, which
    decides whether the last frame still arrives within that period.
    """

    frames: tuple[PeriodicFrame, ...]
    period_ns: int
    bitrate_bps: int

    @property
    def bits_worst(self) -> float:
        """Average bits per cycle, worst-case stuffing."""
        return sum(frame_bits(f.n_bytes) / f.every for f in self.frames)

    @property
    def bits_nominal(self) -> float:
        """Average bits per cycle, no stuffing."""
        return sum(frame_bits(f.n_bytes, stuffing=False) / f.every for f in self.frames)

    @property
    def bits_worst_cycle(self) -> int:
        """Bits of the busiest cycle (every periodic frame due at once), worst-case stuffing."""
        return sum(frame_bits(f.n_bytes) for f in self.frames)

    @property
    def frames_per_cycle(self) -> float:
        return sum(1 / f.every for f in self.frames)

    @property
    def load_worst(self) -> float:
        """Fraction of the period the frames occupy the bus, worst-case stuffing (average)."""
        return load_fraction(self.bits_worst, self.period_ns, self.bitrate_bps)

    @property
    def load_nominal(self) -> float:
        return load_fraction(self.bits_nominal, self.period_ns, self.bitrate_bps)

    @property
    def load_worst_cycle(self) -> float:
        return load_fraction(self.bits_worst_cycle, self.period_ns, self.bitrate_bps)

    @property
    def wire_time_ns(self) -> int:
        """Time the busiest cycle's frames take on the wire, worst-case stuffing."""
        return self.bits_worst_cycle * 1_000_000_000 // self.bitrate_bps

    @property
    def level(self) -> BudgetLevel:
        if self.load_worst > REFUSE_FRACTION:
            return BudgetLevel.REFUSE
        if self.load_worst > WARN_FRACTION:
            return BudgetLevel.WARN
        return BudgetLevel.OK

    def describe(self) -> str:
        rate = 1e9 / self.period_ns
        return (
            f"bus load {self.load_worst:.1%} worst-case stuffing ({self.load_nominal:.1%} nominal, "
            f"busiest cycle {self.load_worst_cycle:.1%}): {self.frames_per_cycle:.2f} frames, "
            f"{self.bits_worst:.0f} bits per {self.period_ns} ns cycle ({rate:.1f} Hz) "
            f"at {self.bitrate_bps / 1e6:g} Mbit/s"
        )


def cycle_budget(frames: Iterable[PeriodicFrame | int], period_ns: int,
                 bitrate_bps: int = BITRATE_BPS) -> CycleBudget:
    """Budget of frames (PeriodicFrame, or a plain data length for an every-cycle frame)."""
    fs = tuple(f if isinstance(f, PeriodicFrame) else PeriodicFrame(int(f)) for f in frames)
    if period_ns <= 0:
        raise ValueError(f"period must be > 0 ns, got {period_ns}")
    if bitrate_bps <= 0:
        raise ValueError(f"bit rate must be > 0 bit/s, got {bitrate_bps}")
    for f in fs:
        frame_bits(f.n_bytes)  # validates 0..8
        if f.every < 1:
            raise ValueError(f"frame {f.name or f.n_bytes}: 'every' must be >= 1 cycle, got {f.every}")
    return CycleBudget(fs, int(period_ns), int(bitrate_bps))


def arm_cycle_frames(n_joints: int, *, ft_sensor: bool = True, ft_torque: bool = True,
                     packed: bool = False) -> list[PeriodicFrame]:
    """The cyclic frames of this stack's protocol (DESIGN 3.2).

    SYNC (1 byte) + one joint TPDO1 (8) per joint + one RPDO1 (4) per joint or, packed,
    ceil(n/4) RPDOs of 2 bytes per joint; F/T TPDO1 (8) every SYNC and TPDO2 (8) every
    4th SYNC. Joint TPDO2 is event-driven (sent only after a status change): not cyclic.
    """
    frames = [PeriodicFrame(1, 1, "SYNC")]
    frames += [PeriodicFrame(8, 1, f"TPDO1 joint {i + 1}") for i in range(n_joints)]
    if packed:
        full, rest = divmod(n_joints, 4)
        frames += [PeriodicFrame(8, 1, f"packed RPDO {k + 1}") for k in range(full)]
        if rest:
            frames.append(PeriodicFrame(2 * rest, 1, f"packed RPDO {full + 1}"))
    else:
        frames += [PeriodicFrame(4, 1, f"RPDO1 joint {i + 1}") for i in range(n_joints)]
    if ft_sensor:
        frames.append(PeriodicFrame(8, 1, "F/T TPDO1"))
        if ft_torque:
            frames.append(PeriodicFrame(8, 4, "F/T TPDO2"))
    return frames


def arm_cycle_budget(n_joints: int, period_ns: int, *, bitrate_bps: int = BITRATE_BPS,
                     **frames_kw) -> CycleBudget:
    return cycle_budget(arm_cycle_frames(n_joints, **frames_kw), period_ns, bitrate_bps)


@dataclass(frozen=True)
class BudgetVerdict:
    budget: CycleBudget
    level: BudgetLevel
    message: str
    exit_code: int | None
    """2 when the run must be refused, None when it may start"""


def check_budget(budget: CycleBudget, force: bool = False) -> BudgetVerdict:
    """The DESIGN 3.3 rule: above 100% refuse (exit 2) unless ``force``; above 70% warn."""
    lvl = budget.level
    if lvl is BudgetLevel.REFUSE and not force:
        return BudgetVerdict(budget, lvl, "refused: " + budget.describe()
                             + " exceeds 100% of the period (use --force to run anyway, "
                             "or lower the rate / enable PDO packing)", 2)
    if lvl is BudgetLevel.REFUSE:
        return BudgetVerdict(budget, lvl, "warning (--force): " + budget.describe()
                             + " exceeds 100% of the period; frames will queue", None)
    if lvl is BudgetLevel.WARN:
        return BudgetVerdict(budget, lvl, "warning: " + budget.describe() + " is above 70%", None)
    return BudgetVerdict(budget, lvl, budget.describe(), None)
