"""A serial arm from a URDF through Pinocchio, behind the core's N-joint interface (firmware_py.core.arm).

Why here and not in the core: the core stays pure and installs without Pinocchio (PyPI `pin`, the optional
extra `bsm-hil[urdf]`); the scenario loader, the N-joint plant and the N-joint simulator all reach this module,
and it imports `pin` only when a URDF arm is built.

The URDF is checked before Pinocchio sees it (one-line errors naming the link or joint): the chain from `base`
to `tip` must exist, every movable joint of the file must lie on it (a movable branch is not a serial chain),
every joint's body (child link) must have an <inertial>, and every joint on it must be one the per-joint law can drive
(revolute with limits, or prismatic; continuous, floating and planar joints are refused). Movable joints
beyond the tip or above the base are held at 0 (the arm below the tip is then one rigid tool). Perturbations of the
true arm are applied to the XML by link name (mass and inertia factors, a centre-of-mass offset) and a payload
is a point mass on a link fixed to `tip`, so Pinocchio merges it exactly as it merges any fixed link.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_py.core.arm import ArmDynamicsN, Vec, register_model

DRIVABLE = ("revolute", "prismatic")
REFUSED = {"continuous": "continuous (no limits): give it <limit> and type revolute so its angle is bounded",
           "floating": "floating: a free base is not driven by joint torques",
           "planar": "planar: two translations and a rotation in one joint; split it into prismatic + revolute"}


class UrdfError(ValueError):
    """A URDF the law cannot drive; the message is one line naming the link or joint."""


@dataclass(frozen=True)
class LinkPerturbation:
    """The true link = the nominal one with mass x `mass`, inertia x `inertia`, centre of mass + `com` (m)."""

    mass: float = 1.0
    inertia: float = 1.0
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class UrdfSpec:
    """Where the arm is and what of it is driven; `links` and `payload` make a true arm from the nominal one."""

    urdf: str
    base: str
    tip: str
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    links: Mapping[str, LinkPerturbation] = field(default_factory=dict)
    payload_kg: float = 0.0
    payload_com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    armature: tuple[float, ...] = ()  # per chain joint: reflected rotor inertia added to M's diagonal (kg m^2)


@dataclass(frozen=True)
class Chain:
    """What the URDF check found: the actuated joints base -> tip in order, their kinds and limits."""

    joints: tuple[str, ...]
    kinds: tuple[str, ...]
    lower: tuple[float | None, ...]
    upper: tuple[float | None, ...]
    effort: tuple[float | None, ...]
    links: tuple[str, ...]       # every link of the file
    locked: tuple[str, ...] = ()  # movable joints beyond the tip or above the base, held at 0


def _parse(text: str, source: str) -> ET.Element:
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise UrdfError(f"{source}: not XML ({e})") from None
    if root.tag != "robot":
        raise UrdfError(f"{source}: the root element is <{root.tag}>, not <robot>")
    return root


def check_chain(root: ET.Element, base: str, tip: str, source: str) -> Chain:
    """The serial chain base -> tip, or a one-line UrdfError."""
    links = [ln.get("name", "") for ln in root.findall("link")]
    for what, name in (("base", base), ("tip", tip)):
        if name not in links:
            raise UrdfError(f"{source}: model.{what}: unknown link {name!r} (links: {', '.join(links)})")
    by_child: dict[str, ET.Element] = {}
    for j in root.findall("joint"):
        child = j.find("child")
        if child is None or j.find("parent") is None:
            raise UrdfError(f"{source}: joint {j.get('name')!r}: needs <parent> and <child>")
        by_child[child.get("link", "")] = j
    path: list[ET.Element] = []
    link = tip
    while link != base:
        if link not in by_child:
            raise UrdfError(f"{source}: model.tip: link {tip!r} is not below model.base {base!r}")
        j = by_child[link]
        path.append(j)
        link = j.find("parent").get("link", "")  # type: ignore[union-attr]
    path.reverse()
    on_path = {id(j) for j in path}
    above_base = {base}  # the links from the root down to base: they do not move, their joints are held
    link = base
    while link in by_child:
        link = by_child[link].find("parent").get("link", "")  # type: ignore[union-attr]
        above_base.add(link)
    below_tip = _subtree(root, tip)
    locked = []
    for j in root.findall("joint"):
        kind = j.get("type", "")
        if id(j) in on_path or kind == "fixed":
            continue
        parent = j.find("parent").get("link", "")  # type: ignore[union-attr]
        child = j.find("child").get("link", "")  # type: ignore[union-attr]
        if parent in below_tip or child in above_base:
            locked.append(j.get("name", ""))  # beyond the tip, or above the base: held at 0 as a rigid part
            continue
        raise UrdfError(f"{source}: joint {j.get('name')!r} ({kind}) branches off the chain {base} -> {tip}: not "
                        "a serial chain (make it fixed, or choose base and tip to include it)")
    # the body of every movable joint needs its inertia (a link fixed to one may be a massless frame, as tool0)
    bodies = {j.find("child").get("link", "") for j in path if j.get("type") != "fixed"}  # type: ignore[union-attr]
    for ln in root.findall("link"):
        if ln.get("name") in bodies and ln.find("inertial") is None:
            raise UrdfError(f"{source}: link {ln.get('name')!r}: missing <inertial> (the body of a moving joint "
                            "needs its mass and inertia)")
    joints, kinds, lower, upper, effort = [], [], [], [], []
    for j in path:
        kind = j.get("type", "")
        if kind == "fixed":
            continue
        if kind in REFUSED:
            raise UrdfError(f"{source}: joint {j.get('name')!r}: {REFUSED[kind]}")
        if kind not in DRIVABLE:
            raise UrdfError(f"{source}: joint {j.get('name')!r}: unknown joint type {kind!r}")
        lim = j.find("limit")
        if kind == "revolute" and lim is None:
            raise UrdfError(f"{source}: joint {j.get('name')!r}: revolute without <limit>")
        joints.append(j.get("name", ""))
        kinds.append(kind)
        for out, key in ((lower, "lower"), (upper, "upper"), (effort, "effort")):
            v = None if lim is None else lim.get(key)
            out.append(None if v is None else float(v))
    if not joints:
        raise UrdfError(f"{source}: no movable joint between {base} and {tip}")
    return Chain(tuple(joints), tuple(kinds), tuple(lower), tuple(upper), tuple(effort), tuple(links),
                 tuple(locked))


def _subtree(root: ET.Element, top: str) -> set[str]:
    """`top` and every link below it."""
    out, grow = {top}, True
    while grow:
        grow = False
        for j in root.findall("joint"):
            p, c = j.find("parent").get("link", ""), j.find("child").get("link", "")  # type: ignore[union-attr]
            if p in out and c not in out:
                out.add(c)
                grow = True
    return out


def inertial_links(root: ET.Element, chain: Chain, tip: str) -> tuple[str, ...]:
    """The links that move with the chain and have an <inertial> (what a perturbation may name), file order."""
    body = {j.find("child").get("link", "") for j in root.findall("joint")  # type: ignore[union-attr]
            if j.get("name") in chain.joints}
    moving: set[str] = set()
    for b in body:
        moving |= _subtree(root, b)
    return tuple(ln.get("name", "") for ln in root.findall("link")
                 if ln.get("name") in moving and ln.find("inertial") is not None)


def _vec3(text: str | None) -> list[float]:
    return [float(x) for x in (text or "0 0 0").split()]


def _apply(root: ET.Element, spec: UrdfSpec, source: str) -> None:
    """The true arm: link perturbations and the payload written into the XML (in place)."""
    by_name = {ln.get("name"): ln for ln in root.findall("link")}
    for name, p in spec.links.items():
        if name not in by_name:
            raise UrdfError(f"{source}: plant.links.{name}: unknown link (links: {', '.join(by_name)})")  # noqa: E501
        inert = by_name[name].find("inertial")
        if inert is None:
            raise UrdfError(f"{source}: plant.links.{name}: the link has no <inertial> to perturb")
        mass = inert.find("mass")
        if mass is not None:
            mass.set("value", repr(float(mass.get("value", "0")) * p.mass))
        origin = inert.find("origin")
        if origin is None:
            origin = ET.SubElement(inert, "origin")
        xyz = _vec3(origin.get("xyz"))
        origin.set("xyz", " ".join(repr(a + b) for a, b in zip(xyz, p.com, strict=True)))
        ine = inert.find("inertia")
        if ine is not None:
            for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"):
                ine.set(k, repr(float(ine.get(k, "0")) * p.inertia))
    if spec.payload_kg > 0.0:
        link = ET.SubElement(root, "link", name="bsm_hil_payload")
        inert = ET.SubElement(link, "inertial")
        ET.SubElement(inert, "origin", xyz=" ".join(repr(x) for x in spec.payload_com))
        ET.SubElement(inert, "mass", value=repr(spec.payload_kg))
        ET.SubElement(inert, "inertia", ixx="0", ixy="0", ixz="0", iyy="0", iyz="0", izz="0")
        joint = ET.SubElement(root, "joint", name="bsm_hil_payload_mount", type="fixed")
        ET.SubElement(joint, "parent", link=spec.tip)
        ET.SubElement(joint, "child", link="bsm_hil_payload")


def read_chain(spec: UrdfSpec) -> tuple[ET.Element, Chain]:
    """Read and check the URDF file of `spec` (no Pinocchio needed)."""
    path = Path(spec.urdf)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise UrdfError(f"model.urdf: cannot read {spec.urdf} ({e.strerror})") from None
    root = _parse(text, spec.urdf)
    return root, check_chain(root, spec.base, spec.tip, spec.urdf)


def _pin() -> Any:
    try:
        import pinocchio
    except ImportError:
        raise UrdfError("model.urdf: needs Pinocchio (pip install 'bsm-hil[urdf]', PyPI package `pin`)") from None
    return pinocchio


class UrdfArm(ArmDynamicsN):
    """The arm base -> tip of a URDF; joints off the chain are fixed links (check_chain allows only those)."""

    def __init__(self, spec: UrdfSpec) -> None:
        pin = _pin()
        import numpy as np

        root, chain = read_chain(spec)
        _apply(root, spec, spec.urdf)
        full = pin.buildModelFromXML(ET.tostring(root, encoding="unicode"))
        lock = [i for i in range(1, full.njoints) if full.names[i] not in chain.joints]
        model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full
        order = [model.names[i] for i in range(1, model.njoints)]
        if tuple(order) != chain.joints or model.nq != model.nv:
            raise UrdfError(f"{spec.urdf}: Pinocchio's joints {order} are not the chain {list(chain.joints)}")
        model.gravity.linear = np.array(spec.gravity, dtype=float)
        if spec.armature:
            model.armature = np.array(spec.armature, dtype=float)
        self.pin, self.np = pin, np
        self.model, self.data = model, model.createData()
        self.chain = chain
        self.n = model.nv
        self.joint_names = chain.joints
        self._zero = np.zeros(self.n)
        # np.triu's own masks, made once: triu(m) is where(mask, m, 0), and building the mask (tri, arange, outer)
        # was most of a call's ~50 us, three times a tick in the N-joint law
        ones = np.ones((self.n, self.n), dtype=bool)
        self._upper, self._strict = np.triu(ones), np.triu(ones, 1)

    def _sym(self, m: Any) -> list[Vec]:
        """Pinocchio fills only the upper triangle of M and M^-1: triu(m) + triu(m, 1)^T, the same sums."""
        where = self.np.where
        return (where(self._upper, m, 0.0) + where(self._strict, m, 0.0).T).tolist()

    def _q(self, q: Sequence[float]) -> Any:
        return self.np.asarray(q, dtype=float)

    def mass_matrix(self, q: Sequence[float]) -> list[Vec]:
        return self._sym(self.pin.crba(self.model, self.data, self._q(q)))

    def inverse_mass(self, q: Sequence[float]) -> list[Vec]:
        return self._sym(self.pin.computeMinverse(self.model, self.data, self._q(q)))

    def gravity(self, q: Sequence[float]) -> Vec:
        return self.pin.computeGeneralizedGravity(self.model, self.data, self._q(q)).tolist()

    def coriolis(self, q: Sequence[float], dq: Sequence[float]) -> Vec:
        c = self.pin.computeCoriolisMatrix(self.model, self.data, self._q(q), self._q(dq))
        return (c @ self._q(dq)).tolist()

    def bias(self, q: Sequence[float], dq: Sequence[float]) -> Vec:
        return self.pin.nonLinearEffects(self.model, self.data, self._q(q), self._q(dq)).tolist()

    def accel(self, q: Sequence[float], dq: Sequence[float], r: Sequence[float]) -> Vec:
        return self.pin.aba(self.model, self.data, self._q(q), self._q(dq), self._q(r)).tolist()

    def accel_array(self, q: Any, dq: Any, r: Any) -> Any:
        """accel on numpy vectors, numpy out (the plant's RK4: no list round trip)."""
        return self.pin.aba(self.model, self.data, q, dq, r).copy()


register_model("urdf", UrdfArm)
