"""Sensor and actuator models at the plant's boundary.

The integers produced and consumed here are exactly what the CAN frames carry, so an in-process
run and a run over a bus see the same numbers; all quantisation happens in this module and
nowhere else.

Encoder
    An incremental encoder reports how many increments have passed, so the position count is
    floor(theta * cpr / 2 pi), not a rounded value.  Decoding a count as its lower edge
    (count * 2 pi / cpr) therefore under-reads by half an increment on average (the half-count
    bias); decoding with centre=True, (count + 1/2) * 2 pi / cpr, removes it and bounds the
    decode error by half an increment.  Velocity is the drive's speed estimate in increments per
    second, round(dtheta * cpr / 2 pi), rounded half away from zero so that it is odd-symmetric.

TorqueActuator
    Torque command as a signed integer in units of `unit * rated_torque` (default per mille of
    rated torque, like CiA 402 object 0x6071 target torque), saturated at +-max_counts (the
    configured maximum, cf. 0x6072).
"""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Sequence

TWO_PI = 2.0 * math.pi


def round_half_away(x: float) -> int:
    """Round to the nearest integer, ties away from zero (Python's round() ties to even)."""
    a = abs(x)
    f = math.floor(a)
    # a - f is exact, unlike a + 0.5, which rounds 0.49999999999999994 up to 1.0
    r = f + 1 if a - f >= 0.5 else f
    return r if x >= 0.0 else -r


class Encoder:
    """Incremental encoder of one joint: counts_per_rev increments per revolution (after quadrature)."""

    __slots__ = ("counts_per_rev", "_counts_per_rad", "_rad_per_count")

    def __init__(self, counts_per_rev: int) -> None:
        cpr = operator.index(counts_per_rev)
        if cpr <= 0:
            raise ValueError(f"counts_per_rev must be positive, got {cpr}")
        self.counts_per_rev = cpr
        self._counts_per_rad = cpr / TWO_PI
        self._rad_per_count = TWO_PI / cpr

    @property
    def increment_rad(self) -> float:
        return self._rad_per_count

    # plant side: physical -> integers

    def rad_to_counts(self, theta: float) -> int:
        return math.floor(theta * self._counts_per_rad)

    def rad_s_to_counts_s(self, dtheta: float) -> int:
        return round_half_away(dtheta * self._counts_per_rad)

    # controller side: integers -> physical

    def counts_to_rad(self, counts: int, centre: bool = False) -> float:
        """Angle of a position count: the increment's lower edge, or its centre (no half-count bias)."""
        return (counts + 0.5) * self._rad_per_count if centre else counts * self._rad_per_count

    def counts_s_to_rad_s(self, counts_s: int) -> float:
        return counts_s * self._rad_per_count

    def __repr__(self) -> str:
        return f"Encoder(counts_per_rev={self.counts_per_rev})"


class TorqueActuator:
    """Torque drive of one joint, commanded in integer units of unit * rated_torque_nm."""

    __slots__ = ("rated_torque_nm", "unit", "max_counts", "_nm_per_count", "_counts_per_nm")

    def __init__(self, rated_torque_nm: float, unit: float = 0.001, *, max_counts: int) -> None:
        if not rated_torque_nm > 0.0:
            raise ValueError(f"rated_torque_nm must be positive, got {rated_torque_nm}")
        if not unit > 0.0:
            raise ValueError(f"unit must be positive, got {unit}")
        mc = operator.index(max_counts)
        if mc <= 0:
            raise ValueError(f"max_counts must be positive, got {mc}")
        self.rated_torque_nm = float(rated_torque_nm)
        self.unit = float(unit)
        self.max_counts = mc
        self._nm_per_count = self.unit * self.rated_torque_nm
        self._counts_per_nm = 1.0 / self._nm_per_count

    @property
    def nm_per_count(self) -> float:
        return self._nm_per_count

    @property
    def max_torque_nm(self) -> float:
        return self.max_counts * self._nm_per_count

    def saturate(self, counts: int) -> int:
        m = self.max_counts
        return m if counts > m else -m if counts < -m else counts

    def to_nm(self, counts: int) -> float:
        """Torque the drive delivers for a command: saturated at +-max_counts, then scaled."""
        return self.saturate(counts) * self._nm_per_count

    def from_nm(self, u_nm: float) -> int:
        """Command for a desired torque: rounded half away from zero, then clamped."""
        if math.isnan(u_nm):
            raise ValueError("torque is NaN")
        m = self.max_counts
        x = u_nm * self._counts_per_nm
        # clamp before rounding so that huge or infinite torques do not reach floor()
        if x >= m:
            return m
        if x <= -m:
            return -m
        return self.saturate(round_half_away(x))

    def saturate_nm(self, u_nm: float) -> float:
        """Clip a float torque to the drive's range (no quantisation)."""
        t = self.max_torque_nm
        return t if u_nm > t else -t if u_nm < -t else u_nm

    def __repr__(self) -> str:
        return (
            f"TorqueActuator(rated_torque_nm={self.rated_torque_nm}, unit={self.unit}, "
            f"max_counts={self.max_counts})"
        )


