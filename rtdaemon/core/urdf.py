"""What a URDF says about its joints, read as XML (no Pinocchio, no urdfdom).

The config loader checks a config against its URDF (names, limits, locked joints) before any
model is built, and ``rtdaemon config from-urdf`` takes limits from it; both need the URDF's
own numbers, including which ones are absent. Pinocchio's model cannot tell "absent" from a
default it filled in, and urdfdom prints C++ lines on stderr for a bad file, so the joints are
read here with the standard library's XML parser.

Only the ``<joint>`` elements directly under ``<robot>`` are joints: a ``<transmission>``
names joints too (the UR5 of example-robot-data has both).

A limit the URDF does not give is ``None``: a ``<limit>`` attribute that is absent or 0, as
the URDF specification's default is 0 ("no limit" in practice). Position limits are ``None``
when both ``lower`` and ``upper`` are absent or 0, and for a continuous joint (unbounded by
definition); one of them 0 and the other not is a real range (a gripper's 0 ... 0.04 m).

:func:`pinocchio_urdf_text` is the URDF as the models are built from it: a ``continuous``
joint becomes ``revolute``. Pinocchio gives a continuous joint two configuration coordinates
(cos, sin; nq = 2, nv = 1), and every part of rtdaemon works on joint angles (nq = nv); a
revolute joint about the same axis has the same dynamics, and its range is the config's
``position_min_rad`` / ``position_max_rad`` (the dynamics never read a limit).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

__all__ = ["MOVABLE_TYPES", "UrdfError", "UrdfJoint", "read_urdf_joints", "pinocchio_urdf_text"]

#: Joint types that move (one coordinate each); ``fixed`` joints are frames, and ``floating``
#: and ``planar`` joints are not joints a drive moves.
MOVABLE_TYPES: tuple[str, ...] = ("revolute", "continuous", "prismatic")


class UrdfError(ValueError):
    """The URDF cannot be read: missing, not XML, not a ``<robot>``, a malformed joint."""


@dataclass(frozen=True)
class UrdfJoint:
    """One ``<joint>`` of the URDF, units as the URDF's (rad or m; Nm or N)."""

    name: str
    type: str
    #: ``lower`` / ``upper``; ``None`` when the URDF gives no range (see the module docstring).
    lower: float | None
    upper: float | None
    #: ``velocity`` / ``effort``; ``None`` when absent or 0.
    velocity: float | None
    effort: float | None
    #: the joint this one mimics (``<mimic joint=...>``), if any
    mimic: str | None = None

    @property
    def movable(self) -> bool:
        return self.type in MOVABLE_TYPES

    @property
    def unit(self) -> str:
        """The coordinate's unit: ``m`` for a prismatic joint, else ``rad``."""
        return "m" if self.type == "prismatic" else "rad"


def _root(path: str | Path) -> ET.Element:
    p = Path(path)
    if not p.is_file():
        raise UrdfError(f"{p}: " + ("is a directory, not a file" if p.is_dir() else "not found"))
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError as exc:
        raise UrdfError(f"{p}: not valid XML: {exc}") from None
    except OSError as exc:
        raise UrdfError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if root.tag != "robot":
        raise UrdfError(f"{p}: not a URDF: the top element is <{root.tag}>, not <robot>")
    return root


def _number(path: str | Path, joint: str, attr: str, text: str | None) -> float | None:
    if text is None:
        return None
    try:
        v = float(text)
    except ValueError:
        raise UrdfError(f"{path}: joint {joint!r}: limit {attr}={text!r} is not a number") from None
    if not math.isfinite(v):
        raise UrdfError(f"{path}: joint {joint!r}: limit {attr}={text!r} is not finite")
    return v


def read_urdf_joints(path: str | Path) -> dict[str, UrdfJoint]:
    """Every joint of the URDF by name, in file order; :class:`UrdfError` if unreadable."""
    root = _root(path)
    joints: dict[str, UrdfJoint] = {}
    for el in root.findall("joint"):
        name, jtype = el.get("name"), el.get("type")
        if not name or not jtype:
            raise UrdfError(f"{path}: a <joint> without a name or a type")
        if name in joints:
            raise UrdfError(f"{path}: joint {name!r} is defined twice")
        limit = el.find("limit")
        lower = upper = velocity = effort = None
        if limit is not None:
            lower = _number(path, name, "lower", limit.get("lower"))
            upper = _number(path, name, "upper", limit.get("upper"))
            velocity = _number(path, name, "velocity", limit.get("velocity")) or None
            effort = _number(path, name, "effort", limit.get("effort")) or None
        if jtype == "continuous" or not (lower or upper):
            lower = upper = None
        else:
            lower, upper = lower or 0.0, upper or 0.0
        mimic = el.find("mimic")
        joints[name] = UrdfJoint(
            name,
            jtype,
            lower,
            upper,
            velocity,
            effort,
            mimic.get("joint") if mimic is not None else None,
        )
    return joints


def pinocchio_urdf_text(path: str | Path) -> str:
    """The URDF's XML with every ``continuous`` joint made ``revolute`` (module docstring)."""
    root = _root(path)
    for el in root.findall("joint"):
        if el.get("type") == "continuous":
            el.set("type", "revolute")
            limit = el.find("limit")
            if limit is None:
                limit = ET.SubElement(el, "limit")
            # A revolute joint needs a range in URDF; the model's is never read (the config's
            # position limits are what the daemon and the simulator check), any range does.
            limit.set("lower", repr(-math.pi))
            limit.set("upper", repr(math.pi))
            limit.set("effort", limit.get("effort", "0"))
            limit.set("velocity", limit.get("velocity", "0"))
    return ET.tostring(root, encoding="unicode")
