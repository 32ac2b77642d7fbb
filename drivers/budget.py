"""Bus budget (DESIGN 3.3): bits per frame with worst-case stuffing, load per cycle, and
the refuse/warn rule that ``hil run``, the daemon and ``hil jitter`` apply.

Worst-case bits of a classic base-format frame with n data bytes, interframe space
included: 8n + 47 + floor((33 + 8n) / 4). The nominal (no stuffing) figure is 8n + 47.
Per cycle = SYNC + every PDO actually sent, averaged over the cycles (a PDO sent every
4th SYNC counts a quarter); the busiest single cycle is reported beside it.

CAN FD base-format frame with n data bytes (n one of 0..8, 12, 16, 20, 24, 32, 48, 64),
bit-rate switch on, counted field by field after ISO 11898-1:2015 (clauses 10.4.2 frame
format and 10.5 bit stuffing), :func:`fd_frame_bits`:

- at the nominal (arbitration) rate: SOF 1, identifier 11, RRS 1, IDE 1, FDF 1, res 1,
  BRS 1 (17 bits; BRS counted whole at the nominal rate, the switch is at its sample
  point), then CRC delimiter 1 (the switch back, at its sample point: counted whole at
  the nominal rate), ACK slot 1, ACK delimiter 1, EOF 7, interframe space 3 (13 bits):
  30 bits, plus the dynamic stuff bits that fall in the arbitration field;
- at the data rate: ESI 1, DLC 4, data 8n, stuff count 4 (3-bit Gray count + parity),
  CRC 17 bits for n <= 16 else 21, and the fixed stuff bits of the CRC field: one before
  the stuff count and one after every 4th bit, 1 + floor((4 + crc - 1) / 4) = 6 (CRC-17)
  or 7 (CRC-21);
- dynamic stuffing (worst case, a stuff bit after the first 5 equal bits, then after every
  4) covers SOF through the end of the data field, L = 22 + 8n bits: at most
  floor((L - 1) / 4) = floor((21 + 8n) / 4) stuff bits, of which at most floor((17 - 1)/4)
  = 4 fall in the 17 arbitration bits. The count puts those 4 at the (slower) nominal
  rate and the rest at the data rate. Like the classic formula it is an upper bound: the
  fixed-value bits (RRS, IDE, FDF, res, BRS) keep some identifiers below it.

Nominal rate: 34 bits worst case (30 unstuffed); data rate: 5 + 8n + 4 + crc + fsb +
floor((21 + 8n) / 4) - 4 worst case. A frame's time is nominal / bitrate + data /
data_bitrate; the load counts it in bit times of the nominal rate.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Iterable

from drivers.protocol.frame import FD_DATA_LENGTHS, fd_frame_length
from drivers.protocol.pdo import fd_arm_rpdo_length, fd_arm_tpdo_length
from drivers.protocol.constants import BITRATE_BPS, DATA_BITRATE_BPS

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


FD_ARBITRATION_BITS = 17
"""SOF, 11-bit identifier, RRS, IDE, FDF, res, BRS: sent at the nominal rate"""
FD_TAIL_BITS = 13
"""CRC delimiter, ACK slot, ACK delimiter, 7 EOF, 3 IFS: at the nominal rate"""


def fd_crc_bits(n_bytes: int) -> int:
    """CRC sequence length of a CAN FD frame: CRC-17 up to 16 data bytes, else CRC-21."""
    return 17 if n_bytes <= 16 else 21


def fd_frame_bits(n_bytes: int, stuffing: bool = True) -> tuple[int, int]:
    """(bits at the nominal rate, bits at the data rate) of one CAN FD base-format frame
    with bit-rate switch and ``n_bytes`` of data (interframe space included); worst-case
    dynamic stuffing when ``stuffing`` (the fixed stuff bits of the CRC field always
    count). See the module docstring for the field-by-field count (ISO 11898-1:2015)."""
    if n_bytes not in FD_DATA_LENGTHS:
        raise ValueError(f"CAN FD frames carry one of {', '.join(map(str, FD_DATA_LENGTHS))} data bytes, "
                         f"got {n_bytes} (pad to the next valid length)")
    crc = fd_crc_bits(n_bytes)
    field = 4 + crc  # stuff count + CRC sequence
    fixed_stuff = 1 + (field - 1) // 4
    nominal = FD_ARBITRATION_BITS + FD_TAIL_BITS
    data = 1 + 4 + 8 * n_bytes + field + fixed_stuff  # ESI, DLC, data, stuff count + CRC, FSB
    if stuffing:
        dynamic = (FD_ARBITRATION_BITS + 5 + 8 * n_bytes - 1) // 4  # SOF .. end of data
        in_arbitration = (FD_ARBITRATION_BITS - 1) // 4
        nominal += in_arbitration
        data += dynamic - in_arbitration
    return nominal, data


def frame_time_ns(n_bytes: int, bitrate_bps: float, data_bitrate_bps: float | None = None,
                  stuffing: bool = True) -> float:
    """Time one frame occupies the bus [ns]: classic at ``bitrate_bps``, or, with a
    ``data_bitrate_bps``, a CAN FD frame whose data phase runs at that rate."""
    if data_bitrate_bps is None:
        return frame_bits(n_bytes, stuffing) * (1e9 / bitrate_bps)
    nominal, data = fd_frame_bits(n_bytes, stuffing)
    return nominal * 1e9 / bitrate_bps + data * 1e9 / data_bitrate_bps


def load_fraction(bits: float, duration_ns: float, bitrate_bps: float) -> float:
    """Fraction of ``duration_ns`` that ``bits`` occupy the bus at ``bitrate_bps`` (the bus load)."""
    return bits * 1e9 / (bitrate_bps * duration_ns)


def bits_for_counts(counts_by_length: Iterable[int], stuffing: bool = True, *,
                    bitrate_bps: float | None = None, data_bitrate_bps: float | None = None) -> float:
    """Bits on the wire of frames counted by data length (index k = k bytes of data).

    Classic CAN (no ``data_bitrate_bps``): lengths 0..8, bits as they are. CAN FD (with
    ``data_bitrate_bps`` and the nominal ``bitrate_bps``): every frame an FD frame, counted
    in bit times of the nominal rate (the data phase scaled by bitrate / data bitrate).
    A count at a length the profile cannot carry (a foreign frame on a permissive bus, e.g.
    udp_multicast or the in-process one, which deliver any length) is counted as the
    frame the wire would need: classic at 8 bytes, FD at the next valid FD length (above
    64: 64) - never an error at the end of a run, whose stop must not depend on it."""
    if data_bitrate_bps is None:
        return sum(int(n) * frame_bits(min(k, 8), stuffing) for k, n in enumerate(counts_by_length) if n)
    scale = bitrate_bps / data_bitrate_bps
    total = 0.0
    for k, n in enumerate(counts_by_length):
        if n:
            nominal, data = fd_frame_bits(fd_frame_length(min(k, 64)), stuffing)
            total += int(n) * (nominal + data * scale)
    return total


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
    fd: bool = False
    """a CAN FD frame (bit-rate switch): counted by :func:`fd_frame_bits`"""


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
    data_bitrate_bps: int | None = None
    """CAN FD: the data-phase rate [bit/s] of its frames; None on classic CAN"""

    def _bits(self, f: PeriodicFrame, stuffing: bool = True) -> float:
        """Bits of one frame in bit times of the nominal rate (classic: its bits)."""
        if not f.fd:
            return frame_bits(f.n_bytes, stuffing)
        nominal, data = fd_frame_bits(f.n_bytes, stuffing)
        return nominal + data * self.bitrate_bps / self.data_bitrate_bps

    @property
    def bits_worst(self) -> float:
        """Average bits per cycle, worst-case stuffing (CAN FD: in nominal bit times)."""
        return sum(self._bits(f) / f.every for f in self.frames)

    @property
    def bits_nominal(self) -> float:
        """Average bits per cycle, no stuffing."""
        return sum(self._bits(f, stuffing=False) / f.every for f in self.frames)

    @property
    def bits_worst_cycle(self) -> float:
        """Bits of the busiest cycle (every periodic frame due at once), worst-case stuffing."""
        return sum(self._bits(f) for f in self.frames)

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
            + ("" if self.data_bitrate_bps is None else
               f" nominal, CAN FD data phase at {self.data_bitrate_bps / 1e6:g} Mbit/s (bits in nominal bit times)")
        )


def cycle_budget(frames: Iterable[PeriodicFrame | int], period_ns: int,
                 bitrate_bps: int = BITRATE_BPS, data_bitrate_bps: int | None = None) -> CycleBudget:
    """Budget of frames (PeriodicFrame, or a plain data length for an every-cycle frame).

    With ``data_bitrate_bps`` (the CAN FD profile) every frame must be an FD frame, without
    it none may be: the two profiles are never mixed on one bus."""
    fd = data_bitrate_bps is not None
    fs = tuple(f if isinstance(f, PeriodicFrame) else PeriodicFrame(int(f), fd=fd) for f in frames)
    if period_ns <= 0:
        raise ValueError(f"period must be > 0 ns, got {period_ns}")
    if bitrate_bps <= 0:
        raise ValueError(f"bit rate must be > 0 bit/s, got {bitrate_bps}")
    if fd and data_bitrate_bps < bitrate_bps:
        raise ValueError(f"CAN FD data bit rate {data_bitrate_bps} bit/s is below the nominal {bitrate_bps} bit/s")
    for f in fs:
        if f.fd != fd:
            raise ValueError(f"frame {f.name or f.n_bytes}: a {'CAN FD' if f.fd else 'classic CAN'} frame in a "
                             f"{'CAN FD' if fd else 'classic CAN'} budget (the profiles are never mixed on one bus)")
        if fd:
            fd_frame_bits(f.n_bytes)  # validates the FD lengths
        else:
            frame_bits(f.n_bytes)  # validates 0..8
        if f.every < 1:
            raise ValueError(f"frame {f.name or f.n_bytes}: 'every' must be >= 1 cycle, got {f.every}")
    return CycleBudget(fs, int(period_ns), int(bitrate_bps), None if not fd else int(data_bitrate_bps))


def arm_cycle_frames(n_joints: int, *, ft_sensor: bool = True, ft_torque: bool = True,
                     packed: bool = False, fd: bool = False, fd_arm_tpdo: bool = True) -> list[PeriodicFrame]:
    """The cyclic frames of this stack's protocol (DESIGN 3.2).

    SYNC (1 byte) + one joint TPDO1 (8) per joint + one RPDO1 (4) per joint or, packed,
    ceil(n/4) RPDOs of 2 bytes per joint; F/T TPDO1 (8) every SYNC and TPDO2 (8) every
    4th SYNC. Joint TPDO2 is event-driven (sent only after a status change): not cyclic.

    ``fd`` (the CAN FD profile): the same SYNC and F/T frames as FD frames, one CAN FD arm
    RPDO of 4 bytes per joint padded to a valid FD length instead of the RPDO1s, and
    (``fd_arm_tpdo``, the profile's default) the arm hub's one CAN FD TPDO of 8 bytes per
    joint padded to a valid FD length instead of the joints' TPDO1s (without it: one
    8-byte TPDO1 per joint). ``fd_arm_tpdo`` means nothing on classic CAN.
    """
    if fd:
        if packed:
            raise ValueError("packed RPDOs are the classic-CAN packing; the CAN FD profile sends one "
                             "arm RPDO instead (bus.packed_rpdo with bus.fd)")
        rpdo_len = fd_arm_rpdo_length(n_joints)
        frames = [PeriodicFrame(1, 1, "SYNC", True)]
        if fd_arm_tpdo:
            frames.append(PeriodicFrame(fd_arm_tpdo_length(n_joints), 1, "FD arm TPDO (hub)", True))
        else:
            frames += [PeriodicFrame(8, 1, f"TPDO1 joint {i + 1}", True) for i in range(n_joints)]
        frames.append(PeriodicFrame(rpdo_len, 1, "FD arm RPDO", True))
        if ft_sensor:
            frames.append(PeriodicFrame(8, 1, "F/T TPDO1", True))
            if ft_torque:
                frames.append(PeriodicFrame(8, 4, "F/T TPDO2", True))
        return frames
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
                     fd: bool = False, data_bitrate_bps: int = DATA_BITRATE_BPS, **frames_kw) -> CycleBudget:
    """The arm's cycle budget; ``fd``: the CAN FD profile with its data phase at ``data_bitrate_bps``."""
    return cycle_budget(arm_cycle_frames(n_joints, fd=fd, **frames_kw), period_ns, bitrate_bps,
                        data_bitrate_bps if fd else None)


def bus_cycle_budget(bus, n_joints: int, period_ns: int) -> CycleBudget:
    """The budget of a scenario's ``bus`` section (:class:`scenario.schema.BusConfig`:
    ``bitrate``, ``packed_rpdo``, ``fd``, ``data_bitrate``, ``fd_arm_tpdo``) for ``n_joints`` at ``period_ns``."""
    return arm_cycle_budget(n_joints, period_ns, bitrate_bps=bus.bitrate, packed=bus.packed_rpdo,
                            fd=bus.fd, data_bitrate_bps=bus.data_bitrate, fd_arm_tpdo=bus.fd_arm_tpdo)


def largest_rate_hz(n_joints: int, max_load: float = 0.80, **budget_kw) -> float:
    """The largest control rate [Hz] whose worst-case average load is at most ``max_load``."""
    bits = arm_cycle_budget(n_joints, 1_000_000_000, **budget_kw).bits_worst  # per cycle, any period
    return max_load * budget_kw.get("bitrate_bps", BITRATE_BPS) / bits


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
