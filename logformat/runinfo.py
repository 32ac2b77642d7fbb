"""The run's configuration as a log carries it, read in one place: :class:`RunInfo`.

A log's ``config`` metadata is the resolved scenario flattened to dotted keys with string
values (``"run.rate_hz": "1000"``, ``"controller.impedance.stiffness": "[300.0, 300.0]"``,
``"null"`` for None); its ``clock`` metadata says when the run started. Every consumer of
that metadata (the recorder child, ``hil inspect``/``plot``/``reproduce``/``export``) reads
it through :meth:`RunInfo.from_metadata` (or :meth:`RunInfo.from_config` where it holds
only the ``config`` record), so that each key has one parser and one default.

The rule for a key a log lacks: a value the run always has (a flag, a bit rate, the tare
window) takes the default the run's schema gives it; a value without a meaningful default
(the rate, the robot, the gains) is None, and a consumer that cannot go on without it asks
for it with :meth:`RunInfo.need`, which raises :class:`RunInfoError` naming the key. A
value that is present but malformed is always a :class:`RunInfoError` (what, where, what
was expected), never a silent default.
"""
from __future__ import annotations

import ast
import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass

CONFIG_META, CLOCK_META = "config", "clock"
"""the metadata records the run's configuration and its clock are in"""


class RunInfoError(ValueError):
    """A key of the log's metadata is missing where it is needed, or malformed."""


def _raw(cfg: Mapping[str, str], key: str) -> str | None:
    v = cfg.get(key)
    return None if v is None or v == "null" else v


def _bool(cfg, key: str, default: bool | None) -> bool | None:
    v = _raw(cfg, key)
    if v is None:
        return default
    if v not in ("True", "False"):
        raise RunInfoError(f"log metadata {CONFIG_META}.{key}: expected True or False, got {v!r}")
    return v == "True"


def _number(cfg, key: str, default: float | None, *, positive: bool = False) -> float | None:
    v = _raw(cfg, key)
    if v is None:
        return default
    try:
        x = float(v)
    except ValueError:
        x = math.nan
    if not math.isfinite(x) or (positive and x <= 0) or (not positive and x < 0):
        raise RunInfoError(f"log metadata {CONFIG_META}.{key}: expected a finite number "
                           f"{'> 0' if positive else '>= 0'}, got {v!r}")
    return x


def _int(cfg, key: str, default: int | None) -> int | None:
    x = _number(cfg, key, None, positive=True)
    if x is None:
        return default
    if x != int(x):
        raise RunInfoError(f"log metadata {CONFIG_META}.{key}: expected a whole number, got {cfg[key]!r}")
    return int(x)


def _vector(cfg, key: str) -> tuple[float, ...] | None:
    v = _raw(cfg, key)
    if v is None:
        return None
    try:
        x = ast.literal_eval(v)
        out = tuple(float(e) for e in (x if isinstance(x, (list, tuple)) else [x]))
    except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
        out = ()
    if not out or not all(math.isfinite(e) for e in out):
        raise RunInfoError(f"log metadata {CONFIG_META}.{key}: expected a list of finite numbers, got {v!r}")
    return out


def _clock_ns(clock: Mapping[str, str], key: str) -> int | None:
    v = clock.get(key)
    if v is None:
        return None
    try:
        return int(v)
    except ValueError:
        raise RunInfoError(f"log metadata {CLOCK_META}.{key}: expected an integer [ns], got {v!r}") from None


