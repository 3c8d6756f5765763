"""`bsm-hil sweep --perturb` for an N-joint arm (hil_contracts.arm_scenario): names that are links and joints.

    mass=±20%            every link's mass, one independent factor per link (inertia=±20%: the same for
                         the rotational inertia)
    mass.LINK=±20%       that link only (wins over `mass` for it); inertia.LINK likewise
    dist=±50%, dist=x2   every joint's disturbance amplitude, one factor; dist.JOINT that joint's
    payload=0:1          a point mass (kg) fixed to the tip, uniform in [0, 1]

Why a module of its own: the two-link names (m1, m2, l1, l2, g) are the built-in model's parameters; an arm
from a URDF has links and joints of its own names, known only from its file, so a spread is expanded per
scenario (`spread_for`) before the seeds' factors are drawn (tools.sim.sweep.draw_factors, unchanged), and a
name that is not the scenario's is refused in one line.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from hil_contracts.arm_scenario import ArmScenario, LinkFactors
from hil_contracts.schema import ConfigError
from hil_contracts.urdf_model import inertial_links, read_chain

ARM_PERTURBABLE = ("mass", "inertia", "dist")


def is_arm_name(name: str) -> bool:
    return name.split(".", 1)[0] in ARM_PERTURBABLE


def spread_for(sc: Any, spread: dict[str, Any]) -> dict[str, Any]:
    """The spread of one scenario: for an arm, `mass` and `inertia` expanded to one entry per link; a name
    the scenario does not have is a one-line ConfigError."""
    if not isinstance(sc, ArmScenario):
        bad = [n for n in spread if is_arm_name(n) and n != "dist"]
        if bad:
            raise ConfigError(f"--perturb: {bad[0]}: names a link or joint, and {sc.name} is the two-link arm "
                              "(m1, m2, l1, l2, g, dist, payload)")
        return spread
    root, chain = read_chain(sc.nominal_spec())
    links = inertial_links(root, chain, sc.model.tip)
    out: dict[str, Any] = {}
    for name, p in spread.items():  # the whole-arm names first, so that NAME.LINK entries win
        if name in ("mass", "inertia"):
            out.update({f"{name}.{link}": p for link in links})
    for name, p in spread.items():
        if name in ("mass", "inertia"):
            continue
        kind, _, which = name.partition(".")
        if kind in ("mass", "inertia") and which not in links:
            raise ConfigError(f"--perturb: {name}: {which!r} is not a moving link with an inertia of {sc.name} "
                              f"({', '.join(links)})")
        if kind == "dist" and which and which not in chain.joints:
            raise ConfigError(f"--perturb: {name}: {which!r} is not a joint of {sc.name} ({', '.join(chain.joints)})")
        if not is_arm_name(name) and name != "payload":
            raise ConfigError(f"--perturb: {name}: not a parameter of the N-joint arm {sc.name} (mass, inertia, "
                              "mass.LINK, inertia.LINK, dist, dist.JOINT, payload)")
        out[name] = p
    return out


def arm_perturbed(sc: ArmScenario, factors: dict[str, float]) -> ArmScenario:
    """The arm scenario with one run's factors applied to the true arm (the controller keeps the nominal URDF)."""
    links = dict(sc.plant.links)
    for name, f in factors.items():
        kind, _, link = name.partition(".")
        if kind in ("mass", "inertia") and link:
            old = links.get(link, LinkFactors())
            links[link] = dataclasses.replace(old, **{kind: getattr(old, kind) * f})
    scale = sc.plant.disturbance_scale * factors.get("dist", 1.0)
    plant = dataclasses.replace(sc.plant, links=links, disturbance_scale=scale,
                                payload_kg=sc.plant.payload_kg + factors.get("payload", 0.0))
    joint_plant = tuple(
        dataclasses.replace(pl, disturbance=tuple(dataclasses.replace(d, amp=d.amp * factors[f"dist.{jp.name}"])
                                                  for d in pl.disturbance))
        if f"dist.{jp.name}" in factors else pl for jp, pl in zip(sc.joints, sc.joint_plant, strict=True))
    return dataclasses.replace(sc, plant=plant, joint_plant=joint_plant)
