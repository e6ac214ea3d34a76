"""What a joint can physically report: the bounds of the IMPLAUSIBLE fault, and why.

A frame with a valid CRC and alive counter can still carry a value no joint produces (a
drive's firmware fault, an encoder glitch, a DAQ channel gone wild, a forger who knows the
CRC). The collector (:mod:`rtdaemon.fieldbus.collect`) tests every decoded frame against the bounds
built here, as plain float comparisons on the values it has just unpacked (no numpy on the hot
path); only a value outside a bound is looked at closer, by :meth:`PlausibilityBounds.explain`.

The checks, per joint j, with T the cycle period and everything link-side unless named motor:

1. **Torque beyond the sensor range**: ``|τ| > torque_sensor_range_nm``. The bridge amplifier
   saturates at full scale (the DAQ then says OVERRANGE); a value beyond it was not measured.
2. **Elastic range**: the motor side and the link side disagree beyond what the spring can do,
   ``|θ − q| > range / K``. This frame set has no link-side encoder: ``q`` is *computed* as
   ``θ − τ/K``, so ``|θ − q| = |τ|/K`` and the check is check 1 divided by K, not a second
   measurement. It is reported with check 1 (``deflection_rad`` in the detail) and would become
   its own check the day a link encoder is on the bus.
3. **Position jump**: ``|Δθ| > 2 · max_velocity_rad_s · T + 2 · ENCODER_NOISE_MARGIN_RAD``
   between two consecutive cycles. Why 2·T: the drives sample at SYNC, and two consecutive
   SYNCs are less than 2 T apart (the realtime clock skips a cycle whose start has passed by a
   whole period, and a skipped cycle breaks the consecutive pair); why 2·margin: each sample
   carries its own noise.
4. **Velocity vs position change**: ``|θ̇ − Δθ/T| > VELOCITY_TOLERANCE`` between two
   consecutive cycles. A drive computes θ̇ by differencing its own encoder over its nominal
   period (as ``sim_bus.sensors`` does), so the two agree up to the frame's
   quantization: half a velocity LSB, plus one position LSB over T (each of the two positions
   is rounded by half an LSB), plus the encoder noise of the two samples, ``2 · margin / T``,
   in case the drive's velocity does not come from the very samples it sends. This also catches
   a **frozen position** while the drive reports motion: Δθ = 0, θ̇ ≠ 0.

Left out, on purpose: a *frozen value* check of its own (alive counter advancing, position
bit-identical for many cycles). A resting arm with its brakes on, or a clean encoder at
standstill, legitimately reports bit-identical positions for as long as it rests (the
``HoldingArm`` of the tests does, forever); telling "frozen" from "still" needs the commanded
motion, which the daemon does not see. The sound half of it, frozen while the drive reports
motion, is check 4, which trips in the first such cycle.

The bounds are far from what the demo's motions reach (``rtdaemon demo``: at most 75 °/s,
1.3 rad/s, on 2–3 rad/s joints; velocity and position agree to 1.1e-4 rad/s link-side there).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rtdaemon.config import Config

__all__ = ["ENCODER_NOISE_MARGIN_RAD", "PlausibilityBounds", "Quantity", "compile_range_check"]

#: link-side encoder noise allowed per sample, rad: the paper's Sec. 4 bound (±2.75e-5 rad,
#: a link-side encoder without gear). A motor encoder behind a 1:100 gear is 100 times finer at
#: the link, so this is a generous margin for the DCRA's drives.
ENCODER_NOISE_MARGIN_RAD = 2.75e-5

#: how many cycle periods two consecutive samples may be apart (see check 3)
SAMPLE_INTERVAL_PERIODS = 2.0


class Quantity:
    """Names of the checked quantities (the ``quantity`` of the fault detail)."""

    TORQUE = "torque_nm"
    POSITION_JUMP = "position_jump_rad"
    VELOCITY = "velocity_vs_position_change_rad_s"


def compile_range_check(bounds: Sequence[float]) -> Callable[[tuple], bool]:
    """``over(values)``: True when any ``|values[i]| > bounds[i]``, compiled for these bounds.

    The torque check runs on every torque frame: a loop over ``zip(values, bounds)`` costs
    ~0.6 µs for seven joints in CPython 3.11, one generated expression with the bounds as
    literals ~0.2 µs (the way ``collections.namedtuple`` builds its methods). Squares, so one
    comparison per value; an infinite bound generates no term.
    """
    names = [f"v{i}" for i in range(len(bounds))]
    terms = [
        f"{v} * {v} > {float(b) * float(b)!r}"
        for v, b in zip(names, bounds, strict=True)
        if math.isfinite(b)
    ]
    src = (
        f"def over(values):\n    {', '.join(names)}, = values\n"
        f"    return {' or '.join(terms) if terms else 'False'}\n"
    )
    namespace: dict[str, Any] = {}
    exec(compile(src, "<range check>", "exec"), namespace)  # noqa: S102 - our own literals
    return namespace["over"]


@dataclass(frozen=True)
class PlausibilityBounds:
    """Per-joint bounds, motor side where the frame is (lists: the collector's hot path)."""

    #: |τ| bound, Nm, per joint
    torque_nm: tuple[float, ...]
    #: |Δ motor position| bound between consecutive cycles, motor rad, per joint
    jump_motor_rad: tuple[float, ...]
    #: |θ̇ − Δθ/T| bound, motor rad/s, per joint
    velocity_motor_rad_s: tuple[float, ...]
    gear_ratio: tuple[float, ...]
    stiffness_nm_rad: tuple[float, ...]
    period_s: float

    @classmethod
    def from_config(
        cls, cfg: Config, encoder_resolution: tuple[float, float]
    ) -> PlausibilityBounds:
        """``encoder_resolution``: one LSB of position (motor rad) and velocity (motor rad/s)
        as the frame set carries them (``FrameCodec.encoder_resolution()``)."""
        period = cfg.cycle.period_s
        ratio = cfg.joint_array("gear_ratio")
        pos_lsb_motor, vel_lsb_motor = encoder_resolution
        margin_motor = ENCODER_NOISE_MARGIN_RAD * ratio
        vmax_motor = cfg.joint_array("max_velocity_rad_s") * ratio
        jump = SAMPLE_INTERVAL_PERIODS * vmax_motor * period + 2.0 * margin_motor
        vel = 0.5 * vel_lsb_motor + pos_lsb_motor / period + 2.0 * margin_motor / period
        return cls(
            tuple(float(x) for x in cfg.joint_array("torque_sensor_range_nm")),
            tuple(float(x) for x in jump),
            tuple(float(x) for x in vel),
            tuple(float(x) for x in ratio),
            tuple(float(x) for x in cfg.joint_array("stiffness_nm_rad")),
            period,
        )

    def as_fields(self) -> dict[str, Any]:
        """Link-side bounds for the start event and the README."""
        r = np.array(self.gear_ratio)
        return {
            "torque_nm": list(self.torque_nm),
            "deflection_rad": [
                round(t / k, 6) for t, k in zip(self.torque_nm, self.stiffness_nm_rad, strict=True)
            ],
            "position_jump_rad": [round(x, 6) for x in np.array(self.jump_motor_rad) / r],
            "velocity_vs_position_change_rad_s": [
                round(x, 6) for x in np.array(self.velocity_motor_rad_s) / r
            ],
        }

    def explain(self, joint: int, quantity: str, value: float) -> dict[str, Any]:
        """The fault detail of one violation (0-based ``joint``, motor-side ``value``)."""
        if quantity == Quantity.TORQUE:
            bound = self.torque_nm[joint]
            k = self.stiffness_nm_rad[joint]
            return {
                "joint": joint + 1,
                "quantity": quantity,
                "value": round(value, 4),
                "bound": bound,
                "deflection_rad": round(abs(value) / k, 6),
                "deflection_bound_rad": round(bound / k, 6),
            }
        n = self.gear_ratio[joint]
        bound = (
            self.jump_motor_rad if quantity == Quantity.POSITION_JUMP else self.velocity_motor_rad_s
        )[joint]
        if not math.isfinite(value):
            value = float("nan")
        return {
            "joint": joint + 1,
            "quantity": quantity,
            "value": round(value / n, 6),
            "bound": round(bound / n, 6),
            "side": "link (motor value / gear ratio)",
        }
