"""The "true robot" of a scenario's ``plant:`` section: the arm as built, not as modelled.

:func:`true_model` copies the config's URDF model and applies the section's link errors (mass
scale, CoM offset in the link frame, rotational-inertia scale about the CoM); the payload is a
body at the flange held by :class:`TrueArm`, which rewrites the last joint's inertia in place at
each change (``model.inertias[last] = link + payload``): nothing is rebuilt, every Pinocchio
Data built on the model stays valid (each algorithm reads the model's inertias afresh).
Changes take effect at the first cycle boundary at or after their ``at_s`` (1 ms at 1 kHz).

The daemon and the simulated robot controller keep the config's model: neither knows the
truth, as on a real arm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from rtdaemon.config import Config
from rtdaemon.core.dynamics import DynamicsError, model_from_config
from rtdaemon.core.payload import Payload, vec3
from sim_bus.plant import LinkFriction
from sim_bus.plant_spec import PlantSpec

__all__ = ["PayloadState", "TrueArm", "flange_placement", "link_friction", "true_model"]


@dataclass(frozen=True)
class PayloadState:
    """The payload carried from ``at_s`` on."""

    at_s: float
    mass_kg: float
    com_m: tuple[float, float, float]
    inertia_kgm2: tuple[float, float, float]
    announce: bool

    def inertia(self) -> pin.Inertia:
        """In flange coordinates: CoM lever, principal axes parallel to the flange's."""
        return pin.Inertia(
            self.mass_kg,
            np.asarray(self.com_m, dtype=float),
            np.diag(np.asarray(self.inertia_kgm2, dtype=float)),
        )


def flange_placement(model: pin.Model) -> pin.SE3:
    """The flange in the last joint's frame: the URDF's last body frame on the last joint."""
    last = model.njoints - 1
    placement = None
    for f in model.frames:
        if f.parentJoint == last and f.type == pin.FrameType.BODY:
            placement = f.placement
    if placement is None:
        raise DynamicsError(f"no body frame on the last joint {model.names[last]!r}")
    return pin.SE3(placement)


def true_model(cfg: Config, spec: PlantSpec) -> pin.Model:
    """The config's URDF model with the section's link errors and no payload (a new model)."""
    model = model_from_config(cfg, payload=Payload(0.0))
    offsets = spec.link_com_offsets(cfg.n_joints)
    for j in range(1, model.njoints):
        old = model.inertias[j]
        mass = float(old.mass) * spec.link_mass_scale[j - 1]
        lever = np.asarray(old.lever, dtype=float) + np.asarray(offsets[j - 1], dtype=float)
        rot = np.asarray(old.inertia, dtype=float) * spec.link_inertia_scale[j - 1]
        model.inertias[j] = pin.Inertia(mass, lever, rot)
    return model


def link_friction(spec: PlantSpec) -> LinkFriction | None:
    """The section's link-side friction, or None when it has none (or all zero)."""
    f = spec.friction
    if f is None:
        return None
    lf = LinkFriction(
        *(
            np.asarray(v, dtype=float)
            for v in (
                f.coulomb_nm,
                f.viscous_nms_rad,
                f.stribeck_nm,
                f.stribeck_velocity_rad_s,
                f.load_coefficient,
            )
        )
    )
    if not (
        lf.coulomb_nm.any()
        or lf.viscous_nms_rad.any()
        or lf.stribeck_nm.any()
        or lf.load_coefficient.any()
    ):
        return None
    return lf


class TrueArm:
    """The true model and its payload schedule; :meth:`update` at each cycle boundary."""

    def __init__(self, cfg: Config, spec: PlantSpec) -> None:
        self.spec = spec
        self.model = true_model(cfg, spec)
        self.last_joint = self.model.njoints - 1
        self._link_inertia = pin.Inertia(self.model.inertias[self.last_joint])
        self._flange = flange_placement(self.model)
        self.schedule = self._schedule(cfg, spec)
        self._next = 0
        self.payload: PayloadState = self.schedule[0]
        self.update(0.0)

    @staticmethod
    def _schedule(cfg: Config, spec: PlantSpec) -> tuple[PayloadState, ...]:
        p = spec.payload
        if p is None:
            # No payload key: the config's declared point mass at the flange origin, as today.
            return (
                PayloadState(
                    0.0, float(cfg.robot.payload_kg), (0.0, 0.0, 0.0), (1e-6, 1e-6, 1e-6), False
                ),
            )
        cur = PayloadState(0.0, p.mass_kg, vec3(p.com_m), vec3(p.inertia_kgm2), p.announce)
        out = [cur]
        for c in p.changes:
            cur = PayloadState(
                c.at_s,
                c.mass_kg,
                vec3(c.com_m) if c.com_m is not None else cur.com_m,
                (vec3(c.inertia_kgm2) if c.inertia_kgm2 is not None else cur.inertia_kgm2),
                c.announce,
            )
            out.append(cur)
        return tuple(out)

    def update(self, t_s: float) -> PayloadState | None:
        """Apply every change due by ``t_s``; returns the newest applied (None: no change)."""
        changed = None
        sched = self.schedule
        while self._next < len(sched) and sched[self._next].at_s <= t_s + 1e-12:
            changed = sched[self._next]
            self._next += 1
        if changed is not None:
            self.set_payload(changed)
        return changed

    def set_payload(self, state: PayloadState) -> None:
        """Carry ``state`` from now on: rewrites the last joint's inertia in place."""
        self.payload = state
        if state.mass_kg == 0.0:
            self.model.inertias[self.last_joint] = pin.Inertia(self._link_inertia)
        else:
            self.model.inertias[self.last_joint] = self._link_inertia + self._flange.act(
                state.inertia()
            )