def per_joint(x, n: int, what: str) -> list:
    """Broadcast one sensor/actuator model to n joints, or check a per-joint sequence has length n."""
    if isinstance(x, Sequence):
        items = list(x)
        if len(items) != n:
            raise ValueError(f"{what}: {len(items)} given for {n} joints")
        return items
    return [x] * n


# Whole-vector forms of the conversions above, for the per-tick hot paths (the plant's SYNC sample, the
# firmware's decode and its torque command): the per-joint constants are bound once and the per-joint
# method calls go away. Each gives exactly the numbers of the per-joint methods (tests/plant_sim/test_sensors).
# They are unrolled per joint (source generated for the number of joints, the constants bound as keyword
# defaults): a tick calls each once, and the zip/loop form spent about half of its time on the iteration.
# Unpacking a vector of the wrong length raises ValueError, as the strict zip did.


_JOINTS = re.compile(r"\{J\((.*?)\)\}")


def _unrolled(name: str, args: str, n: int, head: str, per_joint: list[str], ret: str,
              consts: dict[str, float | int], env: dict | None = None):  # fmt: skip
    """Compile `def name(args, *, consts): head; the per-joint lines for j = 0..n-1; ret`, where `{j}` in a
    line is the joint index and `{J(pattern)}` in head / ret the pattern for every joint, comma-joined."""
    if n < 1:
        raise ValueError(f"{name}: no joints")
    J = range(n)

    def expand(text: str) -> str:
        return _JOINTS.sub(lambda m: ", ".join(m.group(1).replace("{j}", str(j)) for j in J) + ",", text)

    kw = ", ".join(f"{k}={k}" for k in consts)
    lines = [expand(line) for line in head.splitlines()]
    lines += [line.replace("{j}", str(j)) for j in J for line in per_joint]
    lines.append(expand(ret))
    code = f"def {name}({args}, *, {kw}):\n" + "".join(f"    {line}\n" for line in lines)
    ns = dict(env or {})
    ns.update(consts)
    exec(compile(code, f"<{name} for {n} joints>", "exec"), ns)  # noqa: S102 (our own source text)
    fn = ns[name]
    fn.source = code
    return fn


def sampler(encoders: Sequence[Encoder]):
    """`sample(q, dq) -> (position counts, velocity counts/s)`: rad_to_counts / rad_s_to_counts_s per joint."""
    consts = {f"c{j}": e._counts_per_rad for j, e in enumerate(encoders)}
    # round_half_away inlined for the velocity
    # the positions first, then the velocities, as the per-joint form (so a bad state raises the same error)
    return _unrolled("sample", "q, dq", len(encoders), "{J(q{j})} = q\n{J(v{j})} = dq\npos = [{J(floor(q{j} * c{j}))}]",
                     ["x{j} = v{j} * c{j}", "a{j} = abs(x{j})", "f{j} = floor(a{j})",
                      "r{j} = f{j} + 1 if a{j} - f{j} >= 0.5 else f{j}"],
                     "return pos, [{J(r{j} if x{j} >= 0.0 else -r{j})}]", consts, {"floor": math.floor})  # fmt: skip


def decoder(encoders: Sequence[Encoder]):
    """`decode(pos, vel) -> (q, dq)`: counts_to_rad(centre=True) / counts_s_to_rad_s per joint."""
    consts = {f"r{j}": e._rad_per_count for j, e in enumerate(encoders)}
    return _unrolled("decode", "pos, vel", len(encoders), "{J(p{j})} = pos\n{J(v{j})} = vel", [],
                     "return [{J((p{j} + 0.5) * r{j})}], [{J(v{j} * r{j})}]", consts)  # fmt: skip


def torque_drive(actuators: Sequence[TorqueActuator]):
    """`drive(counts) -> u_nm`: TorqueActuator.to_nm per joint (saturated at +-max_counts, then scaled)."""
    consts: dict[str, float | int] = {}
    for j, a in enumerate(actuators):
        consts[f"m{j}"], consts[f"k{j}"] = a.max_counts, a._nm_per_count
    return _unrolled("drive", "counts", len(actuators), "{J(c{j})} = counts", [],
                     "return [{J((m{j} if c{j} > m{j} else -m{j} if c{j} < -m{j} else c{j}) * k{j})}]", consts)  # fmt: skip


def torque_quantizer(actuators: Sequence[TorqueActuator]):
    """`quantize(u_nm) -> counts`: TorqueActuator.from_nm per joint (NaN refused, clamped, rounded half away)."""
    consts: dict[str, float | int] = {}
    for j, a in enumerate(actuators):
        consts[f"k{j}"], consts[f"m{j}"] = a._counts_per_nm, a.max_counts
    return _unrolled("quantize", "u", len(actuators), "{J(u{j})} = u",
                     ["if u{j} != u{j}:", "    raise ValueError('torque is NaN')", "x = u{j} * k{j}",
                      "if x >= m{j}:", "    c{j} = m{j}", "elif x <= -m{j}:", "    c{j} = -m{j}", "else:",
                      "    a = abs(x)", "    f = floor(a)", "    r = f + 1 if a - f >= 0.5 else f",
                      "    r = r if x >= 0.0 else -r", "    c{j} = m{j} if r > m{j} else -m{j} if r < -m{j} else r"],
                     "return [{J(c{j})}]", consts, {"floor": math.floor})  # fmt: skip