@dataclass(frozen=True)
class RunInfo:
    """What the log says about its run (each field's config key in its ``metadata``)."""

    name: str = dataclasses.field(default="", metadata={"key": "name"})
    """the scenario's name ("" when not said)"""
    rate_hz: float | None = dataclasses.field(default=None, metadata={"key": "run.rate_hz"})
    """the loop's rate [Hz]; None: the log does not say (a synthetic log)"""
    tare_s: float = dataclasses.field(default=0.5, metadata={"key": "run.tare_s"})
    """the F/T tare window at the start [s] (the schema's default)"""
    nric: bool | None = dataclasses.field(default=None, metadata={"key": "run.nric"})
    """the run's compensation was NRIC; None: the log does not say"""
    robot_model: str | None = dataclasses.field(default=None, metadata={"key": "robot.model"})
    robot_urdf: str | None = dataclasses.field(default=None, metadata={"key": "robot.urdf"})
    """the configured URDF's path; None: the model's own"""
    robot_gravity: bool = dataclasses.field(default=True, metadata={"key": "robot.gravity"})
    stiffness: tuple[float, ...] | None = dataclasses.field(default=None,
                                                            metadata={"key": "controller.impedance.stiffness"})
    damping: tuple[float, ...] | None = dataclasses.field(default=None,
                                                          metadata={"key": "controller.impedance.damping"})
    nominal_mass_scale: float = dataclasses.field(default=1.0, metadata={"key": "controller.nominal.mass_scale"})
    nominal_armature: tuple[float, ...] | None = dataclasses.field(default=None,
                                                                   metadata={"key": "controller.nominal.armature"})
    bus_spec: str = dataclasses.field(default="", metadata={"key": "bus.spec"})
    bus_bitrate: int = dataclasses.field(default=1_000_000, metadata={"key": "bus.bitrate"})
    """the nominal bit rate [bit/s]"""
    bus_fd: bool = dataclasses.field(default=False, metadata={"key": "bus.fd"})
    """the CAN FD profile (logs written before it: classic CAN)"""
    bus_data_bitrate: int | None = dataclasses.field(default=None, metadata={"key": "bus.data_bitrate"})
    """CAN FD's data-phase bit rate [bit/s] (only with ``bus_fd``, where it is required)"""
    bus_fd_arm_tpdo: bool = dataclasses.field(default=False, metadata={"key": "bus.fd_arm_tpdo"})
    """the arm hub's one TPDO (FD logs written before the hub: a TPDO1 per joint)"""
    bus_packed_rpdo: bool = dataclasses.field(default=False, metadata={"key": "bus.packed_rpdo"})
    t0_monotonic_ns: int = dataclasses.field(default=0, metadata={"key": f"{CLOCK_META}.t0_monotonic_ns"})
    """log time 0 on the system-wide monotonic clock [ns] (the ``clock`` metadata; 0 in
    logs written before it)"""
    t0_epoch_ns: int | None = dataclasses.field(default=None, metadata={"key": f"{CLOCK_META}.t0_epoch_ns"})
    """log time 0 on the wall clock [ns since the epoch] (the ``clock`` metadata; None in
    logs written before log times were wall-clock)"""

    @classmethod
    def from_config(cls, config: Mapping[str, str]) -> "RunInfo":
        """From a ``config`` metadata record (flattened dotted keys -> strings)."""
        c = config
        fd = _bool(c, "bus.fd", False)
        info = cls(
            name=c.get("name", ""), rate_hz=_number(c, "run.rate_hz", None, positive=True),
            tare_s=_number(c, "run.tare_s", 0.5), nric=_bool(c, "run.nric", None),
            robot_model=_raw(c, "robot.model"), robot_urdf=_raw(c, "robot.urdf"),
            robot_gravity=_bool(c, "robot.gravity", True),
            stiffness=_vector(c, "controller.impedance.stiffness"), damping=_vector(c, "controller.impedance.damping"),
            nominal_mass_scale=_number(c, "controller.nominal.mass_scale", 1.0, positive=True),
            nominal_armature=_vector(c, "controller.nominal.armature"),
            bus_spec=c.get("bus.spec", ""), bus_bitrate=_int(c, "bus.bitrate", 1_000_000), bus_fd=fd,
            bus_data_bitrate=_int(c, "bus.data_bitrate", None), bus_fd_arm_tpdo=_bool(c, "bus.fd_arm_tpdo", False),
            bus_packed_rpdo=_bool(c, "bus.packed_rpdo", False))
        if fd and info.bus_data_bitrate is None:
            raise RunInfoError(f"log metadata {CONFIG_META}.bus.data_bitrate: missing (expected with bus.fd = True)")
        return info

    @classmethod
    def from_metadata(cls, metadata: Mapping[str, Mapping[str, str]]) -> "RunInfo":
        """From a log's metadata records (name -> record): ``config`` and ``clock``."""
        info = cls.from_config(metadata.get(CONFIG_META, {}))
        clock = metadata.get(CLOCK_META, {})
        t0_mono, t0_epoch = _clock_ns(clock, "t0_monotonic_ns"), _clock_ns(clock, "t0_epoch_ns")
        return dataclasses.replace(info, t0_monotonic_ns=0 if t0_mono is None else t0_mono, t0_epoch_ns=t0_epoch)

    def need(self, field: str):
        """The value of ``field``; a :class:`RunInfoError` naming its key if the log lacks it."""
        f = _FIELDS[field]
        v = getattr(self, f.name)
        if v is None:
            raise RunInfoError(f"log metadata {CONFIG_META}.{f.metadata['key']}: missing "
                               f"(the log's run configuration must give it here)")
        return v

    @property
    def period_s(self) -> float:
        """The cycle period [s]; a :class:`RunInfoError` if the log does not give the rate."""
        return 1.0 / self.need("rate_hz")


_FIELDS = {f.name: f for f in dataclasses.fields(RunInfo)}
