"""Write a serial arm's URDF from a standard Denavit-Hartenberg table and per-link inertial parameters.

Why: the shipped arms (config/arm/urdf/ur5_like.urdf, config/arm/urdf/puma560_like.urdf) are written from published
DH and inertia tables, and a table is easier to check against its source than hand-written XML. Standard DH:
T_{i-1,i} = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i). URDF link i is DH frame i-1 turned by theta_i, so joint
i+1's origin in link i is Tz(d_i) Tx(a_i) Rx(alpha_i) and every axis is z; a centre of mass and an inertia
given in DH frame i go to link i through the same fixed transform (the inertial origin's xyz and rpy).

    python scripts/dh_urdf.py ur5 > config/arm/urdf/ur5_like.urdf
    python scripts/dh_urdf.py puma560 > config/arm/urdf/puma560_like.urdf
"""

from __future__ import annotations

import math
import sys

PI2 = math.pi / 2

# UR5: DH and masses / centres of mass (DH frame i) from Universal Robots' published "DH parameters for
# calculations of kinematics and dynamics" (UR5 row); rotational inertia of solid cylinders as in ROS-Industrial
# ur_description's ur5 macro (radius 0.06 m; lengths 0.15, 0.56, 0.5, 0.12, 0.12; wrist 3 r 0.0375 m,
# l 0.0345 m) with the wrists' radius 0.06 m (that file has 0.6 m there); effort limits 150 / 28 N m as in it.
# (d, a, alpha, mass, com, (Ixx, Iyy, Izz) in DH frame i, effort, joint name, link name)
UR5 = [
    (0.089159, 0.0, PI2, 3.7, (0.0, -0.02561, 0.00193), ("cyl", 0.06, 0.15, "y"), 150.0, "shoulder_pan",
     "shoulder_link"),
    (0.0, -0.425, 0.0, 8.393, (0.2125, 0.0, 0.11336), ("cyl", 0.06, 0.56, "x"), 150.0, "shoulder_lift",
     "upper_arm_link"),
    (0.0, -0.39225, 0.0, 2.275, (0.15, 0.0, 0.0265), ("cyl", 0.06, 0.5, "x"), 150.0, "elbow", "forearm_link"),
    (0.10915, 0.0, PI2, 1.219, (0.0, -0.0018, 0.01634), ("cyl", 0.06, 0.12, "y"), 28.0, "wrist_1",
     "wrist_1_link"),
    (0.09465, 0.0, -PI2, 1.219, (0.0, 0.0018, 0.01634), ("cyl", 0.06, 0.12, "y"), 28.0, "wrist_2",
     "wrist_2_link"),
    (0.0823, 0.0, 0.0, 0.1879, (0.0, 0.0, -0.001159), ("cyl", 0.0375, 0.0345, "z"), 28.0, "wrist_3",
     "wrist_3_link"),
]

# PUMA 560: standard DH, masses, centres of mass and link inertias of Armstrong, Khatib and Burdick (1986) as
# tabulated in Corke's Robotics Toolbox (mdl_puma560; motor inertias and friction not included); torque limits
# the commonly tabulated 97.6 / 186.4 / 89.4 / 24.2 / 20.1 / 21.3 N m.
PUMA560 = [
    (0.0, 0.0, PI2, 1e-3, (0.0, 0.0, 0.0), (0.0, 0.35, 0.0), 97.6, "waist", "link1"),
    (0.0, 0.4318, 0.0, 17.4, (-0.3638, 0.006, 0.2275), (0.13, 0.524, 0.539), 186.4, "shoulder", "link2"),
    (0.15005, 0.0203, -PI2, 4.8, (-0.0203, -0.0141, 0.070), (0.066, 0.086, 0.0125), 89.4, "elbow", "link3"),
    (0.4318, 0.0, PI2, 0.82, (0.0, 0.019, 0.0), (1.8e-3, 1.3e-3, 1.8e-3), 24.2, "wrist_roll", "link4"),
    (0.0, 0.0, -PI2, 0.34, (0.0, 0.0, 0.0), (0.3e-3, 0.4e-3, 0.3e-3), 20.1, "wrist_pitch", "link5"),
    (0.0, 0.0, 0.0, 0.09, (0.0, 0.0, 0.032), (0.15e-3, 0.15e-3, 0.04e-3), 21.3, "wrist_yaw", "link6"),
]
ARMS = {"ur5": ("ur5_like", UR5), "puma560": ("puma560_like", PUMA560)}


def _inertia(mass: float, spec: tuple) -> tuple[float, float, float]:
    if spec[0] != "cyl":
        return spec
    _, r, h, axis = spec
    ax, rad = 0.5 * mass * r * r, mass * (3 * r * r + h * h) / 12.0
    return {"x": (ax, rad, rad), "y": (rad, ax, rad), "z": (rad, rad, ax)}[axis]


def _in_link(d: float, a: float, alpha: float, p: tuple[float, float, float]) -> tuple[float, float, float]:
    """A point of DH frame i in URDF link i: (a, 0, d) + Rx(alpha) p."""
    c, s = math.cos(alpha), math.sin(alpha)
    return (a + p[0], c * p[1] - s * p[2], d + s * p[1] + c * p[2])


def _f(x: float) -> str:
    return f"{x:.10g}"


def urdf(name: str, table: list) -> str:
    out = [f'<?xml version="1.0"?>\n<!-- Written by scripts/dh_urdf.py from the published table cited there; '
           f'do not edit by hand. -->\n<robot name="{name}">', '  <link name="base_link"/>']
    parent = "base_link"
    prev = (0.0, 0.0, 0.0)
    for d, a, alpha, mass, com, ine, effort, joint, link in table:
        pd, pa, palpha = prev
        out.append(f'  <joint name="{joint}" type="revolute">\n    <parent link="{parent}"/>\n'
                   f'    <child link="{link}"/>\n    <origin xyz="{_f(pa)} 0 {_f(pd)}" rpy="{_f(palpha)} 0 0"/>\n'
                   f'    <axis xyz="0 0 1"/>\n    <limit lower="-6.2832" upper="6.2832" effort="{_f(effort)}" '
                   f'velocity="3.15"/>\n  </joint>')
        c = _in_link(d, a, alpha, com)
        ixx, iyy, izz = _inertia(mass, ine)
        out.append(f'  <link name="{link}">\n    <inertial>\n      <origin xyz="{_f(c[0])} {_f(c[1])} {_f(c[2])}" '
                   f'rpy="{_f(alpha)} 0 0"/>\n      <mass value="{_f(mass)}"/>\n      <inertia ixx="{_f(ixx)}" '
                   f'ixy="0" ixz="0" iyy="{_f(iyy)}" iyz="0" izz="{_f(izz)}"/>\n    </inertial>\n  </link>')
        parent, prev = link, (d, a, alpha)
    pd, pa, palpha = prev
    out.append(f'  <joint name="tool_mount" type="fixed">\n    <parent link="{parent}"/>\n    <child link="tool0"/>\n'
               f'    <origin xyz="{_f(pa)} 0 {_f(pd)}" rpy="{_f(palpha)} 0 0"/>\n  </joint>\n  <link name="tool0"/>')
    out.append("</robot>")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    arm = sys.argv[1] if len(sys.argv) > 1 else "ur5"
    if arm not in ARMS:
        sys.exit(f"dh_urdf: unknown arm {arm!r} (known: {', '.join(ARMS)})")
    sys.stdout.write(urdf(*ARMS[arm]))
